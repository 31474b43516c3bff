"""Separation statistics, pure numpy: ROC-AUC, PR-AUC, KL divergence, warning lead time, bootstrap.

* `roc_auc`: the Mann-Whitney form, P(score of a positive > score of a negative) + 1/2 P(tie).
* `pr_auc`: average precision, sum over distinct thresholds of (R_n - R_{n-1}) P_n (ties form
  one threshold), as scikit-learn's `average_precision_score`.
* `kl_divergence`: KL(crash || safe) in nats between histograms of the scores on [0, 1] in
  `bins` equal-width bins (default 20), each count plus 0.5 (Jeffreys smoothing, so an empty
  bin does not make it infinite).
* `bootstrap`: percentile interval of a statistic over groups (episodes) drawn with replacement.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = ["KL_BINS", "bootstrap", "kl_divergence", "pr_auc", "roc_auc", "threshold_at_false_alarm_rate"]

KL_BINS = 20


def _ranks(x: np.ndarray) -> np.ndarray:
    """Average ranks (1-based), ties sharing the mean of their positions."""
    order = np.argsort(x, kind="mergesort")
    xs = x[order]
    ranks = np.empty(len(x))
    starts = np.flatnonzero(np.r_[True, xs[1:] != xs[:-1]])
    ends = np.r_[starts[1:], len(x)]
    avg = 0.5 * (starts + ends - 1) + 1.0
    ranks[order] = np.repeat(avg, ends - starts)
    return ranks


def roc_auc(scores: np.ndarray, positive: np.ndarray) -> float:
    """ROC-AUC; NaN without both classes."""
    s, y = np.asarray(scores, dtype=np.float64), np.asarray(positive, dtype=bool)
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    r = _ranks(s)
    return float((r[y].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


def pr_auc(scores: np.ndarray, positive: np.ndarray) -> float:
    """Average precision; NaN without positives."""
    s, y = np.asarray(scores, dtype=np.float64), np.asarray(positive, dtype=bool)
    n_pos = int(y.sum())
    if n_pos == 0 or len(s) == 0:
        return float("nan")
    order = np.argsort(-s, kind="mergesort")
    ss, yy = s[order], y[order]
    last = np.r_[ss[1:] != ss[:-1], True]  # the last index of each distinct threshold
    tp = np.cumsum(yy)[last]
    k = np.flatnonzero(last) + 1
    precision = tp / k
    recall = tp / n_pos
    return float(np.sum(np.diff(np.r_[0.0, recall]) * precision))


def kl_divergence(crash: np.ndarray, safe: np.ndarray, bins: int = KL_BINS) -> float:
    """KL(crash || safe), nats, over equal-width bins on [0, 1]; NaN if either is empty."""
    if len(crash) == 0 or len(safe) == 0:
        return float("nan")
    edges = np.linspace(0.0, 1.0, bins + 1)
    p = np.histogram(np.clip(crash, 0.0, 1.0), edges)[0] + 0.5
    q = np.histogram(np.clip(safe, 0.0, 1.0), edges)[0] + 0.5
    p, q = p / p.sum(), q / q.sum()
    return float(np.sum(p * np.log(p / q)))


def threshold_at_false_alarm_rate(safe: np.ndarray, rate: float = 0.05) -> float:
    """The smallest threshold with at most `rate` of the safe scores strictly above it."""
    s = np.sort(np.asarray(safe, dtype=np.float64))
    if len(s) == 0:
        return float("nan")
    k = int(np.floor(rate * len(s)))  # scores allowed above
    return float(s[len(s) - 1 - k]) if k < len(s) else float(s[0])


def bootstrap(
    groups: np.ndarray,
    stat: Callable[[np.ndarray], Any],
    n: int = 500,
    seed: int = 0,
) -> tuple[Any, Any]:
    """95 % percentile interval of `stat(row indices)` over groups resampled with replacement.

    `groups` [rows] labels each row with its group (episode); a resample draws as many groups
    as there are, with replacement, and passes the rows of the drawn groups (repeated as drawn).
    `stat` returns a float or an array of figures; each figure's interval skips the resamples
    where it is NaN (NaN when all are). Returns (lo, hi) shaped as the statistic.
    """
    g = np.asarray(groups)
    uniq, inv = np.unique(g, return_inverse=True)
    members = [np.flatnonzero(inv == i) for i in range(len(uniq))]
    rng = np.random.default_rng(seed)
    vals = []
    for _ in range(n):
        pick = rng.integers(len(uniq), size=len(uniq))
        rows = np.concatenate([members[i] for i in pick]) if len(pick) else np.zeros(0, dtype=np.int64)
        vals.append(np.asarray(stat(rows), dtype=np.float64))
    v = np.stack(vals) if vals else np.full((1,), np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN figures stay NaN
        lo, hi = np.nanpercentile(v, [2.5, 97.5], axis=0)
    if np.ndim(lo) == 0:
        return float(lo), float(hi)
    return lo, hi
