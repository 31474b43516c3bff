"""Conditional collision probability P(C|O)(u, s) over the safety box.

    P(C|O) = 1           inside phi
           = 0           outside Phi
           = f(d_u, d_s) in between,

where d_u (likewise d_s) is the fraction of the way from phi's edge to Phi's edge on that
side, 0 on phi's boundary and 1 on Phi's. `f` is a named, replaceable weighting; the default
`linear` is f = 1 - max(d_u, d_s). The paper calibrates f from data; register a new one in
WEIGHTINGS, and its name in the contract's WEIGHTING_NAMES, to use it by name. A weighting must
be non-increasing on [0, 1] with f(0) = 1, so that f(max(d_u, d_s)) = min(f(d_u), f(d_s)): the
fast path applies f per axis and takes the minimum, which is what makes P(C|O) separable. The
weights are small arrays (per lattice row and column), so they are computed in numpy and handed
to torch once.
"""

from __future__ import annotations

from collections.abc import Callable

import numba
import numpy as np

from service.risk.safety_box import BoxGeometry

__all__ = ["WEIGHTINGS", "axis_weights", "collision_probability"]

Weighting = Callable[[np.ndarray], np.ndarray]  # d = max(d_u, d_s) in [0, 1] -> f in [0, 1]

WEIGHTINGS: dict[str, Weighting] = {
    "linear": lambda d: 1.0 - d,
    "quadratic": lambda d: 1.0 - d * d,  # keeps more weight near phi, falls fast near Phi's edge
    "cosine": lambda d: 0.5 * (1.0 + np.cos(np.pi * d)),
    "uniform": lambda d: np.ones_like(d),  # every cell of Phi counts fully (most conservative)
}


def _fraction(dist_past_phi: np.ndarray, band: np.ndarray | float) -> np.ndarray:
    """Fraction of the phi -> Phi band crossed; 0 inside phi. A zero-width band gives 0."""
    band_a = np.asarray(band, dtype=np.float64)
    safe = np.where(band_a > 0, band_a, 1.0)
    return np.clip(np.where(band_a > 0, dist_past_phi / safe, 0.0), 0.0, 1.0)


def collision_probability(
    u: np.ndarray, s: np.ndarray, u_front: np.ndarray | float, box: BoxGeometry, weighting: str = "linear"
) -> np.ndarray:
    """P(C|O) at AV-frame offsets (u, s), broadcasting; `u_front` is Phi_k's front edge."""
    f = WEIGHTINGS[weighting]
    lh, wh = box.phi_u_half, box.phi_s_half
    uf = np.asarray(u_front, dtype=np.float64)
    d = np.maximum(
        np.maximum(_fraction(u - lh, uf - lh), _fraction(-lh - u, -lh - box.u_back)),
        _fraction(np.abs(s) - wh, box.s_half - wh),
    )
    in_big = (u >= box.u_back - 1e-6) & (u <= uf + 1e-6) & (np.abs(s) <= box.s_half + 1e-6)
    in_small = (np.abs(u) <= lh + 1e-6) & (np.abs(s) <= wh + 1e-6)
    p = np.where(in_small, 1.0, np.clip(f(d), 0.0, 1.0))
    return np.where(in_big | in_small, p, 0.0)


@numba.njit(cache=True, nogil=True, fastmath=True)
def _u_fraction(u: np.ndarray, u_front: np.ndarray, lh: float, u_back: float, out: np.ndarray) -> None:
    """d_u = max(front fraction, rear fraction) per (candidate-step m, lattice row i): [M, nu]."""
    rear_band = -lh - u_back
    for m in range(u_front.shape[0]):
        band = u_front[m] - lh
        inv = 1.0 / band if band > 0 else 0.0
        for i in range(u.shape[0]):
            front = (u[i] - lh) * inv
            rear = (-lh - u[i]) / rear_band if rear_band > 0 else 0.0
            d = front if front > rear else rear
            out[m, i] = 0.0 if d < 0.0 else (1.0 if d > 1.0 else d)


@numba.njit(cache=True, nogil=True)
def _zero_beyond(w: np.ndarray, n_front: np.ndarray) -> None:
    for m in range(w.shape[0]):
        w[m, n_front[m] :] = 0.0


def axis_weights(
    u: np.ndarray, s: np.ndarray, u_front: np.ndarray, box: BoxGeometry, weighting: str = "linear"
) -> tuple[np.ndarray, np.ndarray]:
    """P(C|O) in separable form: (w_u [..., nu], w_s [ns]) with P(C|O)(u_i, s_j) = min(w_u[i], w_s[j]).

    `u` [nu] (ascending) and `s` [ns] are lattice offsets inside Phi's rear and side edges;
    `u_front` [...] is Phi_k's front edge per candidate and step. Offsets beyond the front edge
    get w_u = 0. This runs on every PORA request, so the fractions are one compiled pass and
    only `f` itself is applied by numpy (any registered weighting works).
    """
    f = WEIGHTINGS[weighting]
    uf = np.asarray(u_front, dtype=np.float64)
    u = np.ascontiguousarray(u, dtype=np.float64)
    d = np.empty((uf.size, u.size), dtype=np.float32)
    _u_fraction(u, uf.reshape(-1), box.phi_u_half, box.u_back, d)
    w_u = np.asarray(f(d), dtype=np.float32)
    np.clip(w_u, 0.0, 1.0, out=w_u)
    _zero_beyond(w_u, np.searchsorted(u, uf.reshape(-1) + 1e-6, side="right"))
    w_s = np.clip(f(_fraction(np.abs(s) - box.phi_s_half, box.s_half - box.phi_s_half)), 0.0, 1.0)
    return w_u.reshape(*uf.shape, u.size), w_s.astype(np.float32)
