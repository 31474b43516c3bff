"""Candidate trajectories sampled on the heatmap clock, and the AV path used by the surrogates."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "CandidateSpanError",
    "CandidateStates",
    "SampledCandidates",
    "av_path_at",
    "resolve_headings",
    "sample_candidates",
]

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


@dataclass(frozen=True)
class CandidateStates:
    """Ragged candidate states, padded by repeating each candidate's last state.

    times [N, S_max]; states [N, S_max, 5] columns x, y, vx, vy, heading (NaN where not given);
    lengths [N]: S_i, each at least 1. The padding keeps interpolation and "the last state"
    valid for every row, so the samplers need no per-candidate loop.
    """

    times: np.ndarray
    states: np.ndarray
    lengths: np.ndarray

    @classmethod
    def from_flat(cls, flat: np.ndarray, lengths: np.ndarray) -> CandidateStates:
        """flat [sum S_i, 6] (t, then the five state columns), the candidates one after another."""
        lengths = np.asarray(lengths, dtype=np.int64)
        starts = np.cumsum(lengths) - lengths
        s_max = int(lengths.max())
        # Row i, slot j reads state min(j, S_i - 1) of candidate i: a gather, however ragged.
        idx = starts[:, None] + np.minimum(np.arange(s_max)[None, :], lengths[:, None] - 1)
        padded = np.asarray(flat, dtype=np.float64)[idx]
        return cls(times=padded[..., 0], states=padded[..., 1:], lengths=lengths)

    @classmethod
    def from_rows(cls, times: Sequence[np.ndarray], states: Sequence[np.ndarray]) -> CandidateStates:
        """times[i] [S_i] and states[i] [S_i, 5] per candidate."""
        rows = [np.column_stack([np.asarray(t, np.float64), st]) for t, st in zip(times, states, strict=True)]
        flat = np.concatenate(rows)
        return cls.from_flat(flat, np.array([len(t) for t in times]))

    def __len__(self) -> int:
        return int(self.lengths.size)

    @property
    def first_t(self) -> np.ndarray:
        return self.times[:, 0]

    @property
    def last_t(self) -> np.ndarray:
        return self.times[:, -1]  # the padding repeats the last state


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
    cands: CandidateStates,
    t_k: np.ndarray,
    ids: Sequence[str],
    initial_heading: float | None = None,
    tolerance_s: float = 1e-6,
) -> SampledCandidates:
    """Interpolate each candidate at t_k.

    A candidate that does not span [t_1, t_K] raises CandidateSpanError (the first such one).
    """
    t_k = np.asarray(t_k, dtype=np.float64)
    first, last = cands.first_t, cands.last_t
    short = np.flatnonzero((first > t_k[0] + tolerance_s) | (last < t_k[-1] - tolerance_s))
    if short.size:
        i = int(short[0])
        raise CandidateSpanError(i, ids[i], float(first[i]), float(last[i]), float(t_k[0]), float(t_k[-1]))
    vals = _interp_rows(cands.times, cands.states[..., :4], t_k)
    # A slow first step inherits the heading the candidate states give, else the AV's at t0.
    given = cands.states[:, 0, 4]
    fallback = 0.0 if initial_heading is None else initial_heading
    init = np.where(np.isfinite(given), given, fallback)
    heading = resolve_headings(vals[..., 2:4], init)
    return SampledCandidates(position=vals[..., :2], velocity=vals[..., 2:4], heading=heading)


def av_path_at(
    t0: float,
    start: np.ndarray,
    cands: CandidateStates,
    tq: np.ndarray,
    start_heading: float,
) -> SampledCandidates:
    """The AV following each candidate: its state at t0, then the candidate's states (linear),
    then its last velocity. start: [4] x, y, vx, vy at t0; tq: query times (absolute, >= t0).

    Returns positions, velocities and headings [N, T].
    """
    n = len(cands)
    # States at or before t0 give way to the AV's own state at t0: the times increase, so those are
    # a prefix, and a repeated (t0, start) interpolates as the one point it stands for.
    keep = cands.times > t0 + 1e-9
    tp = np.concatenate([np.full((n, 1), t0), np.where(keep, cands.times, t0)], axis=1)
    sp = np.concatenate(
        [np.broadcast_to(start, (n, 1, 4)), np.where(keep[..., None], cands.states[..., :4], start)], axis=1
    )
    tq = np.asarray(tq, dtype=np.float64)
    vals = _interp_rows(tp, sp, tq)
    # Past the last state the AV keeps its last velocity.
    t_last, last = tp[:, -1], sp[:, -1]
    extra = np.clip(tq[None, :] - t_last[:, None], 0.0, None)
    beyond = extra > 0
    vals[..., 0] = np.where(beyond, last[:, None, 0] + last[:, None, 2] * extra, vals[..., 0])
    vals[..., 1] = np.where(beyond, last[:, None, 1] + last[:, None, 3] * extra, vals[..., 1])
    vals[..., 2] = np.where(beyond, last[:, None, 2], vals[..., 2])
    vals[..., 3] = np.where(beyond, last[:, None, 3], vals[..., 3])
    heading = resolve_headings(vals[..., 2:4], np.full(n, start_heading))
    return SampledCandidates(position=vals[..., :2], velocity=vals[..., 2:4], heading=heading)
