"""Map-derived work that repeats while the map does: keyed by the map's content, bounded, thread-safe.

A vehicle asks about the same map region request after request; resampling its polylines and
rasterising its drivable area each time is most of the map's cost. The keys are the map's
exact numbers (bytes, compared in full on a hash match), so a hit gives what a recomputation
would, bit for bit.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable
from typing import Generic, TypeVar

import numpy as np

from service.contract.schemas import MapData

__all__ = ["BoundedCache", "drivable_key", "polyline_sources"]

K = TypeVar("K")
V = TypeVar("V")

# Kind codes of the raw polylines, as `features.POLYLINE_KINDS` numbers them.
CENTERLINE, BOUNDARY, DRIVABLE, CROSSWALK = 0, 1, 2, 3


class BoundedCache(Generic[K, V]):
    """A least-recently-used map of at most `maxsize` entries; `get_or_make` computes a miss once."""

    def __init__(self, maxsize: int):
        self.maxsize = maxsize
        self._data: OrderedDict[K, V] = OrderedDict()
        self._lock = threading.Lock()

    def get_or_make(self, key: K, make: Callable[[], V]) -> V:
        with self._lock:
            if key in self._data:
                self._data.move_to_end(key)
                return self._data[key]
        value = make()  # outside the lock: a miss must not stall other requests' hits
        with self._lock:
            self._data[key] = value
            self._data.move_to_end(key)
            while len(self._data) > self.maxsize:
                self._data.popitem(last=False)
        return value

    def __len__(self) -> int:
        return len(self._data)

    def clear(self) -> None:
        with self._lock:
            self._data.clear()


def polyline_sources(m: MapData | None) -> tuple[list[list[list[float]]], list[int], bytes]:
    """The map's polylines in feature order (lanes: centreline, boundaries; areas; crosswalks),
    their kind codes, and a content key (every point and every kind, as bytes).

    Area and crosswalk polygons are returned open (the caller closes them).
    """
    polys: list[list[list[float]]] = []
    kinds: list[int] = []
    if m is not None:
        for lane in m.lanes:
            polys.append(lane.centerline)
            kinds.append(CENTERLINE)
            for b in (lane.left_boundary, lane.right_boundary):
                if b is not None and len(b) >= 2:
                    polys.append(b)
                    kinds.append(BOUNDARY)
        for a in m.drivable_areas:
            polys.append(a.polygon)
            kinds.append(DRIVABLE)
        for cw in m.crosswalks:
            polys.append(cw.polygon)
            kinds.append(CROSSWALK)
    if not polys:
        return polys, kinds, b""
    pts = np.array([pt for p in polys for pt in p], dtype=np.float64)
    # The count first, so the byte string parses one way only.
    shape = np.array([len(polys), *kinds, *(len(p) for p in polys)], dtype=np.int64)
    return polys, kinds, shape.tobytes() + pts.tobytes()


def drivable_key(m: MapData | None) -> bytes:
    """A content key of the map's drivable-area polygons (every vertex, every polygon's size)."""
    areas = m.drivable_areas if m is not None else []
    if not areas:
        return b""
    pts = np.array([pt for a in areas for pt in a.polygon], dtype=np.float64)
    shape = np.array([len(areas), *(len(a.polygon) for a in areas)], dtype=np.int64)
    return shape.tobytes() + pts.tobytes()
