"""The bootstrap over scenes against a plain re-pooling of the resampled scenes."""

from __future__ import annotations

import numpy as np
import pytest

from service.occupancy.bootstrap import bootstrap_metrics
from service.occupancy.metrics import MetricAccumulator, metrics_from_sums


def _scenes(n: int, seed: int, noise: float) -> tuple[list[np.ndarray], list[np.ndarray]]:
    rng = np.random.default_rng(seed)
    ys = [(rng.random((3, 16, 16)) < 0.15).astype(np.float64) for _ in range(n)]
    ps = [np.clip(y * (1 - noise) + noise * rng.random(y.shape), 0, 1) for y in ys]
    return ps, ys


def test_resampled_sums_are_the_pooled_metrics_of_the_resampled_scenes() -> None:
    ps, ys = _scenes(7, 0, 0.6)
    acc = MetricAccumulator(3, keep_samples=True)
    for p, y in zip(ps, ys, strict=True):
        acc.add(p, y)
    counts = np.array([2, 0, 1, 0, 3, 1, 0])  # one bootstrap draw of 7 scenes
    fast = metrics_from_sums(np.tensordot(counts.astype(float), acc.sample_sums, axes=1))
    slow = MetricAccumulator(3)  # the obvious way: add each scene as often as it was drawn
    for i, c in enumerate(counts):
        for _ in range(c):
            slow.add(ps[i], ys[i])
    for m, v in slow.per_step().items():
        np.testing.assert_allclose(fast[m], v, rtol=1e-12, atol=1e-15, err_msg=m)


def test_the_interval_holds_the_pooled_figure_and_narrows_with_more_scenes() -> None:
    widths = []
    for n in (10, 160):
        ps, ys = _scenes(n, 1, 0.7)
        acc = MetricAccumulator(3, keep_samples=True)
        for p, y in zip(ps, ys, strict=True):
            acc.add(p, y)
        res = bootstrap_metrics({"a": acc}, n_boot=400, seed=0)
        lo, hi = res["intervals"]["a"]["soft_iou"]["mean"]
        assert lo <= acc.summary()["mean"]["soft_iou"] <= hi  # type: ignore[index]
        assert len(res["intervals"]["a"]["pr_auc"]["per_step"]) == 3
        widths.append(hi - lo)
    assert widths[1] < widths[0] / 2  # ~1/sqrt(n): 4x narrower expected for 16x the scenes


def test_paired_differences() -> None:
    ps, ys = _scenes(30, 2, 0.5)
    worse = [np.clip(p * 0.5 + 0.25, 0, 1) for p in ps]  # the same scenes, predicted worse everywhere
    accs = {name: MetricAccumulator(3, keep_samples=True) for name in ("good", "same", "bad")}
    for p, q, y in zip(ps, worse, ys, strict=True):
        accs["good"].add(p, y)
        accs["same"].add(p, y)
        accs["bad"].add(q, y)
    res = bootstrap_metrics(accs, pairs=[("good", "same"), ("good", "bad")], n_boot=300)
    assert res["differences"]["good - same"]["pr_auc"]["mean"] == [0.0, 0.0]
    d = res["differences"]["good - bad"]["soft_iou"]
    assert d["mean"][0] > 0 and d["p_not_above"] == 0.0


def test_bad_input_is_named() -> None:
    ps, ys = _scenes(3, 3, 0.5)
    a, b = MetricAccumulator(3, keep_samples=True), MetricAccumulator(3, keep_samples=True)
    for p, y in zip(ps, ys, strict=True):
        a.add(p, y)
    b.add(ps[0], ys[0])
    with pytest.raises(ValueError, match="same scenes"):
        bootstrap_metrics({"a": a, "b": b})
    with pytest.raises(ValueError, match="unknown predictor 'c'"):
        bootstrap_metrics({"a": a}, pairs=[("a", "c")])
    with pytest.raises(ValueError, match="keep_samples"):
        _ = MetricAccumulator(3).sample_sums
    one = MetricAccumulator(3, keep_samples=True)
    one.add(ps[0], ys[0])
    assert bootstrap_metrics({"a": one})["intervals"] == {}  # one scene: nothing to resample


def test_groups_are_resampled_whole() -> None:
    """Copies of one scene in a group add no evidence: the grouped interval is that of the distinct
    scenes, while treating the copies as independent narrows it."""
    ps, ys = _scenes(12, 4, 0.7)
    distinct = MetricAccumulator(3, keep_samples=True)
    copied = MetricAccumulator(3, keep_samples=True)
    for p, y in zip(ps, ys, strict=True):
        distinct.add(p, y)
        for _ in range(4):
            copied.add(p, y)
    labels = [f"s{i:02d}" for i in range(12) for _ in range(4)]  # sorted as the scenes are
    a = bootstrap_metrics({"x": distinct}, n_boot=500, seed=1)["intervals"]["x"]["soft_iou"]["mean"]
    g = bootstrap_metrics({"x": copied}, n_boot=500, seed=1, groups=labels)
    naive = bootstrap_metrics({"x": copied}, n_boot=500, seed=1)["intervals"]["x"]["soft_iou"]["mean"]
    assert g["groups"] == 12 and g["scenes"] == 48
    np.testing.assert_allclose(g["intervals"]["x"]["soft_iou"]["mean"], a, rtol=1e-9)  # same draws of 12 units
    assert naive[1] - naive[0] < 0.75 * (a[1] - a[0])
    with pytest.raises(ValueError, match="one label per scene"):
        bootstrap_metrics({"x": copied}, groups=labels[:-1])


def test_scene_group_blocks() -> None:
    from service.occupancy.bootstrap import scene_group

    assert scene_group("rec", 0.0) == scene_group("rec", 5.9) != scene_group("rec", 6.0)
    assert scene_group("a", 1.0) != scene_group("b", 1.0)


def test_a_simulation_samples_cluster_is_its_run_and_moment() -> None:
    from service.training.evaluation_report import av2_group

    a = av2_group("gen-onramp-merge-congested-s1-t0000710-v24")
    assert a == av2_group("gen-onramp-merge-congested-s1-t0000710-v3")  # another focal car, same moment
    assert a == av2_group("gen-onramp-merge-congested-s1-t0000670-v9")  # 4 s before, in the same 6 s block
    assert a != av2_group("gen-onramp-merge-congested-s1-t0000870-v65")  # 16 s later
    assert a != av2_group("gen-onramp-merge-free-s1-t0000710-v24")  # another run
    assert av2_group("austin-0a1e6f0a") == "austin-0a1e6f0a"
