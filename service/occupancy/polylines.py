"""Real maps as recorded: long polylines resampled to the model's spacing (SPEC section 4).

Recorded maps (Waymo, nuScenes) draw a lane with a point every few decimetres, so one lane can
have hundreds of points. Nothing downstream needs that density: the encoder cuts every polyline
into pieces of at most `FeatureConfig.polyline_max_len_m` and resamples each to
`polyline_points` points (`MODEL_SPACING_M` apart), and the drivable raster works at the grid's
0.5 m. So a polyline with more points than a threshold is resampled to at most that spacing,
keeping its end points and its corners (vertices where the direction turns by more than
`CORNER_DEG`), and the request is bounded by its total point count and body size instead.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from typing import TypeVar

import numpy as np

from service.contract.limits import Limits
from service.contract.schemas import Crosswalk, DrivableArea, Lane, MapData, Scene
from service.occupancy.features import FeatureConfig

__all__ = ["CORNER_DEG", "MODEL_SPACING_M", "admit_map", "resample_map", "resample_polyline"]

T = TypeVar("T")

_FC = FeatureConfig()
MODEL_SPACING_M: float = _FC.polyline_max_len_m / (_FC.polyline_points - 1)  # 30 m / 9 = 3.33 m
CORNER_DEG: float = 20.0  # a vertex turning more than this is kept exactly (a drivable area's corner)


def resample_polyline(
    points: Sequence[Sequence[float]] | np.ndarray,
    spacing_m: float = MODEL_SPACING_M,
    closed: bool = False,
    corner_deg: float = CORNER_DEG,
) -> np.ndarray:
    """The polyline (or, `closed`, the polygon ring) resampled by arc length: [N', 2].

    Split at its corners (turn > `corner_deg`, and the end points), each span is replaced by
    ceil(length / spacing) + 1 evenly spaced points on it, so consecutive points are at most
    `spacing_m` apart and every corner stays where it was. A closed ring is returned open
    again (its first point not repeated). Repeated points (zero-length segments) are dropped.
    """
    p = np.asarray(points, dtype=np.float64)[:, :2]
    if closed:
        p = np.concatenate([p, p[:1]])
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 0])
    p, seg = p[keep], seg[seg > 0]
    if len(p) < 2:
        return p[:, :2].copy()
    d = np.diff(p, axis=0) / seg[:, None]
    turn = np.degrees(np.arccos(np.clip((d[:-1] * d[1:]).sum(axis=1), -1.0, 1.0)))  # at vertices 1..n-2
    knots = np.concatenate([[0], 1 + np.flatnonzero(turn > corner_deg), [len(p) - 1]])
    s = np.concatenate([[0.0], np.cumsum(seg)])
    out = [p[:1]]
    for a, b in itertools.pairwise(knots):
        length = s[b] - s[a]
        n = max(1, math.ceil(length / spacing_m - 1e-9))
        q = s[a] + length * np.arange(1, n + 1) / n
        q[-1] = s[b]  # exactly the knot
        xs = np.interp(q, s[a : b + 1], p[a : b + 1, 0])
        ys = np.interp(q, s[a : b + 1], p[a : b + 1, 1])
        out.append(np.stack([xs, ys], axis=-1))
        out[-1][-1] = p[b]
    res = np.concatenate(out)
    return res[:-1] if closed else res


def resample_map(m: MapData, above_points: int, spacing_m: float = MODEL_SPACING_M) -> MapData:
    """The map with every polyline of more than `above_points` points resampled; `m` itself when none is."""

    def fit(line: list[list[float]] | None, closed: bool, minimum: int) -> list[list[float]] | None:
        if line is None or len(line) <= above_points:
            return line
        out = resample_polyline(line, spacing_m, closed=closed)
        return out.tolist() if len(out) >= minimum else line

    if all(
        len(x) <= above_points
        for x in [
            *(a.polygon for a in m.drivable_areas),
            *(c.polygon for c in m.crosswalks),
            *(ln.centerline for ln in m.lanes),
            *(ln.left_boundary or () for ln in m.lanes),
            *(ln.right_boundary or () for ln in m.lanes),
        ]
    ):
        return m
    lanes = [
        Lane.model_construct(
            id=ln.id,
            centerline=fit(ln.centerline, False, 2),
            left_boundary=fit(ln.left_boundary, False, 2),
            right_boundary=fit(ln.right_boundary, False, 2),
        )
        for ln in m.lanes
    ]
    areas = [DrivableArea.model_construct(polygon=fit(a.polygon, True, 3)) for a in m.drivable_areas]
    cws = [Crosswalk.model_construct(id=c.id, polygon=fit(c.polygon, True, 3)) for c in m.crosswalks]
    return MapData.model_construct(lanes=lanes, drivable_areas=areas, crosswalks=cws)


def admit_map(request: T, limits: Limits | None = None) -> T:
    """The request with its scene's polylines of more than `max_polyline_points` points resampled
    (`resample_map`); the request itself when there are none. After `check_limits`."""
    lim = limits or Limits()
    scene = getattr(request, "scene", None)
    if not isinstance(scene, Scene) or scene.map is None:
        return request
    fitted = resample_map(scene.map, lim.max_polyline_points)
    if fitted is scene.map:
        return request
    return request.model_copy(update={"scene": scene.model_copy(update={"map": fitted})})  # type: ignore[attr-defined]
