"""pora-occupancy/2's training (issue 15, item 4): the gated decoder starts at its prior exactly, the
fitted prior's cache is keyed by its sha256, augmentation moves inputs, grids and targets together,
and early stopping keeps the best weights (the start included)."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from service.occupancy.context import prior_heatmaps
from service.occupancy.features import FeatureConfig, scene_features
from service.occupancy.fitted_prior import FittedPriorPredictor
from service.occupancy.grid import GridSpec
from service.occupancy.ground_truth import load_sample
from service.occupancy.learned import LearnedPredictor
from service.occupancy.networks import ModelConfig, OccupancyNet
from service.occupancy.networks.model import prior_logits, quantize_prior
from service.occupancy.prior_store import load_prior
from service.occupancy.scene_arrays import scene_arrays, scene_tracks
from service.training.augment import AugmentConfig, augment, transform_frame
from service.training.cache import CachedDataset, build_cache, cache_key, dataset_info
from service.training.config import PhaseConfig
from service.training.data import Batch, Pool, held_out_ids, non_finite_ids
from service.training.phases import run_phase, supervised_loss
from service.training.recording_cache import build_recording_cache
from service.training.transfer import transfer_weights
from sim_client.scenarios import default_data_dir
from tests.occupancy.test_fitted_prior import TIMES, _stopped_scene

FIXTURES = Path(__file__).parents[1] / "occupancy" / "fixtures"
TRAIN_MINI = FIXTURES / "train-mini"
SHIPPED = Path(__file__).resolve().parents[2] / "model_store" / "models"
REAL = default_data_dir() / "real"  # the shared data beside the repository, as the reader tests find it


@pytest.fixture(scope="module")
def prior() -> FittedPriorPredictor:
    return FittedPriorPredictor(load_prior("pora-prior/1", root=SHIPPED))


def _cfg(prior: FittedPriorPredictor, **kw: object) -> ModelConfig:
    d = prior.params.digest()
    return ModelConfig(prior="fitted", prior_spec="pora-prior/1", prior_sha256=d, gate=True, **kw)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def fitted_cache(tmp_path_factory: pytest.TempPathFactory, prior: FittedPriorPredictor) -> Path:
    return build_cache(
        TRAIN_MINI,
        tmp_path_factory.mktemp("c2") / "mini",
        progress=False,
        prior=prior,
        prior_digest=prior.params.digest(),
    )


def _random_inputs(b: int = 2) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(0)
    f = FeatureConfig()
    return (
        torch.randn(b, f.history_steps, 17, generator=g),
        torch.ones(b, f.history_steps, dtype=torch.bool),
        torch.randn(b, 5, f.history_steps, 17, generator=g),
        torch.ones(b, 5, f.history_steps, dtype=torch.bool),
        torch.randn(b, 7, f.polyline_points, 8, generator=g),
        torch.ones(b, 7, dtype=torch.bool),
    )


def test_an_untrained_gated_model_is_its_prior_exactly(prior: FittedPriorPredictor) -> None:
    """Whatever the encoder says, and after taking /1's encoder and decoder body: logits == the prior's."""
    torch.manual_seed(3)
    cfg = _cfg(prior, prior_logit_clip=12.0)
    net = OccupancyNet(cfg).eval()
    q = torch.randint(0, 256, (2, 6, 192, 192), dtype=torch.uint8)
    pl = prior_logits(q, (2, 6, 192, 192), cfg.prior_logit_clip)
    drivable = torch.randint(-1, 2, (2, 192, 192)).float()
    with torch.no_grad():
        assert torch.equal(net(_random_inputs(), pl, drivable), pl)
        other = OccupancyNet(ModelConfig())  # /1's architecture, every layer non-zero
        for p in other.parameters():
            torch.nn.init.normal_(p, std=0.3)
        taken = transfer_weights(net, other.state_dict())
        assert any(n.startswith("encoder.") for n in taken) and any(n.startswith("generator.up.") for n in taken)
        assert torch.equal(net(_random_inputs(), pl, drivable), pl)
        # a trained-looking output layer does move it (the test can fail)
        last = [m for m in net.generator.up if isinstance(m, torch.nn.Conv2d)][-1]
        torch.nn.init.normal_(last.weight, std=0.1)
        assert not torch.equal(net(_random_inputs(), pl, drivable), pl)


def test_the_served_untrained_model_is_the_fitted_prior(prior: FittedPriorPredictor) -> None:
    """Through the serving path: the fitted prior's heatmaps up to their 8-bit quantisation; a stopped car stays."""
    cfg = _cfg(prior, prior_logit_clip=12.0)
    lp = LearnedPredictor(OccupancyNet(cfg), prior_source=prior)
    sc = _stopped_scene()
    g = GridSpec()
    h = lp.predict([sc], g, TIMES)[0]
    ref = prior.predict([sc], g, TIMES)[0]
    levels = quantize_prior(ref).astype(np.float64) / 255
    np.testing.assert_allclose(h, np.clip(levels**2, 1 / (1 + math.exp(12)), 1 / (1 + math.exp(-12))), atol=1e-6)
    assert np.abs(h - ref).max() < 0.01
    centre = h[:, int((0.0 - g.y_min) / g.resolution_m), int((22.0 - g.x_min) / g.resolution_m)]
    assert (centre >= 0.99).all(), centre
    with pytest.raises(ValueError, match="prior_source"):
        LearnedPredictor(OccupancyNet(cfg))


def test_the_prior_cache_is_keyed_by_the_priors_sha256(fitted_cache: Path, prior: FittedPriorPredictor) -> None:
    ds = CachedDataset.open(fitted_cache)
    sc, _, _ = load_sample(sorted(TRAIN_MINI.iterdir())[0])
    want = quantize_prior(prior_heatmaps(sc, GridSpec(), TIMES, prior))
    i = ds.ids.index(sorted(TRAIN_MINI.iterdir())[0].name)
    np.testing.assert_array_equal(np.asarray(ds.arrays["prior"][i]), want)
    info, f, g = dataset_info(TRAIN_MINI), FeatureConfig(), GridSpec()
    keys = {cache_key(info, f, g, 6, 0.5, [None], d) for d in (None, prior.params.digest(), "0" * 64)}
    assert len(keys) == 3
    # the same prior again: the cache is reused, not rebuilt
    mtime = fitted_cache.stat().st_mtime_ns
    again = build_cache(
        TRAIN_MINI, fitted_cache.with_suffix(""), progress=False, prior=prior, prior_digest=prior.params.digest()
    )
    assert again == fitted_cache and fitted_cache.stat().st_mtime_ns == mtime


def _sample_batch(prior: FittedPriorPredictor, frame_delta: float = 0.0) -> tuple[Batch, object]:
    """The first train-mini sample as a batch of one, its frame turned by frame_delta (rad)."""
    d = sorted(TRAIN_MINI.iterdir())[0]
    sc, _, _ = load_sample(d)
    tr = scene_tracks(sc)
    arr = scene_arrays(sc, tr)
    frame = (float(arr.ego.x[0]), float(arr.ego.y[0]), float(arr.ego.heading[0]) + frame_delta)
    f = scene_features(sc, FeatureConfig(), tr, frame)
    g = GridSpec().with_frame(*frame)
    h = prior.heatmaps(sc, arr, g, TIMES)
    q = torch.as_tensor(quantize_prior(h))[None]
    target = torch.as_tensor((h > 0.5).astype(np.float32))[None]  # a footprint-like 0/1 map in that frame
    inputs = tuple(
        torch.as_tensor(np.asarray(getattr(f, n)))[None]
        for n in ("ego", "ego_mask", "agents", "agent_mask", "polylines", "polyline_mask")
    )
    drivable = torch.zeros(1, 192, 192)
    return Batch(inputs, prior_logits(q, (1, 6, 192, 192), 12.0), drivable, target), sc


def test_a_rotated_sample_is_the_sample_seen_in_the_rotated_frame(prior: FittedPriorPredictor) -> None:
    phi = math.radians(12.0)
    base, _ = _sample_batch(prior)
    turned, _ = _sample_batch(prior, phi)  # computed from scratch in the frame turned by +phi
    g = GridSpec()
    aug = transform_frame(base, torch.tensor([-phi]), torch.tensor([False]), (g.x_min, g.y_min, g.resolution_m), 12.0)
    for a, b, m in zip(aug.inputs[::2], turned.inputs[::2], base.inputs[1::2], strict=True):
        np.testing.assert_allclose(a[m].numpy(), b[m].numpy(), atol=2e-5)
    valid = aug.valid
    assert valid is not None and 0.6 < valid.float().mean() < 0.99
    inter = (aug.target * turned.target)[:, :, valid[0]].sum()
    union = ((aug.target + turned.target) > 0)[:, :, valid[0]].sum()
    assert union > 100 and inter / union > 0.8, (inter, union)  # nearest-cell resampling: boundary cells differ
    assert (aug.target[:, :, ~valid[0]] == 0).all()
    assert (aug.prior_logit[:, :, ~valid[0]] == -12.0).all()
    # the unrotated target would not match (the test can fail)
    inter0 = (base.target * turned.target)[:, :, valid[0]].sum()
    assert inter0 / union < 0.6 * inter / union, (inter0, inter)


def test_a_reflection_flips_grids_exactly_and_negates_lateral_features(prior: FittedPriorPredictor) -> None:
    b, _ = _sample_batch(prior)
    g = GridSpec()
    geo = (g.x_min, g.y_min, g.resolution_m)
    r = transform_frame(b, torch.tensor([0.0]), torch.tensor([True]), geo, 12.0)
    assert torch.equal(r.target, b.target.flip(-2)) and torch.equal(r.prior_logit, b.prior_logit.flip(-2))
    for i in (0, 2):
        assert torch.equal(r.inputs[i][..., [1, 3, 5]], -b.inputs[i][..., [1, 3, 5]])
        assert torch.equal(r.inputs[i][..., [0, 2, 4, 6]], b.inputs[i][..., [0, 2, 4, 6]])
    assert torch.equal(r.inputs[4][..., [1, 3]], -b.inputs[4][..., [1, 3]])
    twice = transform_frame(r, torch.tensor([0.0]), torch.tensor([True]), geo, 12.0)
    assert torch.equal(twice.target, b.target) and torch.equal(twice.inputs[2], b.inputs[2])


def test_noise_and_dropped_agents_touch_the_encoder_inputs_only(prior: FittedPriorPredictor) -> None:
    b, _ = _sample_batch(prior)
    cfg = AugmentConfig(track_noise_m=0.2, track_noise_mps=0.3, drop_agent_p=0.5)
    a = augment(b, cfg, torch.Generator().manual_seed(1), (-24.0, -48.0, 0.5), 12.0)
    assert torch.equal(a.target, b.target) and torch.equal(a.prior_logit, b.prior_logit)
    present = b.inputs[3].any(-1)
    kept = a.inputs[3].any(-1)
    assert (kept <= present).all() and 0 < kept.sum() < present.sum()
    moved = (a.inputs[0][..., :2] - b.inputs[0][..., :2]).abs()
    assert moved[b.inputs[1]].max() > 0 and (moved[~b.inputs[1]] == 0).all()  # padding stays zero


def test_early_stopping_keeps_the_start_when_nothing_beats_it(
    fitted_cache: Path, tmp_path: Path, prior: FittedPriorPredictor
) -> None:
    """lr 0: no step is better than the start (the prior), so the phase returns the start's weights."""
    mcfg = _cfg(prior)
    init = tmp_path / "init.safetensors"
    torch.manual_seed(0)
    save_file(OccupancyNet(mcfg).state_dict(), str(init))
    cfg = PhaseConfig(
        steps=6, batch_size=1, lr=0.0, eval_every=2, val_samples=2, warmup_steps=1, patience=2, val_fraction=0.0
    )
    s = run_phase(
        "end-to-end",
        cfg,
        mcfg,
        [fitted_cache],
        tmp_path / "run",
        init=init,
        progress=False,
        stop_caches={"mini": [fitted_cache]},
    )
    es = s["early_stopping"]
    assert es["best_step"] == 0 and es["best_score"] == pytest.approx(1.0, abs=1e-9)
    assert es["stopped_early"] and es["evaluations"] == 3  # 0, 2, 4: two evaluations without a better score
    a, b = load_file(str(init)), load_file(s["weights"])
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_a_trained_phase_keeps_its_best_and_resumes_it(
    fitted_cache: Path, tmp_path: Path, prior: FittedPriorPredictor
) -> None:
    mcfg = _cfg(prior)
    cfg = PhaseConfig(
        steps=4,
        batch_size=2,
        lr=3e-3,
        eval_every=2,
        val_samples=2,
        warmup_steps=1,
        val_fraction=0.0,
        rotate_deg=10.0,
        reflect_p=0.5,
        track_noise_m=0.1,
        drop_agent_p=0.1,
        residual_lambda=0.5,
    )
    s = run_phase(
        "end-to-end", cfg, mcfg, [fitted_cache], tmp_path / "r", progress=False, stop_caches={"m": [fitted_cache]}
    )
    es = s["early_stopping"]
    assert es["best_score"] <= 1.0 and [h["step"] for h in es["curve"]] == [0, 2, 4]
    best = min(es["curve"], key=lambda h: h["stop_score"])
    assert es["best_step"] == best["step"]


def test_the_residual_penalty_is_the_probability_moved() -> None:
    logits = torch.tensor([[[[0.0, 2.0]]]])
    corr = torch.tensor([[[[0.0, 1.0]]]])
    b = Batch((), logits - corr, torch.ones(1, 1, 2), torch.zeros(1, 1, 1, 2))
    _, parts = supervised_loss(logits, b, 0.0, corr, 1.0)
    want = ((torch.sigmoid(torch.tensor(2.0)) - torch.sigmoid(torch.tensor(1.0))) ** 2 / 2).item()
    assert parts["residual"] == pytest.approx(want)
    loss, parts = supervised_loss(logits, b, 0.0, main="brier")
    brier = ((torch.sigmoid(logits) - b.target) ** 2).mean().item()
    assert loss.item() == pytest.approx(brier) and parts["bce"] > brier  # the BCE is still logged
    with pytest.raises(ValueError, match="bce or brier"):
        supervised_loss(logits, b, 0.0, main="focal")


def test_the_soft_iou_term_is_the_metric_of_the_batch() -> None:
    """The loss's soft-IoU is `pora train evaluate`'s per-waypoint soft-IoU on the same cells, averaged
    over the waypoints with an occupied cell (where none is, the metric's 0 carries no gradient), and
    its term is w * (1 - soft-IoU)."""
    from service.occupancy.metrics import MetricAccumulator
    from service.training.phases import _soft_iou

    g = torch.Generator().manual_seed(0)
    logits = torch.randn(3, 4, 8, 8, generator=g)
    target = (torch.rand(3, 4, 8, 8, generator=g) < 0.2).float()
    target[:, 2] = 0.0  # a waypoint with nothing occupied
    acc = MetricAccumulator(4)
    acc.add(torch.sigmoid(logits).numpy(), target.numpy())
    per_step = acc.per_step()["soft_iou"]
    iou = _soft_iou(torch.sigmoid(logits), target, None)
    assert per_step[2] == 0.0
    assert iou is not None and iou.item() == pytest.approx(np.mean([per_step[k] for k in (0, 1, 3)]), rel=1e-5)
    b = Batch((), logits, torch.ones(3, 8, 8), target)
    base, _ = supervised_loss(logits, b, 0.0, main="brier")
    loss, parts = supervised_loss(logits, b, 0.0, main="brier", soft_iou_weight=0.5)
    assert loss.item() == pytest.approx(base.item() + 0.5 * (1 - iou.item()), rel=1e-6)
    assert parts["soft_iou"] == pytest.approx(iou.item())
    assert _soft_iou(torch.sigmoid(logits), torch.zeros_like(target), None) is None


def test_stopping_on_the_metrics_starts_at_the_prior(
    fitted_cache: Path, tmp_path: Path, prior: FittedPriorPredictor
) -> None:
    """`stop_on="metrics"`: the untrained gated model is its prior, so its shortfall ratios are 1; the
    curve records each set's soft-IoU and PR-AUC; a bad value is refused."""
    mcfg = _cfg(prior)
    cfg = PhaseConfig(
        steps=2, batch_size=1, lr=1e-3, eval_every=2, val_samples=2, warmup_steps=1, val_fraction=0.0, stop_on="metrics"
    )
    s = run_phase(
        "end-to-end", cfg, mcfg, [fitted_cache], tmp_path / "r", progress=False, stop_caches={"m": [fitted_cache]}
    )
    first = s["early_stopping"]["curve"][0]
    assert first["step"] == 0 and first["stop_score"] == pytest.approx(1.0, abs=1e-6)
    assert 0 < first["stop_m_soft_iou"] <= 1 and 0 < first["stop_m_pr_auc"] <= 1
    assert set(s["early_stopping"]["prior_bce"]["m"]) == {"soft_iou", "pr_auc"}
    with pytest.raises(ValueError, match="stop_on"):
        run_phase("end-to-end", PhaseConfig(stop_on="iou"), mcfg, [fitted_cache], tmp_path / "x", progress=False)


def test_a_recordings_cache_holds_real_scenes_and_refuses_holdout(tmp_path: Path) -> None:
    npz = build_recording_cache(REAL / "commonroad", tmp_path / "cr", "train", limit=3, progress=False)
    ds = CachedDataset.open(npz)
    assert len(ds) == 3 and all(i.startswith("commonroad:") for i in ds.ids)
    b = Pool([ds], 0.0).fetch([(0, 0)])
    assert b["target"].sum() > 0 and (b["drivable"] != 0).any()  # lanelet maps give a drivable area
    with pytest.raises(ValueError, match="hold-out"):
        build_recording_cache(REAL.parent / "holdout" / "realworld", tmp_path / "h", "train", limit=1, progress=False)


def _summary(pr: float, iou: float, nd: float = 0.0005) -> dict[str, object]:
    return {
        "mean": {"pr_auc": pr, "soft_iou": iou, "non_drivable_share": nd},
        "per_step": {"pr_auc": [pr] * 6, "soft_iou": [iou] * 6},
    }


def test_item_7_targets_fail_on_the_check_that_fails() -> None:
    from service.training.targets import check_targets, stopped_car_centre

    good = {
        "learned": _summary(0.9, 0.6),
        "fitted-prior": _summary(0.85, 0.55),
        "cv-footprint": _summary(0.7, 0.58),
        "kinematic": _summary(0.8, 0.3),
    }
    ev = {"sets": {"real": {"predictors": good}}}
    assert check_targets(ev, ["real"], [0.9] * 6, 1.1)["met"]
    worse = dict(good, **{"learned": _summary(0.9, 0.57)})  # below the constant-velocity soft-IoU
    r = check_targets({"sets": {"real": {"predictors": worse}}}, ["real"], [0.9] * 6, 1.1)
    assert not r["met"] and r["failed"] == ["real: learned > constant velocity, soft_iou"]
    assert not check_targets(ev, ["real"], [0.9, 0.7], 1.1)["met"]  # a fading stopped car
    assert not check_targets(ev, ["real"], [0.9] * 6, None)["met"]  # the speed not measured is not met
    # with a bootstrap, a "beats" check carries the paired interval and whether it clears 0
    boot = {"differences": {"learned - fitted-prior": {"pr_auc": {"mean": [-0.01, 0.11]}}}}
    r = check_targets({"sets": {"real": {"predictors": good, "bootstrap": boot}}}, ["real"], [0.9] * 6, 1.1)
    c = next(c for c in r["checks"] if c["check"] == "real: learned > fitted prior, pr_auc")
    assert c["ok"] and c["difference_interval"] == [-0.01, 0.11] and c["separated"] is False
    from service.occupancy.kinematic import KinematicPredictor

    fading = stopped_car_centre(KinematicPredictor())
    assert fading[0] > 0.8 > fading[-1]  # today's prior fades it (docs/model.md: 0.92 ... 0.16)


def _with_manifest(src: Path, dst: Path, extra: Path | None = None) -> Path:
    """`src`'s samples (and `extra`'s) copied under `dst` with a manifest naming each one's network, as
    `pora sim dataset` writes it (the fixtures carry none)."""
    samples = []
    for root in [src] + ([extra] if extra else []):
        for d in sorted(p for p in root.iterdir() if p.is_dir()):
            shutil.copytree(d, dst / d.name)
            scenario = d.name.split("-congested-")[0].split("-free-")[0].split("-low-")[0]
            samples.append({"id": d.name, "scenario": scenario})
    scenarios = {s["scenario"]: {} for s in samples}
    manifest = {"content_hash": dst.name, "scenarios": scenarios, "samples": samples}
    (dst / "manifest.json").write_text(json.dumps(manifest))
    return dst


def test_a_stopping_sets_networks_are_left_out_of_training(tmp_path: Path, prior: FittedPriorPredictor) -> None:
    held_mini = FIXTURES / "heldout-mini"
    train = _with_manifest(TRAIN_MINI, tmp_path / "train", extra=held_mini)  # a training set that leaks
    held = _with_manifest(held_mini, tmp_path / "held")
    kw: dict[str, Any] = {"progress": False, "prior": prior, "prior_digest": prior.params.digest()}
    train_cache = build_cache(train, tmp_path / "c" / "train", **kw)
    held_cache = build_cache(held, tmp_path / "c" / "held", **kw)
    networks, ids = held_out_ids([CachedDataset.open(train_cache)], [CachedDataset.open(held_cache)])
    assert networks == ["gen-onramp-merge", "gen-priority-4way"]
    assert ids == {d.name for d in held_mini.iterdir() if d.is_dir()} and len(ids) == 12
    pool = Pool([CachedDataset.open(train_cache)], 0.2, drop_ids=ids)
    kept = {CachedDataset.open(train_cache).ids[i] for _, i in pool.train + pool.val}
    assert not kept & ids and len(kept) == len(CachedDataset.open(train_cache)) - 12
    # The phase does it by itself and records it with the run.
    cfg = PhaseConfig(steps=1, batch_size=2, eval_every=1, val_samples=2, warmup_steps=0)
    run_phase(
        "end-to-end", cfg, _cfg(prior), [train_cache], tmp_path / "r", progress=False, stop_caches={"h": [held_cache]}
    )
    recorded = json.loads((tmp_path / "r" / "config.json").read_text())["held_out_of_training"]
    assert recorded == {"networks": networks, "samples_left_out": 12}


def test_a_sample_with_non_finite_inputs_is_left_out(fitted_cache: Path) -> None:
    # SUMO's invalid-position marker (2^30 m) in a track scales past float16: inf in the cache.
    c = CachedDataset.open(fitted_cache)
    assert c.non_finite().size == 0
    c.arrays["agents"] = c.arrays["agents"].copy()
    with np.errstate(over="ignore"):  # the overflow is the point
        c.arrays["agents"][2, 0, 5, 0] = np.float16(2**30 / 50)  # past float16's range: inf
    assert c.non_finite().tolist() == [2] and non_finite_ids([c]) == {c.ids[2]}
    pool = Pool([c], 0.2, drop_ids=non_finite_ids([c]))
    assert 2 not in {i for _, i in pool.train + pool.val}
