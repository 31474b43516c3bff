"""Long polylines are resampled to the model's spacing: on the line, corners and ends kept, no gap
wider than the spacing; short ones untouched (so every scene the limits used to accept is unchanged)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from service.contract.limits import map_points
from service.contract.schemas import DrivableArea, Lane, MapData
from service.occupancy.features import FeatureConfig
from service.occupancy.polylines import MODEL_SPACING_M, resample_map, resample_polyline


def _dist_to_polyline(q: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Slow reference: each query point's distance to the nearest segment of p."""
    out = np.full(len(q), np.inf)
    for a, b in itertools.pairwise(p):
        ab = b - a
        t = np.clip(((q - a) @ ab) / max(ab @ ab, 1e-300), 0.0, 1.0)
        out = np.minimum(out, np.linalg.norm(q - (a + t[:, None] * ab), axis=1))
    return out


def test_the_spacing_is_the_encoders() -> None:
    fc = FeatureConfig()
    assert pytest.approx(fc.polyline_max_len_m / (fc.polyline_points - 1)) == MODEL_SPACING_M


def test_a_dense_curve_is_resampled_on_itself_with_its_corner() -> None:
    rng = np.random.default_rng(0)
    th = np.linspace(0.0, np.pi / 2, 400)
    arc = np.stack([40 * np.cos(th), 40 * np.sin(th)], 1)  # 63 m quarter circle, 0.16 m apart
    leg = np.stack([np.zeros(300), np.linspace(40, 100, 300)], 1)[1:]  # then a straight leg
    leg[:, 0] -= rng.uniform(0, 1e-3, len(leg))
    p = np.concatenate([arc, leg])
    out = resample_polyline(p)
    assert len(out) < len(p) / 5
    scale = np.abs(p).max()
    tol = 64 * np.finfo(np.float64).eps * scale  # interpolation on a segment: a few roundings of the coordinates
    assert _dist_to_polyline(out, p).max() <= tol
    gaps = np.linalg.norm(np.diff(out, axis=0), axis=1)
    assert gaps.max() <= MODEL_SPACING_M * (1 + 1e-12)
    np.testing.assert_array_equal(out[0], p[0])
    np.testing.assert_array_equal(out[-1], p[-1])


def test_a_polygons_corners_stay_exactly() -> None:
    sq = []
    for a, b in [((0, 0), (50, 0)), ((50, 0), (50, 20)), ((50, 20), (0, 20)), ((0, 20), (0, 0))]:
        sq.append(np.linspace(a, b, 200, endpoint=False))
    ring = np.concatenate(sq)
    out = resample_polyline(ring, closed=True)
    for corner in [(0, 0), (50, 0), (50, 20), (0, 20)]:
        assert (np.abs(out - np.array(corner)).max(axis=1) == 0).any(), corner
    assert len(out) == 2 * int(np.ceil(50 / MODEL_SPACING_M)) + 2 * int(np.ceil(20 / MODEL_SPACING_M))
    closed = np.concatenate([out, out[:1]])
    assert np.linalg.norm(np.diff(closed, axis=0), axis=1).max() <= MODEL_SPACING_M * (1 + 1e-12)


def test_only_polylines_over_the_threshold_change() -> None:
    short = [[float(i), 0.0] for i in range(10)]
    long_ = [[0.1 * i, 1.0] for i in range(600)]
    m = MapData(
        lanes=[Lane(id="a", centerline=short), Lane(id="b", centerline=long_, left_boundary=short)],
        drivable_areas=[DrivableArea(polygon=[[0, 0], [1, 0], [1, 1]])],
    )
    assert resample_map(m, 600) is m  # nothing over: the very same object
    out = resample_map(m, 500)
    assert out.lanes[0].centerline == short and out.lanes[1].left_boundary == short
    assert out.drivable_areas[0].polygon == m.drivable_areas[0].polygon
    c = np.array(out.lanes[1].centerline)
    assert len(c) == int(np.ceil(59.9 / MODEL_SPACING_M)) + 1
    assert map_points(out) < map_points(m)
