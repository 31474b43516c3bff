"""PORA, the Probabilistic Occupancy Risk Assessment, batched over candidates x steps x cells.

For each candidate and step k (SPEC section 6):

    h_k(u, s)   = H_k resampled in the AV frame at t_k over Phi_k       (av_centred.py)
    P_k(C)      = P(C|O)(u, s) * h_k(u, s)                              (collision_probability.py)
    P*_k        = P_k(C) * exp(beta * (h_k - h_{k-1})) / exp(beta), k >= 2   (cox.py)
    PORA_k      = max over cells of P*_k;   score = max_k PORA_k

The lattice is shared by every step of a candidate (u = i * res, s = j * res, spanning the
largest Phi_k), so h_{k-1} "at the same AV-relative offsets in the AV frame at t_{k-1}" is
the lattice sampled at step k-1. Offsets beyond Phi_k's front edge get P(C|O) = 0.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from service.occupancy.grid import GridSpec
from service.risk.av_centred import extent_counts, extent_reach, sample_av_frame
from service.risk.collision_probability import axis_weights
from service.risk.cox import cox_gain, cox_scale
from service.risk.pora_fused import lattice_max, lattice_points, summarise
from service.risk.safety_box import BoxGeometry
from service.risk.stopping_sight_distance import stopping_sight_distance

__all__ = [
    "CollisionTerms",
    "PoraConfig",
    "PoraOutput",
    "collision_terms",
    "decide",
    "lattice",
    "lattice_bounds",
    "pora",
]


@dataclass(frozen=True)
class PoraConfig:
    beta: float = 1.0  # Cox coefficient, >= 0
    reaction_time_s: float = 1.0  # r, s
    decel_mps2: float = 3.4  # a, m/s^2
    weighting: str = "linear"  # f, by name (collision_probability.WEIGHTINGS)
    resolution_m: float | None = None  # AV-centred lattice spacing; None: the heatmap's


@dataclass(frozen=True)
class PoraOutput:
    """Arrays over N candidates and K steps."""

    per_step: np.ndarray  # [N, K] PORA_k
    score: np.ndarray  # [N]
    peak_step: np.ndarray  # [N] 0-based k of the maximum
    peak_xy: np.ndarray  # [N, 2] world position of the peak cell
    coverage: np.ndarray  # [N] share of Phi cells inside the heatmap extent, minimum over k


def decide(score: float, abort_threshold: float = 0.65, brake_threshold: float = 0.9) -> str:
    """The paper's decision rule: continue below abort, abort from it, brake from brake."""
    if score >= brake_threshold:
        return "brake"
    if score >= abort_threshold:
        return "abort"
    return "continue"


def lattice_bounds(
    box: BoxGeometry, u_front_max: float, res: float, reach: tuple[float, float, float] | None = None
) -> tuple[int, int, int]:
    """Index bounds (i_lo, i_hi, j_hi) of the lattice u_i = i * res, s_j = j * res, |j| <= j_hi.

    It spans Phi's rear edge to `u_front_max` and Phi's half-width. `reach` = (u_lo, u_hi, s_abs):
    how far the heatmap's extent can lie from any candidate state along and across its heading.
    Offsets beyond it read 0 and cannot raise a score, so the lattice stops there: a candidate at
    200 m/s (a 6 km safety box) costs no more than one at 30 m/s.
    """
    u_lo, u_hi, s_hi = box.u_back, u_front_max, box.s_half
    if reach is not None:
        u_lo, u_hi, s_hi = max(u_lo, reach[0]), min(u_hi, reach[1]), min(s_hi, reach[2])
    i_lo = math.ceil(u_lo / res - 1e-9)
    i_hi = max(math.floor(u_hi / res + 1e-9), i_lo)
    j_hi = max(math.floor(s_hi / res + 1e-9), 0)
    return i_lo, i_hi, j_hi


def lattice(
    box: BoxGeometry, u_front_max: float, res: float, reach: tuple[float, float, float] | None = None
) -> tuple[torch.Tensor, torch.Tensor, int]:
    """The AV-frame offsets (u [nu], s [ns]) of `lattice_bounds`, and j_hi."""
    i_lo, i_hi, j_hi = lattice_bounds(box, u_front_max, res, reach)
    u = torch.arange(i_lo, i_hi + 1, dtype=torch.float64) * res
    s = torch.arange(-j_hi, j_hi + 1, dtype=torch.float64) * res
    return u, s, j_hi


def _phi_cells(box: BoxGeometry, u_front: np.ndarray, res: float) -> np.ndarray:
    """Phi_k's lattice cell count [N, K], analytic: the lattice may stop short of Phi where the
    heatmap's extent ends, and those cells count as outside it."""
    i_back = math.ceil(box.u_back / res - 1e-9)
    rows_phi = np.maximum(np.floor(u_front / res + 1e-9) - i_back + 1, 1)
    return rows_phi * (2 * math.floor(box.s_half / res + 1e-9) + 1)


@dataclass(frozen=True)
class CollisionTerms:
    """The beta-independent part of PORA on the AV-centred lattice."""

    p_collision: torch.Tensor  # [N, K, nu, ns] P_k(C) = P(C|O) * h_k
    h: torch.Tensor  # [N, K, nu, ns] h_k
    u: torch.Tensor  # [nu] offsets along the heading, m
    s: torch.Tensor  # [ns] offsets to the left, m
    coverage: np.ndarray  # [N]


def collision_terms(
    heatmaps: torch.Tensor,
    geometry: GridSpec,
    position: np.ndarray,
    velocity: np.ndarray,
    heading: np.ndarray,
    box: BoxGeometry,
    config: PoraConfig,
) -> CollisionTerms:
    """h_k and P_k(C) for every candidate, step and lattice cell, and the coverage."""
    dev = heatmaps.device
    res = config.resolution_m or geometry.resolution_m
    speed = np.hypot(velocity[..., 0], velocity[..., 1])
    u_front = box.u_front_base + stopping_sight_distance(speed, config.reaction_time_s, config.decel_mps2)  # [N, K]
    u, s, j_hi = lattice(box, float(u_front.max()), res, extent_reach(geometry, position, heading))
    h = sample_av_frame(heatmaps, geometry, position, heading, u, s)  # [N, K, nu, ns]
    w_u, w_s = axis_weights(u.numpy(), s.numpy(), u_front, box, config.weighting)
    p = torch.minimum(torch.from_numpy(w_u).to(dev)[..., None], torch.from_numpy(w_s).to(dev)).mul_(h)
    # Coverage counted per lattice row, exactly, against the cells of Phi_k. Phi_k's cell count is
    # analytic (the lattice may stop short of Phi where the extent ends: those cells are outside).
    u_np = u.numpy()
    in_front = u_np[None, None, :] <= u_front[..., None] + 1e-6  # [N, K, nu]
    inside = extent_counts(geometry, position, heading, u_np, j_hi, res)
    coverage = ((inside * in_front).sum(-1) / _phi_cells(box, u_front, res)).min(axis=1)
    return CollisionTerms(p_collision=p, h=h, u=u, s=s, coverage=coverage)


def pora(
    heatmaps: torch.Tensor,
    geometry: GridSpec,
    position: np.ndarray,
    velocity: np.ndarray,
    heading: np.ndarray,
    box: BoxGeometry,
    config: PoraConfig | None = None,
    backend: str = "auto",
) -> PoraOutput:
    """PORA for N candidates at the K heatmap times.

    heatmaps: [K, rows, cols] in [0, 1]; position, velocity: [N, K, 2] in the world frame;
    heading: [N, K] (slow steps already resolved, see trajectory.resolve_headings).
    backend: "fused" (the compiled CPU passes around grid_sample, pora_fused.py), "torch" (batched
    tensor operations on `heatmaps.device`, CUDA when the caller put it there), or "auto": fused
    on the CPU, torch elsewhere. Both compute the same quantities (docs/risk.md).
    """
    cfg = config or PoraConfig()
    if cfg.beta < 0:
        raise ValueError("beta must be >= 0")
    if backend not in ("auto", "fused", "torch"):
        raise ValueError(f"backend must be auto, fused or torch, not {backend!r}")
    if backend == "fused" or (backend == "auto" and heatmaps.device.type == "cpu"):
        return _pora_fused(heatmaps, geometry, position, velocity, heading, box, cfg)
    return _pora_torch(heatmaps, geometry, position, velocity, heading, box, cfg)


def _peak_world(
    position: np.ndarray, heading: np.ndarray, peak_k: np.ndarray, pu: np.ndarray, ps: np.ndarray
) -> np.ndarray:
    """World position [N, 2] of AV-frame offsets (pu, ps) from each candidate's state at its peak step."""
    idx = np.arange(position.shape[0])
    hk, pos = heading[idx, peak_k], position[idx, peak_k]
    return np.stack(
        [pos[:, 0] + np.cos(hk) * pu - np.sin(hk) * ps, pos[:, 1] + np.sin(hk) * pu + np.cos(hk) * ps], axis=1
    )


@functools.lru_cache(maxsize=64)
def _flat_lattice(nu: int, ns: int) -> tuple[np.ndarray, np.ndarray]:
    """(i, j) of the flat lattice point p = j * nu + i, as floats (the kernels' layout)."""
    p = np.arange(nu * ns)
    fi, fj = (p % nu).astype(np.float64), (p // nu).astype(np.float64)
    fi.flags.writeable = fj.flags.writeable = False
    return fi, fj


_CHUNK_POINTS = 1 << 15  # lattice points per pass of the CPU path (256 KiB of grid: it stays in L2)


def _pora_fused(
    heatmaps: torch.Tensor,
    geometry: GridSpec,
    position: np.ndarray,
    velocity: np.ndarray,
    heading: np.ndarray,
    box: BoxGeometry,
    cfg: PoraConfig,
) -> PoraOutput:
    # One memory layout and dtype in, so each kernel has one compiled (and disk-cached) signature:
    # a strided view would compile a second one, seconds, on the first request that sends it.
    position = np.ascontiguousarray(position, dtype=np.float64)
    heading = np.ascontiguousarray(heading, dtype=np.float64)
    velocity = np.asarray(velocity, dtype=np.float64)
    res = cfg.resolution_m or geometry.resolution_m
    speed = np.hypot(velocity[..., 0], velocity[..., 1])
    u_front = box.u_front_base + stopping_sight_distance(speed, cfg.reaction_time_s, cfg.decel_mps2)  # [N, K]
    i_lo, i_hi, j_hi = lattice_bounds(box, float(u_front.max()), res, extent_reach(geometry, position, heading))
    u = np.arange(i_lo, i_hi + 1) * res
    s = np.arange(-j_hi, j_hi + 1) * res
    w_u, w_s = axis_weights(u, s, u_front, box, cfg.weighting)
    n_front = np.searchsorted(u, u_front + 1e-6, side="right")  # rows with u <= Phi_k's front edge
    n, k_len = u_front.shape
    nu, ns = len(u), len(s)
    inside = np.empty((n, k_len), dtype=np.int64)
    best = np.empty((n, k_len))
    best_i = np.empty((n, k_len), dtype=np.int64)
    best_j = np.empty((n, k_len), dtype=np.int64)
    beta = float(cfg.beta) if k_len > 1 else 0.0
    fi, fj = _flat_lattice(nu, ns)
    heat = heatmaps.detach().to(dtype=torch.float32)[:, None]
    g = geometry
    frame = np.array(
        [g.origin_x, g.origin_y, g.yaw, u[0], s[0], res, g.x_min, g.y_min, g.resolution_m, g.rows, g.cols],
        dtype=np.float64,
    )
    # Candidates in chunks, so that a chunk's grid and samples stay in the cache between the passes;
    # one grid buffer serves every chunk (torch's allocator: numpy would ask for huge pages, and
    # zeroing a fresh 2 MiB page on first touch costs more than writing the grid).
    chunk = max(1, _CHUNK_POINTS // (k_len * ns * nu))
    grid = torch.empty((k_len, 1, min(chunk, n) * ns * nu, 2), dtype=torch.float32)
    for c0 in range(0, n, chunk):
        c1 = min(n, c0 + chunk)
        gc = grid if c1 - c0 == grid.shape[2] // (ns * nu) else torch.empty((k_len, 1, (c1 - c0) * ns * nu, 2))
        lattice_points(position, heading, frame, fi, fj, ns, n_front, c0, c1, gc.numpy().reshape(-1), inside)
        h = F.grid_sample(heat, gc, mode="bilinear", padding_mode="zeros", align_corners=False)
        lattice_max(h.numpy().reshape(k_len, c1 - c0, ns, nu), w_u, w_s, beta, best, best_i, best_j, c0)
    score, peak_k, peak_xy, coverage = np.empty(n), np.empty(n, dtype=np.int64), np.empty((n, 2)), np.empty(n)
    phi = _phi_cells(box, u_front, res)
    summarise(
        best, best_i, best_j, beta, position, heading, u[0], s[0], res, inside, phi, score, peak_k, peak_xy, coverage
    )
    return PoraOutput(per_step=best, score=score, peak_step=peak_k, peak_xy=peak_xy, coverage=coverage)


def _pora_torch(
    heatmaps: torch.Tensor,
    geometry: GridSpec,
    position: np.ndarray,
    velocity: np.ndarray,
    heading: np.ndarray,
    box: BoxGeometry,
    cfg: PoraConfig,
) -> PoraOutput:
    terms = collision_terms(heatmaps, geometry, position, velocity, heading, box, cfg)
    p, h = terms.p_collision, terms.h
    n, k_len, nu, ns = p.shape
    dev = p.device
    cox = cfg.beta != 0.0 and k_len > 1
    if cox:
        # The gain per cell now; the constant scale factors out of the max and is applied to PORA_k.
        p[:, 1:].mul_(cox_gain(h[:, 1:], h[:, :-1], cfg.beta))
    flat = p.reshape(n, k_len, nu * ns)
    per_step = flat.amax(dim=2)  # [N, K]; the argmax is needed only at each candidate's peak step
    if cox:
        per_step[:, 1:] *= cox_scale(cfg.beta)
    score, peak_k = per_step.max(dim=1)
    cell = flat[torch.arange(n, device=dev), peak_k].argmax(dim=1).cpu().numpy()
    peak_k_np = peak_k.cpu().numpy()
    return PoraOutput(
        per_step=per_step.cpu().numpy().astype(np.float64),
        score=score.cpu().numpy().astype(np.float64),
        peak_step=peak_k_np,
        peak_xy=_peak_world(position, heading, peak_k_np, terms.u.numpy()[cell // ns], terms.s.numpy()[cell % ns]),
        coverage=terms.coverage,
    )
