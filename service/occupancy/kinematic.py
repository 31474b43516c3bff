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

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numba
import numpy as np

from service.contract.errors import EncoderUnavailable
from service.contract.schemas import Scene
from service.occupancy.grid import GridSpec
from service.occupancy.motion import propagate_ctra_each
from service.occupancy.scene_arrays import SceneArrays, scene_arrays

__all__ = ["KinematicConfig", "KinematicPredictor", "Spread", "kinematic_heatmaps"]

# (arrays, tau [M, K]) -> (sigma_long, sigma_lat) [M, K]: another spread model (the fitted prior)
Spread = Callable[[SceneArrays, np.ndarray], tuple[np.ndarray, np.ndarray]]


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
    spread: Spread | None = None,
) -> np.ndarray:
    """Heatmaps [K, rows, cols] on `grid` (which carries the frame) at t0 + times_s.

    `spread` replaces the config's sigma_long / sigma_lat growth (`service.occupancy.fitted_prior`);
    propagation, truncation and rasterisation stay the same."""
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

    if spread is None:
        sig_l = cfg.sigma_0_m + cfg.c_long_mps * tau + 0.5 * cfg.sigma_accel_mps2 * tau**2
        sig_w = cfg.sigma_0_m + cfg.c_lat_mps * tau
    else:
        sig_l, sig_w = spread(arrays, tau)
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

    # One compiled pass over every window cell: p_n multiplied into the free space prod_n (1 - p_n).
    inv_l = 1.0 / (np.sqrt(2.0) * sig_l)  # scaled so that Phi(a) - Phi(b) = (erf(a') - erf(b')) / 2
    inv_w = 1.0 / (np.sqrt(2.0) * sig_w)
    step = np.broadcast_to(np.arange(k_len), tau.shape)
    free = np.ones(k_len * rows * cols, dtype=np.float32)
    flat = lambda a: np.ascontiguousarray(a, dtype=np.float64).ravel()  # noqa: E731
    _free_space(
        free,
        np.ascontiguousarray(step, dtype=np.int64).ravel(),
        r0.ravel(),
        r1.ravel(),
        c0.ravel(),
        c1.ravel(),
        flat(cx - grid.x_min),
        flat(cy - grid.y_min),
        flat(c),
        flat(s),
        flat(inv_l),
        flat(inv_w),
        flat(0.5 * arrays.other_lengths[:, None] * inv_l),
        flat(0.5 * arrays.other_widths[:, None] * inv_w),
        float(res),
        rows,
        cols,
    )
    return np.subtract(np.float32(1.0), free, out=free).reshape(k_len, rows, cols)


@numba.njit(inline="always", fastmath=True, error_model="numpy")
def _erf(a: float) -> float:
    """erf(a) to 1e-7: the odd-13 / even-8 rational fit on [-4, 4] that Eigen and XLA use for float32
    (beyond it float32 rounds erf to +-1), evaluated in float64. Polynomials vectorise; libm's erf
    (numba's math.erf) does not (docs/model.md, Speed, has the timings)."""
    x = min(max(a, -4.0), 4.0)
    x2 = x * x
    p = x2 * -2.72614225801306e-10 + 2.77068142495902e-08
    p = x2 * p - 2.10102402082508e-06
    p = x2 * p - 5.69250639462346e-05
    p = x2 * p - 7.34990630326855e-04
    p = x2 * p - 2.95459980854025e-03
    p = x2 * p - 1.60960333262415e-02
    q = x2 * -1.45660718464996e-05 - 2.13374055278905e-04
    q = x2 * q - 1.68282697438203e-03
    q = x2 * q - 7.37332916720468e-03
    q = x2 * q - 1.42647390514189e-02
    return x * p / q


@numba.njit(inline="never", fastmath=True, error_model="numpy", boundscheck=False)
def _free_row(row: np.ndarray, u0: float, du: float, v0: float, dv: float, hl: float, hw: float) -> None:
    """row[j] *= 1 - p at the cells u = u0 + j du, v = v0 + j dv (in sigma-sqrt-2 units) of one window row.

    A function of its own so that its loop vectorises: inside the window loop LLVM cannot tell
    `row` from the window arrays, and the loop stayed scalar (about twice as slow).
    """
    for j in range(row.size):
        u = u0 + du * j
        v = v0 + dv * j
        p = 0.25 * (_erf(u + hl) - _erf(u - hl)) * (_erf(v + hw) - _erf(v - hw))
        row[j] *= np.float32(max(1.0 - p, 1e-6))  # p <= 1 - 1e-6, as the log-space form clamped


@numba.njit(cache=True, nogil=True, fastmath=True, error_model="numpy", boundscheck=False)
def _free_space(
    free: np.ndarray,
    step: np.ndarray,
    r0: np.ndarray,
    r1: np.ndarray,
    c0: np.ndarray,
    c1: np.ndarray,
    cx: np.ndarray,
    cy: np.ndarray,
    cos_h: np.ndarray,
    sin_h: np.ndarray,
    inv_l: np.ndarray,
    inv_w: np.ndarray,
    hl: np.ndarray,
    hw: np.ndarray,
    res: float,
    rows: int,
    cols: int,
) -> None:
    """free [K * rows * cols] *= 1 - p_n over each (participant, step) n's window [r0, r1) x [c0, c1).

    cx, cy: the footprint centre from the grid's corner; cos_h, sin_h: its heading in the grid
    frame; hl, hw: half length and width, like u and v scaled by inv_l, inv_w.
    """
    for n in range(step.size):
        width = c1[n] - c0[n]
        if width <= 0:
            continue
        dx0 = (c0[n] + 0.5) * res - cx[n]  # the window's first column, from the centre
        du = cos_h[n] * res * inv_l[n]  # along a row only the column changes: u and v are affine in it
        dv = -sin_h[n] * res * inv_w[n]
        for r in range(r0[n], r1[n]):
            dy = (r + 0.5) * res - cy[n]
            u0 = (cos_h[n] * dx0 + sin_h[n] * dy) * inv_l[n]
            v0 = (-sin_h[n] * dx0 + cos_h[n] * dy) * inv_w[n]
            start = (step[n] * rows + r) * cols + c0[n]
            _free_row(free[start : start + width], u0, du, v0, dv, hl[n], hw[n])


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
