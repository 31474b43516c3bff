"""The kinematic heatmaps agree with the exact closed form and with the implementation they replaced.

The kinematic predictor is the baseline every learned model is measured against (and issue 2's
reference), so a faster form must give the same heatmaps. The previous form is kept here as it
was (torch's float32 erf and float32 cell arithmetic, summed in log space); run in float64 it is
the exact closed form on the same windows. The compiled form (a rational erf evaluated in float64,
one float32 product per cell) is within 2e-7 of exact where the previous one was within 1.4e-6,
so the two agree to 2e-6, no longer to the previous test's 1e-6.

Where the 3e-7 to exact comes from: a participant's cell probability is
p = (erf(u+) - erf(u-)) (erf(v+) - erf(v-)) / 4 with the fit's error delta <= 1e-7 (tested
below) in each erf, so p is off by at most (2 delta * 2 + 2 delta * 2) / 4 = 2 delta = 2e-7
before one float32 rounding (<= 2^-24 / 2 = 3e-8 for p <= 1); 1 - prod(1 - p) adds each
overlapping participant's error, and the random scenes' footprints, a few metres apart, rarely
overlap where p is not tiny. The float64 intermediate arithmetic is exact by comparison. This
follows from the fit and the float formats, on any CPU; the counter-test shows it still
rejects a grid off by a tenth of a millimetre.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pytest
import torch

from service.occupancy.grid import GridSpec
from service.occupancy.kinematic import KinematicConfig, KinematicPredictor, kinematic_heatmaps
from service.occupancy.motion import propagate_ctra_each
from service.occupancy.scene_arrays import SceneArrays, ego_grid, scene_arrays
from tests.occupancy.test_scene_vectorised import _random_scene

TIMES = [0.5, 1.0, 1.5, 2.0, 2.5, 3.0]


def _previous_heatmaps(
    arrays: SceneArrays,
    grid: GridSpec,
    times_s: Sequence[float],
    config: KinematicConfig | None = None,
    dtype: type = np.float32,
) -> np.ndarray:
    """`kinematic_heatmaps` as it was before its per-cell work was restructured (commit b71dfd7).

    With float64 `dtype` the same steps in float64 throughout: the exact closed form on the windows.
    """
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
    u0 = ((cp * dx0_row + sp * dy_row) * inv_l).astype(dtype)  # u / sigma_long at the row's first cell
    du = (cp * res * inv_l).astype(dtype)
    v0 = ((-sp * dx0_row + cp * dy_row) * inv_w).astype(dtype)
    dv = (-sp * res * inv_w).astype(dtype)
    hl = (0.5 * np.repeat(arrays.other_lengths, k_len)[pair_of_row] * inv_l).astype(dtype)
    hw = (0.5 * np.repeat(arrays.other_widths, k_len)[pair_of_row] * inv_w).astype(dtype)
    base_flat = ((pair_of_row % k_len) * rows + rr_row) * cols + c0.ravel()[pair_of_row]

    # Row values are spread to cells with np.repeat (a plain copy, much cheaper than a gather);
    # the erf work runs in torch, whose vectorised erf is an order of magnitude faster than scipy's ndtr.
    w_row = wid[pair_of_row]
    j = np.arange(int(w_row.sum()), dtype=np.int64) - np.repeat(np.cumsum(w_row) - w_row, w_row)
    jf = torch.from_numpy(j.astype(dtype))
    t = lambda a: torch.from_numpy(np.repeat(a, w_row))  # noqa: E731
    u = torch.addcmul(t(u0), t(du), jf)
    v = torch.addcmul(t(v0), t(dv), jf)
    h_l, h_w = t(hl), t(hw)
    p = (torch.erf(u + h_l) - torch.erf(u - h_l)).mul_(torch.erf(v + h_w) - torch.erf(v - h_w)).mul_(0.25)
    flat = torch.from_numpy(np.repeat(base_flat, w_row) + j)
    log_free = torch.zeros(k_len * rows * cols, dtype=torch.float64 if dtype is np.float64 else torch.float32)
    log_free.index_add_(0, flat, torch.log1p(-p.clamp_(max=1.0 - 1e-6)))
    return (-torch.expm1(log_free)).reshape(k_len, rows, cols).numpy()


@pytest.mark.parametrize("seed", range(40))
def test_heatmaps_equal_the_previous_form(seed: int) -> None:
    sc = _random_scene(1000 + seed)
    arr = scene_arrays(sc)
    grids = [ego_grid(sc, GridSpec()), ego_grid(sc, GridSpec(1.0, 96, 128, -40.0, -30.0))]
    times = TIMES if seed % 3 else [0.1, 0.7, 2.2, 4.0]
    cfg = KinematicConfig() if seed % 4 else KinematicConfig(sigma_0_m=0.1, truncate_sigmas=4.0)
    for grid in grids:
        got = kinematic_heatmaps(arr, grid, times, cfg)
        want = _previous_heatmaps(arr, grid, times, cfg)
        assert got.shape == want.shape and got.dtype == want.dtype
        np.testing.assert_allclose(got, want, rtol=0, atol=2e-6)
        exact = _previous_heatmaps(arr, grid, times, cfg, np.float64)
        np.testing.assert_allclose(got, exact, rtol=0, atol=3e-7)


def test_the_tolerance_rejects_a_grid_off_by_a_tenth_of_a_millimetre() -> None:
    sc = _random_scene(1001)
    arr = scene_arrays(sc)
    grid = ego_grid(sc, GridSpec())
    moved = ego_grid(sc, GridSpec(x_min=-24.0 + 1e-4))
    exact = _previous_heatmaps(arr, grid, TIMES, KinematicConfig(), np.float64)
    assert np.abs(kinematic_heatmaps(arr, moved, TIMES, KinematicConfig()) - exact).max() > 3e-7


def test_the_predictor_equals_the_previous_form_on_the_bench_scene() -> None:
    from bench.risk_bench import _scene
    from service.contract.schemas import Scene

    sc = Scene.model_validate(_scene(np.random.default_rng(0), m=31))
    got = KinematicPredictor().predict([sc], GridSpec(), TIMES)[0]
    want = _previous_heatmaps(scene_arrays(sc), ego_grid(sc, GridSpec()), TIMES, dtype=np.float64)
    np.testing.assert_allclose(got, want, rtol=0, atol=3e-7)


def test_the_compiled_erf_is_within_1e_7_everywhere() -> None:
    import math

    import numba

    from service.occupancy.kinematic import _erf

    @numba.njit
    def erf_each(x: np.ndarray) -> np.ndarray:
        out = np.empty_like(x)
        for i in range(x.size):
            out[i] = _erf(x[i])
        return out

    # Past +-4 the fit is clamped: erf(4) is 1 - 1.5e-8.
    x = np.concatenate([np.linspace(-9.0, 9.0, 400_001), [0.0, 1e-12, -1e-300, 3.999999, 4.0, 4.000001]])
    want = np.array([math.erf(v) for v in x])
    np.testing.assert_allclose(erf_each(x), want, rtol=0, atol=1e-7)
