"""Oriented rectangles: corners and the separating-axis overlap test, broadcast over any batch shape."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["corners", "overlap"]


def corners(x: np.ndarray, y: np.ndarray, heading: np.ndarray, length: np.ndarray, width: np.ndarray) -> np.ndarray:
    """Corners [..., 4, 2] (front-left, front-right, rear-right, rear-left) of centred rectangles."""
    c, s = np.cos(heading), np.sin(heading)
    hl, hw = 0.5 * np.asarray(length), 0.5 * np.asarray(width)
    du = np.stack([hl, hl, -hl, -hl], axis=-1)
    dv = np.stack([hw, -hw, -hw, hw], axis=-1)
    du, dv = np.broadcast_arrays(du, dv)
    cx = np.asarray(x)[..., None] + c[..., None] * du - s[..., None] * dv
    cy = np.asarray(y)[..., None] + s[..., None] * du + c[..., None] * dv
    return np.stack([cx, cy], axis=-1)


def overlap(
    xa: ArrayLike,
    ya: ArrayLike,
    ha: ArrayLike,
    la: ArrayLike,
    wa: ArrayLike,
    xb: ArrayLike,
    yb: ArrayLike,
    hb: ArrayLike,
    lb: ArrayLike,
    wb: ArrayLike,
) -> np.ndarray:
    """Whether rectangle a overlaps rectangle b (touching counts), broadcasting all arguments.

    Separating axes: the two axes of each rectangle. Along an axis n, the projections of the
    centres are |d . n| apart and the half-extents add up to the sum of each box's support.
    """
    dx, dy = np.asarray(xb) - np.asarray(xa), np.asarray(yb) - np.asarray(ya)
    ca, sa, cb, sb = np.cos(ha), np.sin(ha), np.cos(hb), np.sin(hb)
    hla, hwa, hlb, hwb = 0.5 * np.asarray(la), 0.5 * np.asarray(wa), 0.5 * np.asarray(lb), 0.5 * np.asarray(wb)
    cab = np.abs(ca * cb + sa * sb)  # |cos(ha - hb)|
    sab = np.abs(sa * cb - ca * sb)  # |sin(ha - hb)|
    sep = np.abs(dx * ca + dy * sa) > hla + hlb * cab + hwb * sab
    sep |= np.abs(-dx * sa + dy * ca) > hwa + hlb * sab + hwb * cab
    sep |= np.abs(dx * cb + dy * sb) > hlb + hla * cab + hwa * sab
    sep |= np.abs(-dx * sb + dy * cb) > hwb + hla * sab + hwa * cab
    return np.asarray(~sep)
