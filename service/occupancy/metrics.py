"""Occupancy quality metrics (SPEC section 5), per waypoint k and averaged over the K waypoints.

For predicted probabilities p and ground truth y (0/1, or Monte Carlo frequencies in [0, 1]):

    BCE       = mean -(y log p + (1 - y) log(1 - p))        (p clipped to [1e-7, 1 - 1e-7])
    PR-AUC    = area under the precision-recall curve (trapezoid over recall, 200 thresholds)
    Soft-IoU  = sum(p y) / (sum(p) + sum(y) - sum(p y))     (Waymo Occupancy Flow)
    Brier     = mean (p - y)^2
    ECE       = sum_b |mean(y)_b - mean(p)_b| * n_b / n     (15 equal-width bins of p)
    non-drivable share = sum of p over non-drivable cells / sum of p

Every metric is a function of sums over cells (counts, sums and histograms), so a dataset is
scored in one pass, its figure does not depend on batching, and with `keep_samples` the
per-sample sums are kept for a bootstrap over samples (`service.occupancy.bootstrap`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["METRIC_NAMES", "MetricAccumulator", "metrics_from_sums", "occupancy_metrics", "step_mean"]

METRIC_NAMES = ("bce", "pr_auc", "soft_iou", "brier", "ece", "non_drivable_share")
PR_BINS = 200
ECE_BINS = 15
EPS = 1e-7

# The layout of one (sample, waypoint) vector of sums: 8 scalars, then the histograms.
N, BCE, BRIER, PY, P, Y, P_OFF, P_MASK = range(8)
_POS = slice(8, 8 + PR_BINS)
_NEG = slice(_POS.stop, _POS.stop + PR_BINS)
_ECE_N = slice(_NEG.stop, _NEG.stop + ECE_BINS)
_ECE_P = slice(_ECE_N.stop, _ECE_N.stop + ECE_BINS)
_ECE_Y = slice(_ECE_P.stop, _ECE_P.stop + ECE_BINS)
WIDTH = _ECE_Y.stop


@dataclass(frozen=True)
class _Step:
    """One waypoint's pooled sums (a read-only view, for the reliability diagrams)."""

    sums: np.ndarray

    @property
    def n(self) -> float:
        return float(self.sums[N])

    @property
    def ece_n(self) -> np.ndarray:
        return self.sums[_ECE_N]

    @property
    def ece_p(self) -> np.ndarray:
        return self.sums[_ECE_P]

    @property
    def ece_y(self) -> np.ndarray:
        return self.sums[_ECE_Y]


def _batched_bincount(idx: np.ndarray, weights: np.ndarray | None, bins: int) -> np.ndarray:
    """[B, cells] bin indices -> [B, bins] (weighted) counts, one bincount for the whole batch."""
    b = idx.shape[0]
    flat = (idx + bins * np.arange(b)[:, None]).ravel()
    w = None if weights is None else weights.ravel()
    return np.bincount(flat, weights=w, minlength=b * bins).reshape(b, bins).astype(np.float64)


def _sample_sums(p_all: np.ndarray, y_all: np.ndarray, drivable: np.ndarray | None) -> np.ndarray:
    """[B, K, R, C] predictions and truths -> [B, K, WIDTH] sums per sample and waypoint."""
    bsz, k_len = p_all.shape[:2]
    out = np.zeros((bsz, k_len, WIDTH))
    off = None if drivable is None else ~np.asarray(drivable, dtype=bool).reshape(bsz, -1)
    for k in range(k_len):
        p = p_all[:, k].reshape(bsz, -1)
        y = y_all[:, k].reshape(bsz, -1)
        pc = np.clip(p, EPS, 1 - EPS)
        o = out[:, k]
        o[:, N] = p.shape[1]
        o[:, BCE] = -(y * np.log(pc) + (1 - y) * np.log(1 - pc)).sum(axis=1)
        o[:, BRIER] = ((p - y) ** 2).sum(axis=1)
        o[:, PY] = (p * y).sum(axis=1)
        o[:, P] = p.sum(axis=1)
        o[:, Y] = y.sum(axis=1)
        bins = np.minimum((p * PR_BINS).astype(np.int64), PR_BINS - 1)
        o[:, _POS] = _batched_bincount(bins, y, PR_BINS)
        o[:, _NEG] = _batched_bincount(bins, 1 - y, PR_BINS)
        eb = np.minimum((p * ECE_BINS).astype(np.int64), ECE_BINS - 1)
        o[:, _ECE_N] = _batched_bincount(eb, None, ECE_BINS)
        o[:, _ECE_P] = _batched_bincount(eb, p, ECE_BINS)
        o[:, _ECE_Y] = _batched_bincount(eb, y, ECE_BINS)
        if off is not None:
            o[:, P_OFF] = np.where(off, p, 0.0).sum(axis=1)
            o[:, P_MASK] = o[:, P]
    return out


def metrics_from_sums(sums: np.ndarray) -> dict[str, np.ndarray]:
    """[..., WIDTH] pooled sums -> {metric: [...]}, NaN where a metric is undefined (no positives, ...)."""
    s = np.asarray(sums, dtype=np.float64)
    n = np.maximum(s[..., N], 1)
    union = s[..., P] + s[..., Y] - s[..., PY]
    ece_n, ece_p, ece_y = s[..., _ECE_N], s[..., _ECE_P], s[..., _ECE_Y]
    with np.errstate(invalid="ignore", divide="ignore"):
        return {
            "bce": s[..., BCE] / n,
            "pr_auc": _pr_auc(s[..., _POS], s[..., _NEG]),
            "soft_iou": np.where(union > 0, s[..., PY] / np.where(union > 0, union, 1), np.nan),
            "brier": s[..., BRIER] / n,
            # |mean(y)_b - mean(p)_b| * n_b / n = |sum y_b - sum p_b| / n; NaN when no cell was scored
            "ece": np.where((ece_n > 0).any(axis=-1), np.abs(ece_y - ece_p).sum(axis=-1) / n, np.nan),
            "non_drivable_share": np.where(
                s[..., P_MASK] > 0, s[..., P_OFF] / np.where(s[..., P_MASK] > 0, s[..., P_MASK], 1), np.nan
            ),
        }


def step_mean(v: np.ndarray) -> np.ndarray:
    """[..., K] per-waypoint values -> [...] their mean over the defined (finite) waypoints; NaN if none is."""
    defined = np.isfinite(v)
    total = np.where(defined, v, 0.0).sum(axis=-1)
    return np.where(defined.any(axis=-1), total / np.maximum(defined.sum(axis=-1), 1), np.nan)


class MetricAccumulator:
    """Pools the metrics over samples of K heatmaps each; `keep_samples` keeps each sample's sums."""

    def __init__(self, steps: int, keep_samples: bool = False):
        self.totals = np.zeros((steps, WIDTH))
        self.keep_samples = keep_samples
        self._samples: list[np.ndarray] = []

    @property
    def steps(self) -> list[_Step]:
        return [_Step(row) for row in self.totals]

    @property
    def sample_sums(self) -> np.ndarray:
        """[samples, K, WIDTH]: each added sample's sums, in the order they were added."""
        if not self.keep_samples:
            raise ValueError("this accumulator was made without keep_samples=True")
        if not self._samples:
            return np.zeros((0, *self.totals.shape))
        return np.concatenate(self._samples, axis=0)

    def add(self, pred: np.ndarray, target: np.ndarray, drivable: np.ndarray | None = None) -> None:
        """pred, target [K, rows, cols] (or [B, K, rows, cols]); drivable [rows, cols] (or [B, rows, cols])."""
        p_all = np.asarray(pred, dtype=np.float64)
        y_all = np.asarray(target, dtype=np.float64)
        if p_all.ndim == 3:
            p_all, y_all = p_all[None], y_all[None]
            drivable = None if drivable is None else np.asarray(drivable)[None]
        if p_all.shape != y_all.shape or p_all.shape[1] != len(self.totals):
            raise ValueError(
                f"prediction {p_all.shape} and target {y_all.shape} must both be [B, K={len(self.totals)}, R, C]"
            )
        sums = _sample_sums(p_all, y_all, drivable)
        self.totals += sums.sum(axis=0)
        if self.keep_samples:
            self._samples.append(sums)

    def per_step(self) -> dict[str, list[float]]:
        return {m: [float(x) for x in v] for m, v in metrics_from_sums(self.totals).items()}

    def summary(self) -> dict[str, object]:
        """{'per_step': {...}, 'mean': {...}}: the mean skips undefined (NaN) steps."""
        ps = self.per_step()
        mean = {k: float(step_mean(np.asarray(v, dtype=np.float64))) for k, v in ps.items()}
        return {"per_step": ps, "mean": mean}


def _pr_auc(pos: np.ndarray, neg: np.ndarray) -> np.ndarray:
    """[..., PR_BINS] histograms -> trapezoid area under precision(recall), thresholds at the bin edges high to low."""
    total_pos = pos.sum(axis=-1)
    tp = np.cumsum(pos[..., ::-1], axis=-1)
    fp = np.cumsum(neg[..., ::-1], axis=-1)
    tot = np.where(total_pos > 0, total_pos, 1.0)[..., None]
    recall = np.concatenate([np.zeros_like(tp[..., :1]), tp / tot], axis=-1)
    called = tp + fp > 0
    precision = np.where(called, tp / np.where(called, tp + fp, 1.0), 1.0)
    # Recall 0's precision is that of the first threshold that calls any cell (1 if none does).
    first = np.take_along_axis(precision, np.argmax(called, axis=-1)[..., None], axis=-1)
    first = np.where(called.any(axis=-1, keepdims=True), first, 1.0)
    precision = np.concatenate([first, precision], axis=-1)
    area = np.trapezoid(precision, recall, axis=-1)
    return np.where(total_pos > 0, area, np.nan)


def occupancy_metrics(pred: np.ndarray, target: np.ndarray, drivable: np.ndarray | None = None) -> dict[str, object]:
    """The metrics of one sample (or a batch), per waypoint and averaged."""
    p = np.asarray(pred)
    acc = MetricAccumulator(p.shape[-3])
    acc.add(pred, target, drivable)
    return acc.summary()
