"""The kinematic baseline predictor (SPEC section 5): the analytic reference every learned model must beat.

Each surrounding participant is propagated from its last observed state with its current
speed, acceleration and yaw rate (CTRA, speed clamped at 0). Its position is uncertain, with
independent Gaussian errors along and across its heading that grow with the horizon tau:

    sigma_long(tau) = sigma_0 + c_long * tau + 0.5 * sigma_accel * tau^2
    sigma_lat(tau)  = sigma_0 + c_lat * tau

so the probability that its footprint (length L, width W) covers a point at (u, s) in its
frame is the separable closed form

    p(u, s) = [Phi((u + L/2) / sigma_long) - Phi((u - L/2) / sigma_long)]
            * [Phi((s + W/2) / sigma_lat)  - Phi((s - W/2) / sigma_lat)]

and participants combine as H = 1 - prod_n (1 - p_n).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from service.api.schemas import Scene
from service.errors import EncoderUnavailable
from service.occupancy.grid import GridSpec
from service.risk.motion import propagate_ctra_each
from service.scene_arrays import SceneArrays, scene_arrays

__all__ = ["KinematicConfig", "KinematicPredictor", "kinematic_heatmaps"]


@dataclass(frozen=True)
class KinematicConfig:
    sigma_0_m: float = 0.3  # position error at tau = 0 (tracking noise), m
    c_long_mps: float = 0.3  # longitudinal error growth from speed error, m/s
    sigma_accel_mps2: float = 1.0  # longitudinal error growth from unknown acceleration, m/s^2
    c_lat_mps: float = 0.35  # lateral error growth (drift, lane changes), m/s
    truncate_sigmas: float = 3.0  # cells beyond this many sigmas past the footprint get p = 0


def kinematic_heatmaps(
    arrays: SceneArrays,
    grid: GridSpec,
    times_s: Sequence[float],
    config: KinematicConfig | None = None,
) -> np.ndarray:
    """Heatmaps [K, rows, cols] on `grid` (which carries the frame) at t0 + times_s."""
    cfg = config or KinematicConfig()
    times = np.asarray(times_s, dtype=np.float64)
    k_len, rows, cols, res = times.size, grid.rows, grid.cols, grid.resolution_m
    m = arrays.other_ids.__len__()
    if m == 0:
        return np.zeros((k_len, rows, cols), dtype=np.float32)
    # A participant last seen before t0 is propagated from then (masked, not dropped).
    tau = arrays.other_last_seen[:, None] + times[None, :]  # [M, K]
    prop = propagate_ctra_each(arrays.others, tau)
    px, py, ph = prop.x, prop.y, prop.heading

    sig_l = cfg.sigma_0_m + cfg.c_long_mps * tau + 0.5 * cfg.sigma_accel_mps2 * tau**2
    sig_w = cfg.sigma_0_m + cfg.c_lat_mps * tau
    half_l = 0.5 * arrays.other_lengths[:, None] + cfg.truncate_sigmas * sig_l
    half_w = 0.5 * arrays.other_widths[:, None] + cfg.truncate_sigmas * sig_w

    # Centres and headings in the grid frame.
    local = grid.world_to_frame(np.stack([px, py], axis=-1))
    cx, cy = local[..., 0], local[..., 1]
    rel = ph - grid.yaw
    c, s = np.cos(rel), np.sin(rel)
    ext_x = np.abs(c) * half_l + np.abs(s) * half_w
    ext_y = np.abs(s) * half_l + np.abs(c) * half_w
    c0 = np.clip(np.floor((cx - ext_x - grid.x_min) / res), 0, cols).astype(np.int64)
    c1 = np.clip(np.ceil((cx + ext_x - grid.x_min) / res), 0, cols).astype(np.int64)
    r0 = np.clip(np.floor((cy - ext_y - grid.y_min) / res), 0, rows).astype(np.int64)
    r1 = np.clip(np.ceil((cy + ext_y - grid.y_min) / res), 0, rows).astype(np.int64)
    wid = np.maximum(c1 - c0, 0).ravel()
    hei = np.maximum(r1 - r0, 0).ravel()
    if int((wid * hei).sum()) == 0:
        return np.zeros((k_len, rows, cols), dtype=np.float32)

    # Every window row of every (participant, step), then every cell of those rows, without a
    # Python loop. Along a row only the column changes, so u and v are affine in it: each cell
    # costs two multiply-adds and four normal CDFs, all in float32.
    pair_of_row = np.repeat(np.arange(wid.size), hei)
    row_starts = np.cumsum(hei) - hei
    row_in_win = np.arange(pair_of_row.size) - row_starts[pair_of_row]
    rr_row = r0.ravel()[pair_of_row] + row_in_win
    dy_row = grid.y_min + (rr_row + 0.5) * res - cy.ravel()[pair_of_row]
    dx0_row = grid.x_min + (c0.ravel()[pair_of_row] + 0.5) * res - cx.ravel()[pair_of_row]
    cp, sp = c.ravel()[pair_of_row], s.ravel()[pair_of_row]
    # Scaled by 1 / (sigma sqrt 2) so that Phi(a) - Phi(b) = (erf(a') - erf(b')) / 2.
    inv_l = 1.0 / (np.sqrt(2.0) * sig_l.ravel()[pair_of_row])
    inv_w = 1.0 / (np.sqrt(2.0) * sig_w.ravel()[pair_of_row])
    u0 = ((cp * dx0_row + sp * dy_row) * inv_l).astype(np.float32)  # u / sigma_long at the row's first cell
    du = (cp * res * inv_l).astype(np.float32)
    v0 = ((-sp * dx0_row + cp * dy_row) * inv_w).astype(np.float32)
    dv = (-sp * res * inv_w).astype(np.float32)
    hl = (0.5 * np.repeat(arrays.other_lengths, k_len)[pair_of_row] * inv_l).astype(np.float32)
    hw = (0.5 * np.repeat(arrays.other_widths, k_len)[pair_of_row] * inv_w).astype(np.float32)
    base_flat = ((pair_of_row % k_len) * rows + rr_row) * cols + c0.ravel()[pair_of_row]

    # Row values are spread to cells with np.repeat (a plain copy, much cheaper than a gather);
    # the erf work runs in torch, whose vectorised erf is an order of magnitude faster than scipy's ndtr.
    # Indices are int32 (half the memory traffic of int64) and the per-cell arithmetic runs in
    # place, in the same order as the plain expression (so the same float32 numbers).
    w_row = wid[pair_of_row]
    n_cells = int(w_row.sum())
    index_dtype = np.int32 if k_len * rows * cols < 2**31 else np.int64
    j = np.arange(n_cells, dtype=index_dtype)
    np.subtract(j, np.repeat((np.cumsum(w_row) - w_row).astype(index_dtype), w_row), out=j)  # column in the row
    jf = torch.from_numpy(j.astype(np.float32))
    t = lambda a: torch.from_numpy(np.repeat(a, w_row))  # noqa: E731
    u = torch.addcmul(t(u0), t(du), jf)
    v = torch.addcmul(t(v0), t(dv), jf)
    h_l = t(hl)
    p = torch.add(u, h_l).erf_().sub_(u.sub_(h_l).erf_())  # erf(u + h_l) - erf(u - h_l)
    h_w = t(hw)
    p.mul_(torch.add(v, h_w).erf_().sub_(v.sub_(h_w).erf_())).mul_(0.25)
    flat = np.add(j, np.repeat(base_flat.astype(index_dtype), w_row), out=j)  # j is spent: reuse it
    log_free = torch.zeros(k_len * rows * cols, dtype=torch.float32)
    log_free.index_add_(0, torch.from_numpy(flat), p.clamp_(max=1.0 - 1e-6).neg_().log1p_())
    return torch.expm1(log_free).neg_().reshape(k_len, rows, cols).numpy()


class KinematicPredictor:
    """The analytic baseline; what the server falls back to when the model store is empty."""

    name = "kinematic"
    version = "1"

    def __init__(self, config: KinematicConfig | None = None):
        self.config = config or KinematicConfig()

    @property
    def has_encoder(self) -> bool:
        return False

    def predict(self, scenes: Sequence[Scene], grid: GridSpec, times_s: Sequence[float]) -> np.ndarray:
        out = []
        for sc in scenes:
            arr = scene_arrays(sc)  # its ego state is the frame: estimating it again would repeat the fit
            frame = grid.with_frame(float(arr.ego.x[0]), float(arr.ego.y[0]), float(arr.ego.heading[0]))
            out.append(kinematic_heatmaps(arr, frame, times_s, self.config))
        return np.stack(out) if out else np.zeros((0, len(times_s), grid.rows, grid.cols), np.float32)

    def encode(self, scenes: Sequence[Scene]) -> np.ndarray:
        raise EncoderUnavailable(self.name)
