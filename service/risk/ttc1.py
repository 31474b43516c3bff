"""TTC-1 (Hayward): one-dimensional car-following time to collision.

At each time tau along the candidate, the leader is the nearest participant whose footprint
meets the AV's path corridor (the AV's width, along its heading) ahead of the AV's front
bumper, and

    TTC(tau) = gap / (v_AV - v_lead)

with the bumper-to-bumper gap along the path and both speeds projected on the AV's heading:
infinite when the AV is not closing, 0 when the footprints already overlap (SUMO's
device.ssm follow-TTC). A candidate's TTC-1 is the earliest projected collision time along
it, min over tau of (tau + TTC(tau)), which is Hayward's TTC at the present when nothing
changes and lets a braking or swerving candidate lower it no further than its own future.
The caller extrapolates every other participant at constant velocity (Hayward's assumption;
acceleration and yaw rate belong to TTC-2).
"""

from __future__ import annotations

import numpy as np

from service.occupancy.rectangles import corners, overlap

__all__ = ["ttc1"]


def _corridor_entry(pu: np.ndarray, ps: np.ndarray, half_w: float) -> np.ndarray:
    """Smallest u of a convex polygon (corners [..., 4] in the AV frame) within |s| <= half_w; inf if none."""
    inside = np.abs(ps) <= half_w
    best = np.where(inside, pu, np.inf).min(axis=-1)
    ua, sa = pu, ps
    ub, sb = np.roll(pu, -1, axis=-1), np.roll(ps, -1, axis=-1)
    for line in (half_w, -half_w):
        crosses = (sa - line) * (sb - line) <= 0
        ds = sb - sa
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(np.abs(ds) > 1e-12, (line - sa) / ds, np.nan)
        ok = crosses & np.isfinite(t)
        u_at = np.where(ok, ua + t * (ub - ua), np.inf)
        best = np.minimum(best, u_at.min(axis=-1))
    return best


def ttc1(
    tau: np.ndarray,
    av_xy: np.ndarray,
    av_heading: np.ndarray,
    av_velocity: np.ndarray,
    av_size: tuple[float, float],
    others_xy: np.ndarray,
    others_heading: np.ndarray,
    others_velocity: np.ndarray,
    others_length: np.ndarray,
    others_width: np.ndarray,
) -> np.ndarray:
    """TTC-1 per candidate, [N]: inf when never closing on a leader, 0 when overlapping, NaN with nobody.

    tau [T] from 0; av_* [N, T, ...]; others_* [M, T, ...].
    """
    n, m = av_xy.shape[0], others_xy.shape[0]
    if m == 0:
        return np.full(n, np.nan)
    la, wa = av_size
    cos_a, sin_a = np.cos(av_heading)[:, None], np.sin(av_heading)[:, None]  # [N, 1, T]
    cb = corners(others_xy[..., 0], others_xy[..., 1], others_heading, others_length[:, None], others_width[:, None])
    dx = cb[None, ..., 0] - av_xy[:, None, :, None, 0]  # [N, M, T, 4]
    dy = cb[None, ..., 1] - av_xy[:, None, :, None, 1]
    pu = cos_a[..., None] * dx + sin_a[..., None] * dy
    ps = -sin_a[..., None] * dx + cos_a[..., None] * dy
    entry = _corridor_entry(pu, ps, 0.5 * wa)  # [N, M, T]
    gap = np.where(entry >= 0.5 * la - 1e-9, entry - 0.5 * la, np.inf)
    touching = overlap(
        av_xy[:, None, :, 0],
        av_xy[:, None, :, 1],
        av_heading[:, None],
        la,
        wa,
        others_xy[None, ..., 0],
        others_xy[None, ..., 1],
        others_heading[None],
        others_length[None, :, None],
        others_width[None, :, None],
    )
    gap = np.where(touching, 0.0, gap)
    leader = np.argmin(gap, axis=1)  # [N, T]
    g = np.take_along_axis(gap, leader[:, None], axis=1)[:, 0]
    v_av = av_velocity[..., 0] * cos_a[:, 0] + av_velocity[..., 1] * sin_a[:, 0]  # [N, T]
    lv = others_velocity[leader, np.arange(tau.size)[None, :]]  # [N, T, 2]
    v_lead = lv[..., 0] * cos_a[:, 0] + lv[..., 1] * sin_a[:, 0]
    closing = v_av - v_lead
    with np.errstate(divide="ignore", invalid="ignore"):
        ttc = np.where(g == 0.0, 0.0, np.where(np.isfinite(g) & (closing > 1e-9), g / closing, np.inf))
    total = tau[None, :] + ttc
    # Overlap now is 0 at tau = 0; a later overlap is a collision at that tau.
    return total.min(axis=1)
