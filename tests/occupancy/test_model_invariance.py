"""The learned model's outputs do not depend on padding nor on the order of participants and polylines."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from service.occupancy.features import FeatureConfig, SceneFeatures, collate, scene_features
from service.occupancy.ground_truth import load_sample
from service.occupancy.networks import ModelConfig, OccupancyNet
from service.occupancy.networks.model import feature_tensors, prior_logits
from tests.float_bounds import as_float64, modelled_rounding_std, paths_tolerance

FIXTURES = Path(__file__).parent / "fixtures" / "heldout-mini"
SAMPLE = FIXTURES / "gen-priority-4way-congested-s1-t0000710-v72"


@pytest.fixture(scope="module")
def net() -> OccupancyNet:
    torch.manual_seed(0)
    m = OccupancyNet(ModelConfig()).eval()
    # The generator's last layer starts at zero (it then reproduces the prior whatever the scene);
    # give every weight a random value so that any dependence on padding or order would show.
    with torch.no_grad():
        for p in m.parameters():
            p.copy_(torch.randn_like(p) * (0.3 if p.dim() > 1 else 0.1))
    return m


@pytest.fixture(scope="module")
def scene():  # type: ignore[no-untyped-def]
    sc, _, _ = load_sample(SAMPLE, history_steps=20)
    return sc


def _inputs(f: SceneFeatures) -> tuple[tuple[torch.Tensor, ...], torch.Tensor, torch.Tensor]:
    shape = (1, 6, 192, 192)
    torch.manual_seed(1)
    prior = torch.rand(shape) * 4 - 6
    drivable = torch.ones(1, 192, 192)
    return feature_tensors(collate([f])), prior_logits(None, shape, 8.0) * 0 + prior, drivable


def _outputs(net: torch.nn.Module, f: SceneFeatures, exact: bool = False) -> list[torch.Tensor]:
    feats, prior, drivable = _inputs(f)
    if exact:
        feats, prior, drivable = as_float64(feats), prior.double(), drivable.double()
    with torch.inference_mode():
        return [net(feats, prior, drivable).ravel(), net.encode(feats).ravel()]


def _run(net: OccupancyNet, f: SceneFeatures) -> np.ndarray:
    return torch.cat(_outputs(net, f)).numpy()


def _tolerance(net: OccupancyNet, f: SceneFeatures) -> np.ndarray:
    """Padding and the order of keys change only the order of the attention's and the pooling's
    sums: the outputs agree to float32 rounding, as modelled in tests/float_bounds.py."""
    _, std = modelled_rounding_std(net, lambda n: _outputs(n, f, exact=True), samples=32)
    return paths_tolerance(torch.cat(std) ** 2).numpy()


def _assert_same(got: np.ndarray, base: np.ndarray, tol: np.ndarray) -> None:
    worst = float((np.abs(got - base) / tol).max())
    assert worst <= 1.0, f"{worst:.3g} x the float32 rounding tolerance"


def _pad(f: SceneFeatures, agents: int, polylines: int) -> SceneFeatures:
    _, t, fa = f.agents.shape
    _, ln, fp = f.polylines.shape
    return SceneFeatures(
        f.ego,
        f.ego_mask,
        np.concatenate([f.agents, np.zeros((agents, t, fa), np.float32)]),
        np.concatenate([f.agent_mask, np.zeros((agents, t), bool)]),
        np.concatenate([f.polylines, np.zeros((polylines, ln, fp), np.float32)]),
        np.concatenate([f.polyline_mask, np.zeros(polylines, bool)]),
    )


@pytest.fixture(scope="module")
def base(net: OccupancyNet, scene) -> tuple[np.ndarray, np.ndarray]:  # type: ignore[no-untyped-def]
    """The scene's outputs and their float32 rounding tolerance (32 float64 runs: computed once)."""
    f = scene_features(scene)
    return _run(net, f), _tolerance(net, f)


def test_scene_has_traffic_and_map(scene) -> None:  # type: ignore[no-untyped-def]
    f = scene_features(scene)
    assert f.agent_mask.any(-1).sum() >= 5
    assert f.polyline_mask.sum() >= 10


def test_padding_participants_and_polylines_changes_nothing(net: OccupancyNet, scene, base) -> None:  # type: ignore[no-untyped-def]
    f = scene_features(scene)
    base, tol = base
    _assert_same(_run(net, _pad(f, 17, 33)), base, tol)
    # A bigger padding budget in the feature config is the same thing (when nothing was cut off before).
    cut_off = f.polyline_mask.all()
    big = scene_features(scene, FeatureConfig(max_agents=96, max_polylines=128 if cut_off else 192))
    _assert_same(_run(net, big), base, tol)


def test_the_tolerance_rejects_padding_that_leaks(net: OccupancyNet, scene, base) -> None:  # type: ignore[no-untyped-def]
    # The counter-test: the defect these tests guard against, a padded slot the masks let through
    # (here one all-zero agent whose last state is marked real), is far outside the tolerance.
    f = scene_features(scene)
    base, tol = base
    leaky = _pad(f, 1, 0)
    leaky.agent_mask[-1, -1] = True
    assert float((np.abs(_run(net, leaky) - base) / tol).max()) > 1.0


def test_permuting_participants_and_polylines_changes_nothing(net: OccupancyNet, scene, base) -> None:  # type: ignore[no-untyped-def]
    f = scene_features(scene)
    base, tol = base
    rng = np.random.default_rng(0)
    pa, pp = rng.permutation(f.agents.shape[0]), rng.permutation(f.polylines.shape[0])
    g = SceneFeatures(f.ego, f.ego_mask, f.agents[pa], f.agent_mask[pa], f.polylines[pp], f.polyline_mask[pp])
    _assert_same(_run(net, g), base, tol)
    # And at the scene level: the participants listed in another order.
    parts = list(scene.participants)
    order = rng.permutation(len(parts))
    shuffled = scene.model_copy(update={"participants": [parts[i] for i in order]})
    _assert_same(_run(net, scene_features(shuffled)), base, tol)


def test_empty_scene_is_finite(net: OccupancyNet, scene) -> None:  # type: ignore[no-untyped-def]
    alone = scene.model_copy(update={"participants": [scene.ego], "map": None})
    out = _run(net, scene_features(alone))
    assert np.isfinite(out).all()
