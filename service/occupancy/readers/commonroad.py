"""CommonRoad scenarios (`data/real/commonroad/**.xml`; format versions 2018b and 2020a).

Root attribute `timeStepSize` (s). Dynamic obstacles are `dynamicObstacle` elements (2020a) or
`obstacle` elements with `<role>dynamic</role>` (2018b), each with a `type` (car, truck, bus,
bicycle, pedestrian, ...), a rectangle `shape` (length, width), an `initialState` and a
`trajectory` of states (position point x, y; orientation; velocity along the heading; integer
time step; each value `exact` or an interval, read as its midpoint). The map is the lanelets:
each is a SPEC lane (centre line = the mid-line of its left and right bounds) and its surface
(left bound + reversed right bound) a drivable area. A file has no recording vehicle: a scene is
seen from one of its obstacles.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from service.contract.schemas import DrivableArea, Lane, MapData, ParticipantType
from service.occupancy.readers.recording import RecordedTrack, Recording

__all__ = ["read_commonroad"]

_TYPES: dict[str, ParticipantType] = {
    "car": "vehicle",
    "priorityVehicle": "vehicle",
    "taxi": "vehicle",
    "truck": "truck",
    "bus": "bus",
    "motorcycle": "motorcyclist",
    "bicycle": "cyclist",
    "pedestrian": "pedestrian",
}


def _value(el: ET.Element | None) -> float:
    """An `exact` value, or the midpoint of an interval; NaN when absent."""
    if el is None:
        return math.nan
    ex = el.find("exact")
    if ex is not None and ex.text:
        return float(ex.text)
    lo, hi = el.find("intervalStart"), el.find("intervalEnd")
    if lo is not None and hi is not None and lo.text and hi.text:
        return 0.5 * (float(lo.text) + float(hi.text))
    return math.nan


def _points(bound: ET.Element | None) -> np.ndarray:
    if bound is None:
        return np.zeros((0, 2))
    pts = [(float(p.findtext("x", "nan")), float(p.findtext("y", "nan"))) for p in bound.findall("point")]
    return np.asarray(pts, dtype=np.float64).reshape(-1, 2)


def _resample(p: np.ndarray, n: int) -> np.ndarray:
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    q = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(q, s, p[:, 0]), np.interp(q, s, p[:, 1])], 1)


def _map(root: ET.Element) -> MapData:
    lanes, areas = [], []
    for ll in root.iter("lanelet"):
        left, right = _points(ll.find("leftBound")), _points(ll.find("rightBound"))
        if len(left) < 2 or len(right) < 2:
            continue
        n = max(len(left), len(right))
        centre = 0.5 * (_resample(left, n) + _resample(right, n))
        lanes.append(
            Lane(
                id=str(ll.get("id")),
                centerline=centre.tolist(),
                left_boundary=left.tolist(),
                right_boundary=right.tolist(),
            )
        )
        areas.append(DrivableArea(polygon=np.concatenate([left, right[::-1]]).tolist()))
    return MapData(lanes=lanes, drivable_areas=areas)


def _state(st: ET.Element, dt: float) -> tuple[float, float, float, float, float]:
    """(t_s, x, y, heading, speed) of one state element."""
    pos = st.find("position")
    pt = pos.find("point") if pos is not None else None
    x = float(pt.findtext("x", "nan")) if pt is not None else math.nan
    y = float(pt.findtext("y", "nan")) if pt is not None else math.nan
    return (_value(st.find("time")) * dt, x, y, _value(st.find("orientation")), _value(st.find("velocity")))


def read_commonroad(path: Path) -> Recording:
    """One scenario file as a Recording (its dynamic obstacles; the lanelet map)."""
    root = ET.parse(path).getroot()
    if root.tag != "commonRoad":
        raise ValueError(f"{path}: not a CommonRoad scenario (root <{root.tag}>)")
    dt = float(root.get("timeStepSize", "0.1"))
    obstacles = list(root.iter("dynamicObstacle")) + [
        o for o in root.iter("obstacle") if (o.findtext("role") or "").strip() == "dynamic"
    ]
    tracks = []
    for ob in obstacles:
        kind = _TYPES.get((ob.findtext("type") or "").strip(), "unknown")
        rect = ob.find("shape/rectangle")
        length = float(rect.findtext("length", "nan")) if rect is not None else math.nan
        width = float(rect.findtext("width", "nan")) if rect is not None else math.nan
        init = ob.find("initialState")
        states = ([init] if init is not None else []) + list(ob.findall("trajectory/state"))
        rows = np.array([_state(s, dt) for s in states], dtype=np.float64).reshape(-1, 5)
        rows = rows[np.isfinite(rows[:, :3]).all(axis=1)]
        rows = rows[np.argsort(rows[:, 0], kind="stable")]
        rows = rows[np.concatenate([[True], np.diff(rows[:, 0]) > 0])] if len(rows) else rows
        if not len(rows):
            continue
        t = np.round(rows[:, 0], 6)
        heading, speed = rows[:, 3], rows[:, 4]
        has_v = bool(np.isfinite(heading).all() and np.isfinite(speed).all())
        tracks.append(
            RecordedTrack(
                track_id=str(ob.get("id")),
                type=kind,
                t_s=t,
                x=rows[:, 1].copy(),
                y=rows[:, 2].copy(),
                heading=heading.copy() if np.isfinite(heading).all() else None,
                vx=speed * np.cos(heading) if has_v else None,
                vy=speed * np.sin(heading) if has_v else None,
                length_m=length if math.isfinite(length) and length > 0 else None,
                width_m=width if math.isfinite(width) and width > 0 else None,
            )
        )
    return Recording(recording_id=Path(path).stem, source="commonroad", tracks=tracks, map=_map(root), ego_id=None)
