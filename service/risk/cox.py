"""Cox-model adjustment of the collision probability by the change in occupancy.

    dP_k  = h_k - h_{k-1}                      (h_{k-1}: H_{k-1} at the same AV-relative offsets,
                                                in the AV frame at t_{k-1})
    P*_1  = P_1(C)
    P*_k  = P_k(C) * exp(beta * dP_k) / exp(beta)     for k >= 2

Dividing by exp(beta) is the paper's normalisation: with beta >= 0 and dP in [-1, 1] it keeps
P* in [0, 1]. A participant that stays put relative to the AV (dP = 0) is discounted by
1/e^beta; one that appears (dP > 0) is discounted less, one that leaves (dP < 0) more.

This is the factor's one home. Every user applies it factored, P*_k = P_k(C) * gain * scale:
the gain exp(beta * dP) per cell, the constant scale 1/exp(beta) once to the maximum over the
cells (max(c x) = c max(x) for c > 0), so PORA_k costs no exp of a constant per cell. The gain
comes in two forms of one expression: `cox_gain_at` for one cell inside the CPU kernels
(`pora_fused`), `cox_gain` for whole lattices (the torch form of PORA and the calibration).
numba's on-disk cache keys the kernels on their own file only: after editing this one, touch
`pora_fused.py` so they are compiled again with it.
"""

from __future__ import annotations

import math

import numba
import torch

__all__ = ["cox_gain", "cox_gain_at", "cox_scale"]


@numba.njit(cache=True, nogil=True)
def cox_gain_at(dp: float, beta: float) -> float:
    """exp(beta * dP) at one cell; compiled, so the kernels call it at no cost (and Python can too)."""
    return math.exp(beta * dp)


def cox_gain(h_now: torch.Tensor, h_prev: torch.Tensor, beta: float | torch.Tensor) -> torch.Tensor:
    """exp(beta * (h_k - h_{k-1})) over whole lattices; `beta` may be a tensor broadcasting over them."""
    # One new tensor, then in place: the lattices of 64 candidates hold half a million floats.
    gain = h_now - h_prev
    gain = gain * beta if isinstance(beta, torch.Tensor) else gain.mul_(beta)
    return gain.exp_()


@numba.njit(cache=True, nogil=True)
def cox_scale(beta: float) -> float:
    """1 / exp(beta): the normalisation, applied to the maximum over the cells of P_k(C) * gain."""
    return math.exp(-beta)
