"""/encode's encoder output handed to the next prediction of the same scene: same numbers, one encoder pass."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
import torch

from service.occupancy.learned import LearnedPredictor
from service.occupancy.networks import ModelConfig, OccupancyNet
from tests.float_bounds import U32, as_float64, modelled_rounding_std, paths_tolerance
from tests.occupancy.test_scene_vectorised import _random_scene


@pytest.fixture(scope="module")
def net() -> OccupancyNet:
    torch.manual_seed(0)
    m = OccupancyNet(ModelConfig()).eval()
    # An untrained generator's last layer is zero, so its heatmaps would not depend on the latent
    # at all and a wrong hand-over could not show: give every weight a value.
    with torch.no_grad():
        for p in m.parameters():
            p.copy_(torch.randn_like(p) * (0.3 if p.dim() > 1 else 0.1))
    return m


def _probability_tolerance(pred: LearnedPredictor, scenes: list) -> np.ndarray:  # type: ignore[type-arg]
    """|p(alone) - p(in a batch)| allowed by float32 rounding: the logits' modelled rounding
    (tests/float_bounds.py) times the sigmoid's largest slope, 1/4, plus the sigmoid's own rounding."""
    feats, prior, drivable = pred._context(scenes)
    inputs = as_float64(pred._tensors(feats))

    def logits(net: torch.nn.Module) -> list[torch.Tensor]:
        return [net(inputs, prior.double(), drivable.double())]

    _, (std,) = modelled_rounding_std(pred.net, logits)
    return (paths_tolerance(std**2) / 4 + 4 * U32).numpy()


@pytest.fixture
def predictor(net: OccupancyNet) -> Iterator[LearnedPredictor]:
    yield LearnedPredictor(net)  # a fresh, empty hand-over per test
    net.encoder._forward_hooks.clear()


def _encoder_calls(pred: LearnedPredictor) -> list[int]:
    calls = [0]

    def count(*_: object) -> None:
        calls[0] += 1

    pred.net.encoder.register_forward_hook(count)
    return calls


def test_a_prediction_after_encode_reuses_its_encoder_pass_and_gives_the_same_heatmaps(
    predictor: LearnedPredictor,
) -> None:
    sc = _random_scene(11)
    fresh = predictor.predict_trained([sc])
    calls = _encoder_calls(predictor)
    latent = predictor.encode([sc])
    assert calls[0] == 1 and len(predictor._handover) == 1
    handed = predictor.predict_trained([sc])
    assert calls[0] == 1, "the encoder ran again on a scene /encode had just encoded"
    np.testing.assert_array_equal(handed, fresh)
    assert len(predictor._handover) == 0  # taken once
    np.testing.assert_array_equal(predictor.encode([sc]), latent)


def test_predictions_alone_never_fill_it(predictor: LearnedPredictor) -> None:
    sc = _random_scene(12)
    calls = _encoder_calls(predictor)
    predictor.predict_trained([sc])
    predictor.predict_trained([sc])
    assert calls[0] == 2 and len(predictor._handover) == 0


def test_a_batch_takes_what_it_can_and_encodes_the_rest(predictor: LearnedPredictor) -> None:
    a, b, c = _random_scene(13), _random_scene(14), _random_scene(15)
    want = predictor.predict_trained([a, b])
    predictor.encode([a])
    predictor.encode([c])  # another scene: must not be taken for b
    calls = _encoder_calls(predictor)
    got = predictor.predict_trained([a, b])
    assert calls[0] == 1  # b only
    assert not np.array_equal(want[0], want[1])  # the heatmaps depend on the scene (and so on the latent)
    # b encoded alone against b in a batch of two: equal to float32 rounding.
    tol = _probability_tolerance(predictor, [a, b])
    assert bool((np.abs(got - want) <= tol).all())
    assert len(predictor._handover) == 1  # c's entry is still there for c
    predictor._handover.take_all([predictor._context([c])[0][0]])
    assert len(predictor._handover) == 0
    # The counter-test: another scene's heatmaps (what a mixed-up hand-over would give) are rejected.
    assert bool((np.abs(predictor.predict_trained([a, c])[1] - want[1]) > tol[1]).any())


def test_it_is_bounded(predictor: LearnedPredictor) -> None:
    for seed in range(20, 20 + predictor._handover.maxsize + 5):
        predictor.encode([_random_scene(seed)])
    assert len(predictor._handover) == predictor._handover.maxsize
    predictor._handover.take_all([predictor._context([_random_scene(s)])[0][0] for s in range(20, 40)])
    assert len(predictor._handover) == 0
