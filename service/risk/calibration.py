"""Calibrating the Cox coefficient beta (SPEC section 6, the paper's two ways).

From labelled episodes with known collision times t_c (the collision step k_c):

    beta* = argmax_beta  P^_{t_c}(beta)
            s.t.  P^_{t_k} in [0, 1]          for all k      (holds for every beta >= 0)
                  P^_{t_c} >= P^_{t_k}        for all k

over many episodes: the constraint is asked of as many episodes as possible (the share that
satisfies it is maximised first), then the mean risk at the collision step; ties go to the
smaller beta (the least adjustment that explains the data). The search is a grid over
[0, beta_max], exact for each grid value.

By simulation: beta* = argmin_beta J(beta) for a collision cost J measured over episodes;
`golden_section` minimises a unimodal J with few (expensive) evaluations.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from service.risk.cox import cox_gain, cox_scale

__all__ = ["CalibrationResult", "LabelledEpisode", "calibrate_labelled", "golden_section", "pora_series"]


@dataclass(frozen=True)
class LabelledEpisode:
    """One episode's beta-independent PORA terms along the AV's trajectory."""

    p_collision: np.ndarray  # [K, P] P_k(C) over the lattice cells
    h: np.ndarray  # [K, P] h_k on the same cells
    collision_step: int  # k_c, 0-based


@dataclass(frozen=True)
class CalibrationResult:
    beta: float
    satisfied_share: float  # share of episodes whose risk peaks at the collision step
    mean_risk_at_collision: float
    betas: np.ndarray
    shares: np.ndarray
    mean_risks: np.ndarray


def pora_series(p_collision: np.ndarray, h: np.ndarray, betas: np.ndarray) -> np.ndarray:
    """PORA_k for each beta: [B, K] from P_k(C) [K, P] and h_k [K, P]."""
    p = torch.as_tensor(p_collision, dtype=torch.float64)
    hh = torch.as_tensor(h, dtype=torch.float64)
    b = torch.as_tensor(np.asarray(betas, dtype=np.float64))
    first = p[0].max().expand(b.numel())[:, None]
    if p.shape[0] == 1:
        return first.numpy()
    gain = cox_gain(hh[1:][None], hh[:-1][None], b[:, None, None])  # [B, K-1, P]
    scale = torch.tensor([cox_scale(float(x)) for x in b], dtype=torch.float64)
    rest = (p[1:][None] * gain).amax(dim=2) * scale[:, None]  # [B, K-1]
    return torch.cat([first, rest], dim=1).numpy()


def calibrate_labelled(
    episodes: Sequence[LabelledEpisode], beta_max: float = 10.0, beta_step: float = 0.05
) -> CalibrationResult:
    if not episodes:
        raise ValueError("no episodes to calibrate on")
    betas = np.arange(0.0, beta_max + 1e-12, beta_step)
    ok = np.zeros((len(episodes), betas.size), dtype=bool)
    risk = np.zeros((len(episodes), betas.size))
    for e, ep in enumerate(episodes):
        series = pora_series(ep.p_collision, ep.h, betas)  # [B, K]
        at_c = series[:, ep.collision_step]
        ok[e] = at_c >= series.max(axis=1) - 1e-12
        risk[e] = at_c
    shares = ok.mean(axis=0)
    means = risk.mean(axis=0)
    best_share = shares.max()
    candidates = np.nonzero(shares >= best_share - 1e-12)[0]
    best_mean = means[candidates].max()
    pick = int(candidates[np.nonzero(means[candidates] >= best_mean - 1e-12)[0][0]])
    return CalibrationResult(
        beta=float(betas[pick]),
        satisfied_share=float(shares[pick]),
        mean_risk_at_collision=float(means[pick]),
        betas=betas,
        shares=shares,
        mean_risks=means,
    )


def golden_section(
    f: Callable[[float], float], lo: float, hi: float, tol: float = 0.05, max_evaluations: int | None = None
) -> tuple[float, float]:
    """(argmin, min) over the points evaluated by a golden-section search of a unimodal f on [lo, hi],
    until the bracket is narrower than tol or f has been called max_evaluations times (>= 2)."""
    inv_phi = (math.sqrt(5) - 1) / 2
    a, b = lo, hi
    c, d = b - inv_phi * (b - a), a + inv_phi * (b - a)
    fc, fd = f(c), f(d)
    best = min((fc, c), (fd, d))
    calls = 2
    while b - a > tol and (max_evaluations is None or calls < max_evaluations):
        if fc <= fd:  # ties keep the smaller side
            b, d, fd = d, c, fc
            c = b - inv_phi * (b - a)
            fc = f(c)
            best = min(best, (fc, c))
        else:
            a, c, fc = c, d, fd
            d = a + inv_phi * (b - a)
            fd = f(d)
            best = min(best, (fd, d))
        calls += 1
    return best[1], best[0]
