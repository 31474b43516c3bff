"""Candidate trajectories sampled on the heatmap clock, and the AV path used by the surrogates."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["CandidateSpanError", "SampledCandidates", "av_path_at", "resolve_headings", "sample_candidates"]

SLOW_SPEED_MPS = 0.1  # below this the velocity direction is noise: keep the previous heading


class CandidateSpanError(ValueError):
    """A candidate does not span the heatmap times it must be scored at."""

    def __init__(self, index: int, candidate_id: str, first: float, last: float, t_lo: float, t_hi: float):
        super().__init__(
            f"candidates[{index}] ({candidate_id!r}) spans t_s [{first:g}, {last:g}] "
            f"but must cover the heatmap times [{t_lo:g}, {t_hi:g}]"
        )
        self.index = index


@dataclass(frozen=True)
class SampledCandidates:
    """Candidate states at the heatmap times t_k: arrays [N, K, ...]."""

    position: np.ndarray  # [N, K, 2]
    velocity: np.ndarray  # [N, K, 2]
    heading: np.ndarray  # [N, K]


def _pad(rows: Sequence[np.ndarray]) -> np.ndarray:
    """Ragged [S_i, F] rows padded by repeating each row's last entry: [N, S_max, F]."""
    s_max = max(len(r) for r in rows)
    out = np.empty((len(rows), s_max, rows[0].shape[1]), dtype=np.float64)
    for i, r in enumerate(rows):
        out[i, : len(r)] = r
        out[i, len(r) :] = r[-1]
    return out


def _interp_rows(t: np.ndarray, values: np.ndarray, tq: np.ndarray) -> np.ndarray:
    """Row-wise linear interpolation: t [N, S], values [N, S, F], tq [K] -> [N, K, F], clamped."""
    n, s_len = t.shape
    if s_len == 1:
        return np.repeat(values[:, :1], tq.size, axis=1)
    idx = (t[:, :, None] <= tq[None, None, :]).sum(axis=1) - 1  # [N, K]
    idx = np.clip(idx, 0, s_len - 2)
    rows = np.arange(n)[:, None]
    t0, t1 = t[rows, idx], t[rows, idx + 1]
    span = np.where(t1 > t0, t1 - t0, 1.0)
    w = np.clip((tq[None, :] - t0) / span, 0.0, 1.0)[..., None]
    return values[rows, idx] * (1.0 - w) + values[rows, idx + 1] * w


def resolve_headings(velocity: np.ndarray, initial: np.ndarray) -> np.ndarray:
    """Heading = direction of v_k, or the previous step's heading while |v_k| < 0.1 m/s.

    velocity [N, K, 2]; initial [N]: the heading before the first step.
    """
    speed = np.hypot(velocity[..., 0], velocity[..., 1])
    raw = np.arctan2(velocity[..., 1], velocity[..., 0])
    n, k_len = raw.shape
    # Forward fill without a loop over steps (TTC-2 samples 51 of them): each step takes the heading of
    # the last step at or before it that moved, column 0 of `held` being the initial heading.
    held = np.concatenate([np.asarray(initial, dtype=np.float64).reshape(n, 1), raw], axis=1)
    last = np.where(speed >= SLOW_SPEED_MPS, np.arange(1, k_len + 1), 0)
    np.maximum.accumulate(last, axis=1, out=last)
    return np.take_along_axis(held, last, axis=1)


def sample_candidates(
    times: Sequence[np.ndarray],
    states: Sequence[np.ndarray],
    t_k: np.ndarray,
    ids: Sequence[str],
    initial_heading: float | None = None,
    tolerance_s: float = 1e-6,
) -> SampledCandidates:
    """Interpolate each candidate at t_k.

    times[i]: [S_i]; states[i]: [S_i, 5] columns x, y, vx, vy, heading (NaN where not given).
    A candidate that does not span [t_1, t_K] raises CandidateSpanError.
    """
    t_k = np.asarray(t_k, dtype=np.float64)
    for i, t in enumerate(times):
        if t[0] > t_k[0] + tolerance_s or t[-1] < t_k[-1] - tolerance_s:
            raise CandidateSpanError(i, ids[i], float(t[0]), float(t[-1]), float(t_k[0]), float(t_k[-1]))
    tp = _pad([np.asarray(t, dtype=np.float64)[:, None] for t in times])[..., 0]
    sp = _pad([np.asarray(s, dtype=np.float64) for s in states])
    vals = _interp_rows(tp, sp[..., :4], t_k)
    # A slow first step inherits the heading the candidate states give, else the AV's at t0.
    given = sp[:, 0, 4]
    fallback = 0.0 if initial_heading is None else initial_heading
    init = np.where(np.isfinite(given), given, fallback)
    heading = resolve_headings(vals[..., 2:4], init)
    return SampledCandidates(position=vals[..., :2], velocity=vals[..., 2:4], heading=heading)


def av_path_at(
    t0: float,
    start: np.ndarray,
    times: Sequence[np.ndarray],
    states: Sequence[np.ndarray],
    tq: np.ndarray,
    start_heading: float,
) -> SampledCandidates:
    """The AV following each candidate: its state at t0, then the candidate's states (linear),
    then its last velocity. start: [4] x, y, vx, vy at t0; tq: query times (absolute, >= t0).

    Returns positions, velocities and headings [N, T].
    """
    rows_t, rows_s = [], []
    for t, s in zip(times, states, strict=True):
        t = np.asarray(t, dtype=np.float64)
        s = np.asarray(s, dtype=np.float64)[:, :4]
        keep = t > t0 + 1e-9
        rows_t.append(np.concatenate([[t0], t[keep]])[:, None])
        rows_s.append(np.concatenate([start[None, :], s[keep]]))
    tp = _pad(rows_t)[..., 0]
    sp = _pad(rows_s)
    tq = np.asarray(tq, dtype=np.float64)
    vals = _interp_rows(tp, sp, tq)
    # Past the last state the AV keeps its last velocity.
    t_last = np.array([r[-1, 0] for r in rows_t])
    last = np.stack([r[-1] for r in rows_s])
    extra = np.clip(tq[None, :] - t_last[:, None], 0.0, None)
    beyond = extra > 0
    vals[..., 0] = np.where(beyond, last[:, None, 0] + last[:, None, 2] * extra, vals[..., 0])
    vals[..., 1] = np.where(beyond, last[:, None, 1] + last[:, None, 3] * extra, vals[..., 1])
    vals[..., 2] = np.where(beyond, last[:, None, 2], vals[..., 2])
    vals[..., 3] = np.where(beyond, last[:, None, 3], vals[..., 3])
    heading = resolve_headings(vals[..., 2:4], np.full(len(times), start_heading))
    return SampledCandidates(position=vals[..., :2], velocity=vals[..., 2:4], heading=heading)
