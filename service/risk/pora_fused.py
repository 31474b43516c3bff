"""PORA's CPU path: the lattice and its maximum as compiled passes around torch's grid_sample.

The same quantities as `pora.collision_terms` + `pora._pora_torch` (SPEC section 6), per
candidate n, step k and lattice point (i along the heading, j across it):

    h_k      = bilinear(H_k, point)                  torch's grid_sample, zero padding
    P_k(C)   = min(w_u[i], w_s[j]) * h_k              separable P(C|O), collision_probability.py
    P*_k     = P_k(C) * exp(beta * (h_k - h_{k-1}))   the 1 / exp(beta) is applied to the maximum
    PORA_k   = max over (i, j) of P*_k

The batched torch form materialises every intermediate over N x K x cells (seven passes over
half a million floats for 64 candidates). Here `lattice_points` writes the sampling grid and
counts the coverage, grid_sample does the bilinear reads (its explicit SIMD gathers beat
compiled scalar loads: LLVM will not emit gathers for this CPU), and `lattice_max` finds the
maximum by branch and bound: one vectorised pass bounds P*_k without exp, and the exact value
is computed only where a bound reaches the running maximum. Points are laid out [K, N, j, i]
so that the inner loops run along the long axis of the safety box.

Numba notes: loops use ternaries, not min() / max(), and index whole arrays, not slices, because
either keeps LLVM from vectorising them; the kernels are compiled once and cached on disk.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from service.risk.cox import cox_gain_at, cox_scale

__all__ = ["lattice_max", "lattice_points", "summarise"]


@numba.njit(cache=True, nogil=True, boundscheck=False, fastmath=True)
def lattice_points(
    position: np.ndarray,  # [N, K, 2] candidate positions, world
    heading: np.ndarray,  # [N, K] world
    frame: np.ndarray,  # [11]: origin_x, origin_y, yaw (the heatmap frame in the world), u0, s0 (offsets
    #   of lattice row and column 0, m), res (lattice spacing, m), x_min, y_min (the extent's lower
    #   corner in its frame, m), cell (the heatmap's resolution, m), rows, cols
    fi: np.ndarray,  # [ns * nu] float64: i of the flat lattice point p = j * nu + i
    fj: np.ndarray,  # [ns * nu] float64: its j
    ns: int,
    n_front: np.ndarray,  # [N, K] int64: lattice rows with u <= Phi_k's front edge
    c0: int,  # the chunk of candidates c0 <= n < c1 this call covers
    c1: int,
    grid: np.ndarray,  # out [K * (c1 - c0) * ns * nu * 2] float32: grid_sample's normalised (x, y) pairs
    inside: np.ndarray,  # out [N, K] int64: lattice points of Phi_k inside the heatmap's extent
) -> None:
    origin_x, origin_y, yaw, u0, s0, res, x_min, y_min, cell = (
        frame[0],
        frame[1],
        frame[2],
        frame[3],
        frame[4],
        frame[5],
        frame[6],
        frame[7],
        frame[8],
    )
    rows, cols = int(frame[9]), int(frame[10])
    k_len = heading.shape[1]
    n_cand = c1 - c0
    n_pts = fi.shape[0]
    cy_, sy_ = math.cos(yaw), math.sin(yaw)
    # In cell-centre index units (grid_sample's align_corners=False) the lattice point (i, j) is
    # c = c0 + i * ci + j * cj, and grid_sample wants (2c + 1) / W - 1.
    step = res / cell
    gx, gy = 2.0 / cols, 2.0 / rows
    lo, hi_x, hi_y = -0.5 - 1e-7, cols - 0.5 + 1e-7, rows - 0.5 + 1e-7
    for k in range(k_len):
        for q in range(n_cand):
            n = c0 + q
            px, py = position[n, k, 0] - origin_x, position[n, k, 1] - origin_y
            bx, by = cy_ * px + sy_ * py, -sy_ * px + cy_ * py  # the state in the heatmap frame
            c, s = math.cos(heading[n, k] - yaw), math.sin(heading[n, k] - yaw)
            cx0 = (bx + u0 * c - s0 * s - x_min) / cell - 0.5
            cy0 = (by + u0 * s + s0 * c - y_min) / cell - 0.5
            cxi, cyi, cxj, cyj = step * c, step * s, -step * s, step * c
            o = 2 * (k * n_cand + q) * n_pts
            count = 0
            ox, oy = (cx0 + 0.5) * gx - 1.0, (cy0 + 0.5) * gy - 1.0
            xi, yi, xj, yj = cxi * gx, cyi * gy, cxj * gx, cyj * gy
            g = grid[o : o + 2 * n_pts]  # a slice per (n, k): with a running offset LLVM did not vectorise
            for p in range(n_pts):  # one flat loop, not nested short ones
                g[2 * p] = ox + fi[p] * xi + fj[p] * xj
                g[2 * p + 1] = oy + fi[p] * yi + fj[p] * yj
            for j in range(ns):
                ax, ay = cx0 + j * cxj, cy0 + j * cyj
                # The inside part of a lattice column is one interval of i: count it, not its points.
                first, last = 0.0, n_front[n, k] - 1.0
                if abs(cxi) < 1e-12:
                    if ax < lo or ax > hi_x:
                        last = -1.0
                else:
                    t1, t2 = (lo - ax) / cxi, (hi_x - ax) / cxi
                    first = max(first, t1 if t1 < t2 else t2)
                    last = min(last, t2 if t1 < t2 else t1)
                if abs(cyi) < 1e-12:
                    if ay < lo or ay > hi_y:
                        last = -1.0
                else:
                    t1, t2 = (lo - ay) / cyi, (hi_y - ay) / cyi
                    first = max(first, t1 if t1 < t2 else t2)
                    last = min(last, t2 if t1 < t2 else t1)
                i_first, i_last = math.ceil(first - 1e-9), math.floor(last + 1e-9)
                if i_last >= i_first:
                    count += i_last - i_first + 1
            inside[n, k] = count


@numba.njit(cache=True, nogil=True, boundscheck=False, fastmath=True)
def _column_bounds(
    h: np.ndarray,
    w_u: np.ndarray,  # [N, K, nu] float32
    w_s: np.ndarray,
    n: int,  # the candidate's index in h
    nw: int,  # ... in w_u
    k: int,
    kp: int,
    c_up: np.float32,  # chord slopes of exp(beta dP): (e^beta - 1) on [0, 1]
    c_down: np.float32,  # and (1 - e^-beta) on [-1, 0]; both 0 without the Cox factor
    bound: np.ndarray,  # out [ns * nu] float32
    col_bits: np.ndarray,  # out [ns] int32: each column's largest bound, as float bits
) -> None:
    ns, nu = h.shape[2], h.shape[3]
    bits = bound.view(np.int32)  # a non-negative float's bits order like the float: an integer max vectorises
    inflate = np.float32(1.0 + 1e-5)  # float32 rounding must not push a bound under the exact value
    one = np.float32(1.0)
    for j in range(ns):
        ws = w_s[j]
        o = j * nu
        for i in range(nu):
            hi = h[k, n, j, i]
            dp = hi - h[kp, n, j, i]
            # exp is convex, so it lies under its chords: exp(beta dP) <= 1 + dP * slope on each
            # side of 0 (four chords bound tighter but their selects cost more than they save).
            lin = one + dp * (c_up if dp > 0 else c_down)
            w = w_u[nw, k, i]
            bound[o + i] = (w if w < ws else ws) * hi * lin * inflate
        m = np.int32(0)
        for i in range(nu):
            b = bits[o + i]
            m = m if m > b else b
        col_bits[j] = m


@numba.njit(cache=True, nogil=True, boundscheck=False)
def _search(
    h: np.ndarray,
    w_u: np.ndarray,  # [N, K, nu] float32
    w_s: np.ndarray,
    n: int,  # the candidate's index in h
    nw: int,  # ... in w_u
    k: int,
    kp: int,
    beta: float,
    cox: bool,
    bound: np.ndarray,
    col_bits: np.ndarray,
    top_box: np.ndarray,  # [1] float32 scratch: the running maximum's bits
) -> tuple[float, int, int]:
    """The exact maximum over the columns, best bound first, until no bound reaches it."""
    ns, nu = h.shape[2], h.shape[3]
    bits = bound.view(np.int32)
    top_bits = top_box.view(np.int32)
    top, top_i, top_j = 0.0, 0, 0
    while True:
        j = 0
        for jj in range(1, ns):
            if col_bits[jj] > col_bits[j]:
                j = jj
        top_box[0] = np.float32(top)
        if col_bits[j] <= 0 or col_bits[j] < top_bits[0]:
            return top, top_i, top_j  # every remaining column's bound is below the maximum found
        # The column's best-bounded point first: it lifts the maximum, and the bound then rules
        # out most of the rest without an exp.
        o = j * nu
        first = 0
        while bits[o + first] != col_bits[j]:
            first += 1
        col_bits[j] = -1
        ws = w_s[j]
        for step in range(-1, nu):
            i = first if step < 0 else step
            if step == first or bound[o + i] < top:
                continue
            hi = h[k, n, j, i]
            w = w_u[nw, k, i]
            t = float(w if w < ws else ws) * hi
            v = t * cox_gain_at(hi - h[kp, n, j, i], beta) if cox else t
            if v > top or (v == top and v > 0.0 and i * ns + j < top_i * ns + top_j):
                top, top_i, top_j = v, i, j


@numba.njit(cache=True, nogil=True, boundscheck=False)
def lattice_max(
    h: np.ndarray,  # [K, N, ns, nu] float32: H_k sampled at the lattice (grid_sample's output)
    w_u: np.ndarray,  # [N, K, nu] float32
    w_s: np.ndarray,  # [ns] float32
    beta: float,
    best: np.ndarray,  # out [N, K] float64: max over the lattice of P_k(C) * exp(beta * dP_k)
    best_i: np.ndarray,  # out [N, K] int64: lattice row of that maximum
    best_j: np.ndarray,  # out [N, K] int64: its column (ties: the smallest i * ns + j, as torch's argmax)
    c0: int,  # h holds candidates c0, c0 + 1, ...
) -> None:
    """Branch and bound over the lattice columns of each candidate and step."""
    k_len, n_cand, ns, nu = h.shape
    bound = np.empty(ns * nu, dtype=np.float32)
    col_bits = np.empty(ns, dtype=np.int32)
    top_box = np.empty(1, dtype=np.float32)
    for n in range(n_cand):
        for k in range(k_len):
            cox = beta != 0.0 and k > 0
            kp = k - 1 if cox else k
            c_up = np.float32(math.expm1(beta) if cox else 0.0)
            c_down = np.float32(-math.expm1(-beta) if cox else 0.0)
            _column_bounds(h, w_u, w_s, n, c0 + n, k, kp, c_up, c_down, bound, col_bits)
            best[c0 + n, k], best_i[c0 + n, k], best_j[c0 + n, k] = _search(
                h, w_u, w_s, n, c0 + n, k, kp, beta, cox, bound, col_bits, top_box
            )


@numba.njit(cache=True, nogil=True)
def summarise(
    best: np.ndarray,  # [N, K] from lattice_max; scaled in place to PORA_k
    best_i: np.ndarray,
    best_j: np.ndarray,
    beta: float,
    position: np.ndarray,  # [N, K, 2] world
    heading: np.ndarray,  # [N, K] world
    u0: float,
    s0: float,
    res: float,
    inside: np.ndarray,  # [N, K] int64
    phi_cells: np.ndarray,  # [N, K] Phi_k's lattice cell count
    score: np.ndarray,  # out [N]
    peak_k: np.ndarray,  # out [N] int64
    peak_xy: np.ndarray,  # out [N, 2]
    coverage: np.ndarray,  # out [N]
) -> None:
    """PORA_k (the 1 / exp(beta) applied), the score, its step and world position, the coverage."""
    n_cand, k_len = best.shape
    scale = cox_scale(beta)
    for n in range(n_cand):
        top_k = 0
        cov = np.inf
        for k in range(k_len):
            if beta != 0.0 and k > 0:
                best[n, k] *= scale
            if best[n, k] > best[n, top_k]:
                top_k = k
            cov = min(cov, inside[n, k] / phi_cells[n, k])
        pu, ps = u0 + best_i[n, top_k] * res, s0 + best_j[n, top_k] * res
        c, s = math.cos(heading[n, top_k]), math.sin(heading[n, top_k])
        score[n] = best[n, top_k]
        peak_k[n] = top_k
        peak_xy[n, 0] = position[n, top_k, 0] + c * pu - s * ps
        peak_xy[n, 1] = position[n, top_k, 1] + s * pu + c * ps
        coverage[n] = cov
