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
