"""The separation statistics against slow, obvious references."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_client.study.stats import bootstrap, kl_divergence, pr_auc, roc_auc, threshold_at_false_alarm_rate


def _roc_pairs(s: np.ndarray, y: np.ndarray) -> float:
    pos, neg = s[y], s[~y]
    total = 0.0
    for a in pos:
        for b in neg:
            total += 1.0 if a > b else 0.5 if a == b else 0.0
    return total / (len(pos) * len(neg))


def _ap_loop(s: np.ndarray, y: np.ndarray) -> float:
    ap, prev_recall = 0.0, 0.0
    for t in sorted(set(s.tolist()), reverse=True):
        flagged = s >= t
        tp = int((flagged & y).sum())
        precision = tp / int(flagged.sum())
        recall = tp / int(y.sum())
        ap += (recall - prev_recall) * precision
        prev_recall = recall
    return ap


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_roc_and_pr_auc_match_the_pairwise_and_threshold_loops(seed: int) -> None:
    rng = np.random.default_rng(seed)
    y = rng.random(300) < 0.3
    s = np.round(rng.random(300) * 0.6 + 0.4 * y, 1)  # coarse: many ties
    assert roc_auc(s, y) == pytest.approx(_roc_pairs(s, y), abs=1e-12)
    assert pr_auc(s, y) == pytest.approx(_ap_loop(s, y), abs=1e-12)


def test_auc_edges() -> None:
    y = np.array([False, False, True, True])
    assert roc_auc(np.array([0.1, 0.2, 0.3, 0.4]), y) == 1.0
    assert roc_auc(np.array([0.4, 0.3, 0.2, 0.1]), y) == 0.0
    assert roc_auc(np.full(4, 0.5), y) == 0.5
    assert pr_auc(np.array([0.1, 0.2, 0.3, 0.4]), y) == 1.0
    assert math.isnan(roc_auc(np.ones(3), np.ones(3, dtype=bool)))


def test_kl_divergence_by_hand() -> None:
    crash = np.array([0.95, 0.95, 0.05])
    safe = np.array([0.05, 0.05, 0.05])
    p = np.full(20, 0.5)
    q = np.full(20, 0.5)
    p[19] += 2
    p[0] += 1
    q[0] += 3
    p, q = p / p.sum(), q / q.sum()
    want = sum(pi * math.log(pi / qi) for pi, qi in zip(p, q, strict=True))
    assert kl_divergence(crash, safe) == pytest.approx(want, abs=1e-12)
    assert kl_divergence(safe, safe) == pytest.approx(0.0, abs=1e-12)


def test_threshold_gives_the_false_alarm_rate() -> None:
    safe = np.arange(100) / 100.0
    t = threshold_at_false_alarm_rate(safe, 0.05)
    assert int((safe > t).sum()) == 5


def test_bootstrap_interval_covers_the_statistic_and_is_seeded() -> None:
    rng = np.random.default_rng(3)
    groups = np.repeat(np.arange(40), 10)
    x = rng.normal(2.0, 1.0, size=400)
    lo, hi = bootstrap(groups, lambda rows: float(x[rows].mean()), n=300, seed=1)
    assert lo < x.mean() < hi and hi - lo < 0.8
    assert (lo, hi) == bootstrap(groups, lambda rows: float(x[rows].mean()), n=300, seed=1)


def test_fisher_pooling_by_hand() -> None:
    from sim_client.study.correlation import fisher_summary

    rng = np.random.default_rng(5)
    rows = []
    for fam, slope, n in (("a", -1.0, 60), ("b", -0.3, 40)):
        x = rng.normal(size=n)
        y = slope * x + rng.normal(size=n)
        rows += [{"family": fam, "dP": float(u), "dd": float(v)} for u, v in zip(x, y, strict=True)]
    res = fisher_summary(rows)
    r = {
        f: float(
            np.corrcoef([q["dP"] for q in rows if q["family"] == f], [q["dd"] for q in rows if q["family"] == f])[0, 1]
        )
        for f in "ab"
    }
    assert res["families"]["a"]["pearson_r"] == pytest.approx(r["a"], abs=1e-4)
    z = (57 * math.atanh(r["a"]) + 37 * math.atanh(r["b"])) / 94
    assert res["pooled"]["pearson_r"] == pytest.approx(math.tanh(z), abs=1e-4)
    lo, hi = res["pooled"]["ci95"]
    assert lo == pytest.approx(math.tanh(z - 1.96 / math.sqrt(94)), abs=1e-4) and hi > res["pooled"]["pearson_r"]


def test_bilinear_sampling_of_a_heatmap_in_world_coordinates() -> None:
    import base64

    from service.contract.schemas import HeatmapsResponse
    from sim_client.study.correlation import sample_world

    grid = np.zeros((1, 4, 4), dtype=np.float32)
    grid[0, 1, 2] = 1.0  # cell centre at frame (x_min + 2.5 res, y_min + 1.5 res) = (0.5, -0.5) with res 1
    hm = HeatmapsResponse.model_validate(
        {
            "frame": {"origin_x": 10.0, "origin_y": 5.0, "yaw": math.pi / 2},
            "resolution_m": 1.0,
            "rows": 4,
            "cols": 4,
            "x_min": -2.0,
            "y_min": -2.0,
            "times_s": [0.5],
            "encoding": "base64-f32",
            "data": base64.b64encode(grid.tobytes()).decode(),
        }
    )
    # frame (0.5, -0.5) rotated by 90 degrees is (0.5, 0.5) in the world, plus the origin.
    assert sample_world(hm.array()[0], hm, np.array([10.5, 5.5])) == pytest.approx(1.0)
    assert sample_world(hm.array()[0], hm, np.array([10.5, 6.0])) == pytest.approx(0.5)
    assert sample_world(hm.array()[0], hm, np.array([100.0, 5.0])) == 0.0
