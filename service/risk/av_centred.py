"""AV-centred heatmaps h_k: the global heatmaps H_k resampled in the AV frame at t_k.

A lattice of AV-frame offsets (u along the heading, s to the left) is placed at each candidate
state x_k with heading theta_k, mapped into the heatmap frame, and H_k is read there by
bilinear interpolation of the cell-centre values. Outside the heatmap's extent H is 0: the
grid is extended by zero cells, so a point further than half a cell beyond the edge reads 0
(within that half cell bilinear blends the edge value towards 0).
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch
import torch.nn.functional as F

from service.occupancy.grid import GridSpec

__all__ = ["extent_counts", "extent_reach", "sample_av_frame"]


def _affine(
    geometry: GridSpec, position: np.ndarray, heading: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Frame point of offset (u, s) = base + u * (ca, sa) + s * (-sa, ca); each [N, K] (pairs as [..., 2])."""
    cy, sy = math.cos(geometry.yaw), math.sin(geometry.yaw)
    dx = position[..., 0] - geometry.origin_x
    dy = position[..., 1] - geometry.origin_y
    base = np.stack([cy * dx + sy * dy, -sy * dx + cy * dy], axis=-1)
    rel = heading - geometry.yaw
    return base, np.cos(rel), np.sin(rel), rel


def sample_av_frame(
    heatmaps: torch.Tensor,
    geometry: GridSpec,
    position: np.ndarray,
    heading: np.ndarray,
    u: torch.Tensor,
    s: torch.Tensor,
) -> torch.Tensor:
    """h[n, k, i, j] = H_k at offset (u_i, s_j) from candidate n's state at step k.

    heatmaps [K, rows, cols]; position [N, K, 2] and heading [N, K] in the world frame.
    """
    k_len = heatmaps.shape[0]
    n = position.shape[0]
    nu, ns = u.numel(), s.numel()
    dev, dt = heatmaps.device, torch.float32
    base, ca, sa, _ = _affine(geometry, position, heading)
    width_m = geometry.cols * geometry.resolution_m
    height_m = geometry.rows * geometry.resolution_m
    # Normalised grid_sample coordinates, affine in (u, s): g = g0 + u * gu + s * gs, laid out [K, N, ...].
    scale = np.array([2.0 / width_m, 2.0 / height_m])
    g0 = (base - np.array([geometry.x_min, geometry.y_min])) * scale - 1.0
    gu = np.stack([ca, sa], axis=-1) * scale
    gs = np.stack([-sa, ca], axis=-1) * scale
    # Points as complex numbers, so the broadcast add over (u, s) is one vectorised op and
    # view_as_real gives grid_sample's trailing (x, y) pair without a copy.
    cplx = lambda a: torch.as_tensor(  # noqa: E731
        np.ascontiguousarray((a[..., 0] + 1j * a[..., 1]).T), dtype=torch.complex64, device=dev
    )
    z0, zu, zs = cplx(g0), cplx(gu), cplx(gs)  # [K, N]
    u_d, s_d = u.to(device=dev, dtype=dt), s.to(device=dev, dtype=dt)
    rows_part = z0[..., None] + zu[..., None] * u_d  # [K, N, nu]
    cols_part = zs[..., None] * s_d  # [K, N, ns]
    z = rows_part[..., :, None] + cols_part[..., None, :]  # [K, N, nu, ns]
    grid = torch.view_as_real(z).reshape(k_len, n, nu * ns, 2)
    out = F.grid_sample(heatmaps.to(dt)[:, None], grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    return out[:, 0].reshape(k_len, n, nu, ns).transpose(0, 1)  # [N, K, nu, ns] (a view)


def extent_counts(
    geometry: GridSpec,
    position: np.ndarray,
    heading: np.ndarray,
    u: np.ndarray,
    s_half_index: int,
    res: float,
) -> np.ndarray:
    """How many lattice points s_j = j * res (|j| <= s_half_index) of each row u_i fall inside
    the heatmap extent: [N, K, nu]. Exact, without touching every point: along a row the
    point moves linearly in s, so the inside part is one interval of s.
    """
    base, ca, sa, _ = _affine(geometry, position, heading)
    x0 = base[..., 0][..., None] + ca[..., None] * u  # [N, K, nu]
    y0 = base[..., 1][..., None] + sa[..., None] * u
    lo = np.full(x0.shape, -np.inf)
    hi = np.full(x0.shape, np.inf)
    x_max = geometry.x_min + geometry.cols * geometry.resolution_m
    y_max = geometry.y_min + geometry.rows * geometry.resolution_m
    # x(s) = x0 - sa * s in [x_min, x_max];  y(s) = y0 + ca * s in [y_min, y_max]
    for p0, slope, a, b in ((x0, -sa, geometry.x_min, x_max), (y0, ca, geometry.y_min, y_max)):
        sl = np.broadcast_to(slope[..., None], p0.shape)
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (a - p0) / sl
            t2 = (b - p0) / sl
        flat = np.abs(sl) < 1e-12
        inside_flat = (p0 >= a) & (p0 <= b)
        lo_c = np.where(flat, np.where(inside_flat, -np.inf, np.inf), np.minimum(t1, t2))
        hi_c = np.where(flat, np.where(inside_flat, np.inf, -np.inf), np.maximum(t1, t2))
        lo, hi = np.maximum(lo, lo_c), np.minimum(hi, hi_c)
    with np.errstate(invalid="ignore"):
        j_lo = np.maximum(np.ceil(lo / res - 1e-9), -s_half_index)
        j_hi = np.minimum(np.floor(hi / res + 1e-9), s_half_index)
    return np.where(np.isfinite(j_lo) & np.isfinite(j_hi), np.clip(j_hi - j_lo + 1, 0, None), 0.0)


@numba.njit(cache=True, nogil=True)
def _reach(cx: np.ndarray, cy: np.ndarray, position: np.ndarray, heading: np.ndarray) -> tuple[float, float, float]:
    u_lo, u_hi, s_abs = np.inf, -np.inf, 0.0
    for n in range(position.shape[0]):
        for k in range(position.shape[1]):
            c, s = math.cos(heading[n, k]), math.sin(heading[n, k])
            for q in range(4):
                dx, dy = cx[q] - position[n, k, 0], cy[q] - position[n, k, 1]
                u, v = c * dx + s * dy, abs(-s * dx + c * dy)
                u_lo, u_hi, s_abs = min(u_lo, u), max(u_hi, u), max(s_abs, v)
    return u_lo, u_hi, s_abs


def extent_reach(geometry: GridSpec, position: np.ndarray, heading: np.ndarray) -> tuple[float, float, float]:
    """The extent's corners projected on every candidate state's axes: (min u, max u, max |s|), padded a cell."""
    c, s_ = math.cos(geometry.yaw), math.sin(geometry.yaw)
    w, h = geometry.cols * geometry.resolution_m, geometry.rows * geometry.resolution_m
    fx = np.array([geometry.x_min, geometry.x_min + w, geometry.x_min + w, geometry.x_min])
    fy = np.array([geometry.y_min, geometry.y_min, geometry.y_min + h, geometry.y_min + h])
    cx = geometry.origin_x + c * fx - s_ * fy
    cy = geometry.origin_y + s_ * fx + c * fy
    u_lo, u_hi, s_abs = _reach(
        cx, cy, np.ascontiguousarray(position, dtype=np.float64), np.ascontiguousarray(heading, dtype=np.float64)
    )
    pad = geometry.resolution_m
    return u_lo - pad, u_hi + pad, s_abs + pad
