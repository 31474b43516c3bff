"""Density (Density-Planner-style collision probability, no dynamic adjustment):

    density = max_k  max over the AV's footprint at t_k of H_k

With beta = 0, PORA itself is the other ablation.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from service.occupancy.grid import GridSpec
from service.risk.av_centred import extent_reach, sample_av_frame

__all__ = ["density"]


def density(
    heatmaps: torch.Tensor,
    geometry: GridSpec,
    position: np.ndarray,
    heading: np.ndarray,
    av_size: tuple[float, float],
    resolution_m: float | None = None,
) -> np.ndarray:
    """[N]: the largest occupancy under the AV's footprint over the K steps."""
    res = resolution_m or geometry.resolution_m
    # The footprint lattice, stopped where the heatmap's extent ends (beyond it H reads 0).
    u_lo, u_hi, s_abs = extent_reach(geometry, position, heading)
    lu_lo = math.ceil(max(-0.5 * av_size[0], u_lo) / res - 1e-9)
    lu_hi = max(math.floor(min(0.5 * av_size[0], u_hi) / res + 1e-9), lu_lo)
    ls = max(math.floor(min(0.5 * av_size[1], s_abs) / res + 1e-9), 0)
    u = torch.arange(lu_lo, lu_hi + 1, dtype=torch.float64) * res
    s = torch.arange(-ls, ls + 1, dtype=torch.float64) * res
    h = sample_av_frame(heatmaps, geometry, position, heading, u, s)
    return h.reshape(h.shape[0], -1).max(dim=1).values.cpu().numpy().astype(np.float64)
