"""Bootstrap intervals over scenes for the occupancy metrics (`pora train evaluate`).

A set's figure is pooled over its scenes (`metrics.MetricAccumulator`), so an interval resamples
whole scenes: B resamples of the n scenes with replacement (multinomial counts w_b), each one's
pooled sums S_b = sum_i w_bi s_i, its metrics m(S_b) per waypoint and their mean over the
waypoints; the interval is the (1 - level) / 2 and (1 + level) / 2 percentiles of the B values
(the percentile bootstrap). Every predictor is resampled with the same counts, so the difference
between two predictors, m_a(S_b) - m_b(S_b), is a paired bootstrap: it keeps the scene-to-scene
correlation that a comparison of two separate intervals would throw away.

Scenes cut from one recording a few seconds apart, or seen from several participants at one
moment, share most of their cells, so they are not independent draws: with `groups` the
resampled unit is the group (a cluster bootstrap; `scene_group` is the grouping
`pora train evaluate` uses), and the interval is as wide as the independent evidence allows.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from service.occupancy.metrics import METRIC_NAMES, MetricAccumulator, metrics_from_sums, step_mean

__all__ = ["BLOCK_S", "bootstrap_metrics", "scene_group"]

BLOCK_S = 6.0  # scenes of one recording whose t0 fall in one block of this length form one group


def scene_group(source: str, t0_s: float) -> str:
    """The cluster of a scene: its recording (or simulation run) and the BLOCK_S block its t0 falls in.
    A scene spans t0 - 2 s ... t0 + 3 s, so scenes in one block overlap; those in different blocks
    mostly do not."""
    return f"{source}@{int(t0_s // BLOCK_S)}"


def _per_step_and_mean(sums: np.ndarray, metrics: Sequence[str]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """[B, K, WIDTH] -> {metric: ([B, K] per waypoint, [B] mean over the defined waypoints)}."""
    vals = metrics_from_sums(sums)
    return {m: (vals[m], step_mean(vals[m])) for m in metrics}


def _interval(v: np.ndarray, level: float) -> list[list[float]] | list[float]:
    """Percentile interval over axis 0 ([B] -> [lo, hi]; [B, K] -> [[lo, hi]] per waypoint); NaN if undefined."""
    q = [50 * (1 - level), 50 * (1 + level)]
    with warnings.catch_warnings():  # an all-NaN waypoint (no positives in any resample) is NaN, not a warning
        warnings.simplefilter("ignore", RuntimeWarning)
        lo, hi = (np.nanpercentile(np.where(np.isfinite(v), v, np.nan), qq, axis=0) for qq in q)
    if np.ndim(lo) == 0:
        return [float(lo), float(hi)]
    return [[float(a), float(b)] for a, b in zip(lo, hi, strict=True)]


def bootstrap_metrics(
    accs: Mapping[str, MetricAccumulator],
    pairs: Sequence[tuple[str, str]] = (),
    n_boot: int = 1000,
    level: float = 0.95,
    seed: int = 0,
    metrics: Sequence[str] = METRIC_NAMES,
    groups: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Intervals for each predictor's metrics and paired intervals for `pairs` (a - b).

    The accumulators must have been made with `keep_samples=True` and fed the same scenes in the
    same order (one `add` per scene or batch, as `evaluate_sets` does). With fewer than two scenes
    there is nothing to resample: the result says so (`"scenes": n`, no intervals). `groups`: one
    label per scene; whole groups are resampled (fewer than two groups: no intervals either).

    {"scenes", "groups", "n_boot", "level", "intervals": {pred: {metric: {"per_step": [[lo, hi]], "mean": [lo, hi]}}},
     "differences": {"a - b": {metric: {"per_step", "mean", "p_not_above": share of resamples with a - b <= 0}}}}
    """
    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1), got {level}")
    if n_boot < 2:
        raise ValueError(f"n_boot must be at least 2, got {n_boot}")
    per_scene = {name: a.sample_sums for name, a in accs.items()}
    counts = {name: s.shape[0] for name, s in per_scene.items()}
    if len(set(counts.values())) > 1:
        raise ValueError(f"every predictor must be scored on the same scenes, got {counts}")
    for a, b in pairs:
        for name in (a, b):
            if name not in accs:
                raise ValueError(f"pairs: unknown predictor {name!r} (have {sorted(accs)})")
    n = next(iter(counts.values()), 0)
    if groups is not None and len(groups) != n:
        raise ValueError(f"groups: one label per scene, got {len(groups)} for {n} scenes")
    labels, member = np.unique(np.asarray(groups if groups is not None else np.arange(n)), return_inverse=True)
    g = len(labels)
    out: dict[str, Any] = {
        "scenes": n,
        "groups": g,
        "n_boot": n_boot,
        "level": level,
        "intervals": {},
        "differences": {},
    }
    if g < 2:
        return out
    onehot = np.zeros((g, n))
    onehot[member, np.arange(n)] = 1.0  # [G, n]: a group's sums are its scenes' sums
    rng = np.random.default_rng(seed)
    w = rng.multinomial(g, np.full(g, 1.0 / g), size=n_boot).astype(np.float64) @ onehot  # [B, n]
    resampled = {}
    for name, s in per_scene.items():
        boot = (w @ s.reshape(n, -1)).reshape(n_boot, *s.shape[1:])  # [B, K, WIDTH]
        resampled[name] = _per_step_and_mean(boot, metrics)
        out["intervals"][name] = {
            m: {"per_step": _interval(v, level), "mean": _interval(mean, level)}
            for m, (v, mean) in resampled[name].items()
        }
    for a, b in pairs:
        diff = {}
        for m in metrics:
            (va, ma), (vb, mb) = resampled[a][m], resampled[b][m]
            d = ma - mb
            diff[m] = {
                "per_step": _interval(va - vb, level),
                "mean": _interval(d, level),
                "p_not_above": float(np.mean(d[np.isfinite(d)] <= 0)) if np.isfinite(d).any() else float("nan"),
            }
        out["differences"][f"{a} - {b}"] = diff
    return out
