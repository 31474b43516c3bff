"""TTC-2: two-dimensional time to collision of oriented rectangles (after Ward et al. and Matin
et al.'s second-order TTC).

The AV follows its candidate; every other participant moves with constant acceleration and
constant yaw rate (speed clamped at 0). TTC-2 is the first time tau in [0, T_h] at which the
AV's rectangle overlaps any other's: 0 when overlapping now, infinite when never within the
horizon, undefined (NaN) when there is no other participant. Overlaps are searched on a
coarse clock and each first hit is refined to 1 ms between the bracketing samples.
"""

from __future__ import annotations

import numpy as np

from service.occupancy.rectangles import overlap

__all__ = ["REFINE_S", "ttc2"]

REFINE_S = 1e-3  # resolution of the reported time, s


def _lerp(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    return a + (b - a) * w


def ttc2(
    tau: np.ndarray,
    av_xy: np.ndarray,
    av_heading: np.ndarray,
    av_size: tuple[float, float],
    others_xy: np.ndarray,
    others_heading: np.ndarray,
    others_length: np.ndarray,
    others_width: np.ndarray,
) -> np.ndarray:
    """TTC-2 per candidate, [N].

    tau [T]: ascending times from 0 (the present) to the horizon; av_xy [N, T, 2] and
    av_heading [N, T]: the AV along each candidate; others_xy [M, T, 2], others_heading [M, T].
    """
    n = av_xy.shape[0]
    m = others_xy.shape[0]
    if m == 0:
        return np.full(n, np.nan)
    la, wa = av_size
    lb, wb = others_length[None, :, None], others_width[None, :, None]
    ax, ay = av_xy[:, None, :, 0], av_xy[:, None, :, 1]
    bx, by = others_xy[None, :, :, 0], others_xy[None, :, :, 1]
    # Cheap bounding-circle filter first: most (candidate, participant, time) triples are far apart.
    reach = 0.5 * (np.hypot(la, wa) + np.hypot(lb, wb))
    near = (ax - bx) ** 2 + (ay - by) ** 2 <= reach**2  # [N, M, T]
    hit = np.zeros(near.shape, dtype=bool)
    idx = np.nonzero(near)
    if idx[0].size:
        ni, mi, ti = idx
        hit[idx] = overlap(
            av_xy[ni, ti, 0],
            av_xy[ni, ti, 1],
            av_heading[ni, ti],
            la,
            wa,
            others_xy[mi, ti, 0],
            others_xy[mi, ti, 1],
            others_heading[mi, ti],
            others_length[mi],
            others_width[mi],
        )
    any_hit = hit.any(axis=1)  # [N, T]
    first = np.where(np.any(any_hit, axis=1), np.argmax(any_hit, axis=1), -1)
    out = np.full(n, np.inf)
    out[first == 0] = 0.0
    for c in np.nonzero(first > 0)[0]:
        i = int(first[c])
        t_lo, t_hi = tau[i - 1], tau[i]
        sub = np.arange(1, int(np.ceil((t_hi - t_lo) / REFINE_S - 1e-9)) + 1) * REFINE_S
        sub = np.minimum(sub, t_hi - t_lo)
        w = (sub / (t_hi - t_lo))[None, :]  # [1, S]
        axs = _lerp(av_xy[c, i - 1, 0], av_xy[c, i, 0], w)
        ays = _lerp(av_xy[c, i - 1, 1], av_xy[c, i, 1], w)
        ahs = _lerp(av_heading[c, i - 1], av_heading[c, i], w)
        bxs = _lerp(others_xy[:, i - 1, 0:1], others_xy[:, i, 0:1], w)  # [M, S]
        bys = _lerp(others_xy[:, i - 1, 1:2], others_xy[:, i, 1:2], w)
        bhs = _lerp(others_heading[:, i - 1 : i], others_heading[:, i : i + 1], w)
        fine = overlap(axs, ays, ahs, la, wa, bxs, bys, bhs, others_length[:, None], others_width[:, None])
        col = fine.any(axis=0)
        out[c] = t_lo + (sub[int(col.argmax())] if col.any() else t_hi - t_lo)
    return out
