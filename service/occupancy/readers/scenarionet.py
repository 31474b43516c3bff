"""ScenarioNet scenario pickles (the unified Waymo / nuScenes / Argoverse description).

A file is a dict of plain containers and numpy arrays: `tracks` (per object `type` and a
`state` of `position` [T, 3], `heading`, `velocity` [T, 2], `length`, `width`, `valid`),
`map_features` (lanes with a centre `polyline` and per-point `width` [left, right] or a lane
`polygon`, road lines and edges, crosswalk and driveway `polygon`s) and `metadata` (`ts`, the
timestamps; `sdc_id`, the recording vehicle). It is read with an unpickler that builds only
numpy arrays and builtin containers, so a file cannot run code.

Map: each lane is a SPEC lane (centre line, and boundaries offset by its widths where given);
the drivable area is every lane's surface (its `polygon`, else the strip between its
boundaries) plus driveways; crosswalks are crosswalks. Road lines and edges are not in the SPEC
map and are skipped.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path
from typing import Any

import numpy as np

from service.contract.schemas import Crosswalk, DrivableArea, Lane, MapData, ParticipantType
from service.occupancy.readers.recording import RecordedTrack, Recording

__all__ = ["load_pickle", "read_scenarionet"]

_TYPES: dict[str, ParticipantType] = {"VEHICLE": "vehicle", "PEDESTRIAN": "pedestrian", "CYCLIST": "cyclist"}
_ALLOWED = {("collections", "defaultdict"), ("collections", "OrderedDict")}


class _NumpyOnly(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        if module == "builtins" or module.split(".")[0] == "numpy" or (module, name) in _ALLOWED:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refusing to load {module}.{name}: only numpy and builtins are allowed")


def load_pickle(path: Path) -> dict[str, Any]:
    """The file's dict, through the restricted unpickler."""
    out = _NumpyOnly(io.BytesIO(Path(path).read_bytes())).load()
    if not isinstance(out, dict) or "tracks" not in out or "map_features" not in out:
        raise ValueError(f"{path}: not a ScenarioNet scenario (no tracks / map_features)")
    return out


def _offset(centre: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Points `dist` to the left of the polyline (negative: right), along its local normal."""
    d = np.gradient(centre, axis=0)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    normal = np.stack([-d[:, 1], d[:, 0]], axis=1)
    return centre + normal * dist[:, None]


def _map(features: dict[str, Any]) -> MapData:
    lanes, areas, crosswalks = [], [], []
    for key, f in features.items():
        kind = str(f.get("type", ""))
        if kind.startswith("LANE") and "polyline" in f:
            c = np.asarray(f["polyline"], dtype=np.float64)[:, :2]
            if len(c) < 2:
                continue
            left = right = None
            w = f.get("width")
            if w is not None and np.asarray(w).shape == (len(c), 2):
                w = np.asarray(w, dtype=np.float64)
                left, right = _offset(c, w[:, 0]), _offset(c, -w[:, 1])
            lanes.append(
                Lane(
                    id=str(key),
                    centerline=c.tolist(),
                    left_boundary=None if left is None else left.tolist(),
                    right_boundary=None if right is None else right.tolist(),
                )
            )
            poly = f.get("polygon")
            if poly is not None and len(poly) >= 3:
                areas.append(DrivableArea(polygon=np.asarray(poly, dtype=np.float64)[:, :2].tolist()))
            elif left is not None and right is not None:
                areas.append(DrivableArea(polygon=np.concatenate([left, right[::-1]]).tolist()))
        elif kind in ("CROSSWALK", "DRIVEWAY") and "polygon" in f and len(f["polygon"]) >= 3:
            poly = np.asarray(f["polygon"], dtype=np.float64)[:, :2].tolist()
            if kind == "CROSSWALK":
                crosswalks.append(Crosswalk(id=str(key), polygon=poly))
            else:
                areas.append(DrivableArea(polygon=poly))
    return MapData(lanes=lanes, drivable_areas=areas, crosswalks=crosswalks)


def read_scenarionet(path: Path) -> Recording:
    """One ScenarioNet pickle as a Recording (vehicles, pedestrians, cyclists; the map as above)."""
    d = load_pickle(path)
    md = d.get("metadata", {})
    n = int(d.get("length", 0))
    ts = np.asarray(md["ts"], dtype=np.float64) if "ts" in md else np.arange(n) * float(md.get("sample_rate", 0.1))
    tracks = []
    for tid, tr in d["tracks"].items():
        kind = _TYPES.get(str(tr.get("type", "")))
        if kind is None:
            continue  # barriers, cones: static objects are not participants
        st = tr["state"]
        valid = np.asarray(st["valid"]).astype(bool).ravel()
        if not valid.any():
            continue
        pos = np.asarray(st["position"], dtype=np.float64)
        vel = np.asarray(st["velocity"], dtype=np.float64)
        length = np.asarray(st["length"], dtype=np.float64).ravel()[valid]
        width = np.asarray(st["width"], dtype=np.float64).ravel()[valid]
        tracks.append(
            RecordedTrack(
                track_id=str(tid),
                type=kind,
                t_s=ts[: len(valid)][valid],
                x=pos[valid, 0],
                y=pos[valid, 1],
                heading=np.asarray(st["heading"], dtype=np.float64).ravel()[valid],
                vx=vel[valid, 0],
                vy=vel[valid, 1],
                length_m=float(np.median(length)) if length.size and np.median(length) > 0 else None,
                width_m=float(np.median(width)) if width.size and np.median(width) > 0 else None,
            )
        )
    sdc = md.get("sdc_id")
    return Recording(
        recording_id=str(md.get("scenario_id", d.get("id", Path(path).stem))),
        source=str(md.get("dataset", "scenarionet")),
        tracks=tracks,
        map=_map(d["map_features"]),
        ego_id=str(sdc) if sdc is not None else None,
    )
