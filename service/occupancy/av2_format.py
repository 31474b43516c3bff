"""The Argoverse 2 motion-forecasting format: the contract shared by the dataset writer
(`sim_client`, `sumo2argo`) and the training reader. Pure format code, no simulator.

A scenario is one parquet file, one row per (track, timestep), with the 18 Argoverse 2 columns
in their order (`AV2_COLUMNS`) plus our footprint columns `length_m` and `width_m` (null where
unknown: the real dataset has none). Timesteps are 10 Hz; 0-49 are observed, 50-109 the
future; the ego track is "AV". Its map is a "log map archive" JSON with `lane_segments`,
`drivable_areas` and `pedestrian_crossings`, keyed by id, shaped as Argoverse 2 has them.

Types: the file uses Argoverse 2's object types (`vehicle`, `bus`, `motorcyclist`, `cyclist`,
`pedestrian`, `static`, `background`, `construction`, `riderless_bicycle`, `unknown`).
Argoverse 2 has no truck class: a SPEC `truck` is written as `vehicle` with its footprint, and
read back as `truck` when its length is at least `TRUCK_MIN_LENGTH_M`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from service.contract.schemas import Crosswalk, DrivableArea, Lane, MapData, Participant, Scene, TrackState

__all__ = [
    "ALL_COLUMNS",
    "AV2_COLUMNS",
    "AV_TRACK_ID",
    "FOCAL_TRACK",
    "FUTURE_STEPS",
    "OBSERVED_STEPS",
    "SCHEMA",
    "SCORED_TRACK",
    "STEP_S",
    "TRACK_FRAGMENT",
    "UNSCORED_TRACK",
    "ScenarioTracks",
    "Track",
    "av2_type",
    "map_to_spec",
    "read_map",
    "read_scenario",
    "scenario_table",
    "spec_type",
    "to_scene",
    "write_scenario",
]

AV2_COLUMNS: tuple[str, ...] = (
    "observed",
    "track_id",
    "object_type",
    "object_category",
    "timestep",
    "position_x",
    "position_y",
    "heading",
    "velocity_x",
    "velocity_y",
    "scenario_id",
    "start_timestamp",
    "end_timestamp",
    "num_timestamps",
    "focal_track_id",
    "city",
    "map_id",
    "slice_id",
)
EXTRA_COLUMNS: tuple[str, ...] = ("length_m", "width_m")
ALL_COLUMNS: tuple[str, ...] = AV2_COLUMNS + EXTRA_COLUMNS

SCHEMA = pa.schema(
    [
        ("observed", pa.bool_()),
        ("track_id", pa.string()),
        ("object_type", pa.string()),
        ("object_category", pa.int64()),
        ("timestep", pa.int64()),
        ("position_x", pa.float64()),
        ("position_y", pa.float64()),
        ("heading", pa.float64()),
        ("velocity_x", pa.float64()),
        ("velocity_y", pa.float64()),
        ("scenario_id", pa.string()),
        ("start_timestamp", pa.float64()),
        ("end_timestamp", pa.float64()),
        ("num_timestamps", pa.int64()),
        ("focal_track_id", pa.string()),
        ("city", pa.string()),
        ("map_id", pa.uint64()),
        ("slice_id", pa.string()),
        ("length_m", pa.float64()),
        ("width_m", pa.float64()),
    ]
)

AV_TRACK_ID = "AV"
STEP_S = 0.1
OBSERVED_STEPS = 50
FUTURE_STEPS = 60
TRUCK_MIN_LENGTH_M = 7.5

# Argoverse 2 track categories.
TRACK_FRAGMENT, UNSCORED_TRACK, SCORED_TRACK, FOCAL_TRACK = 0, 1, 2, 3

_AV2_TO_SPEC = {
    "vehicle": "vehicle",
    "bus": "bus",
    "motorcyclist": "motorcyclist",
    "cyclist": "cyclist",
    "pedestrian": "pedestrian",
    "riderless_bicycle": "cyclist",
    "static": "unknown",
    "background": "unknown",
    "construction": "unknown",
    "unknown": "unknown",
}
_SPEC_TO_AV2 = {
    "vehicle": "vehicle",
    "truck": "vehicle",
    "bus": "bus",
    "motorcyclist": "motorcyclist",
    "cyclist": "cyclist",
    "pedestrian": "pedestrian",
    "unknown": "unknown",
}


def av2_type(spec_participant_type: str) -> str:
    """SPEC participant type -> Argoverse 2 object type."""
    return _SPEC_TO_AV2.get(spec_participant_type, "unknown")


def spec_type(object_type: str, length_m: float | None = None) -> str:
    """Argoverse 2 object type (and our length, where known) -> SPEC participant type."""
    t = _AV2_TO_SPEC.get(object_type, "unknown")
    if t == "vehicle" and length_m is not None and length_m >= TRUCK_MIN_LENGTH_M:
        return "truck"
    return t


@dataclass
class Track:
    """One track: its timesteps (strictly increasing ints) and the per-step states."""

    track_id: str
    object_type: str  # Argoverse 2 vocabulary
    category: int
    timestep: np.ndarray  # int64 [T]
    x: np.ndarray  # centre, m
    y: np.ndarray
    heading: np.ndarray  # rad, CCW from +x
    vx: np.ndarray
    vy: np.ndarray
    length_m: float | None = None
    width_m: float | None = None

    def at(self, step: int) -> int | None:
        """Row index of `step` in this track, or None when the track has no state then."""
        i = int(np.searchsorted(self.timestep, step))
        return i if i < len(self.timestep) and self.timestep[i] == step else None


@dataclass
class ScenarioTracks:
    scenario_id: str
    focal_track_id: str
    city: str
    tracks: list[Track]
    map_id: int = 0
    slice_id: str = ""
    start_timestamp_ns: float = 0.0
    num_timestamps: int = OBSERVED_STEPS + FUTURE_STEPS
    extra: dict[str, Any] = field(default_factory=dict)

    def track(self, track_id: str) -> Track:
        for t in self.tracks:
            if t.track_id == track_id:
                return t
        raise KeyError(f"scenario {self.scenario_id} has no track {track_id!r}")


# ----------------------------------------------------------------------------- scenario parquet


def scenario_table(s: ScenarioTracks) -> pa.Table:
    """The scenario as a pyarrow table with exactly `ALL_COLUMNS` in order."""
    n = [len(t.timestep) for t in s.tracks]
    total = int(sum(n))
    step = np.concatenate([t.timestep for t in s.tracks]).astype(np.int64) if total else np.zeros(0, np.int64)

    def cat(attr: str) -> np.ndarray:
        if not total:
            return np.zeros(0)
        return np.concatenate([np.asarray(getattr(t, attr), dtype=np.float64) for t in s.tracks])

    def rep(values: Iterable[Any]) -> list[Any]:
        return [v for v, k in zip(values, n, strict=True) for _ in range(k)]

    end_ns = s.start_timestamp_ns + (s.num_timestamps - 1) * STEP_S * 1e9
    cols: dict[str, Any] = {
        "observed": step < OBSERVED_STEPS,
        "track_id": pa.array(rep(t.track_id for t in s.tracks), pa.string()),
        "object_type": pa.array(rep(t.object_type for t in s.tracks), pa.string()),
        "object_category": pa.array(rep(t.category for t in s.tracks), pa.int64()),
        "timestep": step,
        "position_x": cat("x"),
        "position_y": cat("y"),
        "heading": cat("heading"),
        "velocity_x": cat("vx"),
        "velocity_y": cat("vy"),
        "scenario_id": pa.array([s.scenario_id] * total, pa.string()),
        "start_timestamp": np.full(total, s.start_timestamp_ns),
        "end_timestamp": np.full(total, end_ns),
        "num_timestamps": np.full(total, s.num_timestamps, dtype=np.int64),
        "focal_track_id": pa.array([s.focal_track_id] * total, pa.string()),
        "city": pa.array([s.city] * total, pa.string()),
        "map_id": pa.array(np.full(total, s.map_id, dtype=np.uint64), pa.uint64()),
        "slice_id": pa.array([s.slice_id] * total, pa.string()),
        "length_m": pa.array(rep(t.length_m for t in s.tracks), pa.float64()),
        "width_m": pa.array(rep(t.width_m for t in s.tracks), pa.float64()),
    }
    return pa.table(cols, schema=SCHEMA)


def write_scenario(path: Path, s: ScenarioTracks) -> None:
    pq.write_table(scenario_table(s), str(path), compression="zstd")


def read_scenario(path: Path) -> ScenarioTracks:
    """Read a scenario parquet (ours, or the real Argoverse 2 dataset's without footprints)."""
    table = pq.ParquetFile(str(path)).read()  # lighter than read_table (no dataset layer)
    missing = [c for c in AV2_COLUMNS if c not in table.column_names and c not in ("map_id", "slice_id")]
    if missing:
        raise ValueError(f"{path}: not an Argoverse 2 scenario, missing columns {missing}")
    cols = {c: table.column(c).to_numpy(zero_copy_only=False) for c in table.column_names}
    order = np.lexsort((cols["timestep"], cols["track_id"]))
    cols = {c: v[order] for c, v in cols.items()}
    ids = cols["track_id"]
    bounds = np.flatnonzero(ids[1:] != ids[:-1]) + 1
    starts = np.concatenate([[0], bounds])
    ends = np.concatenate([bounds, [len(ids)]])
    # keep first-appearance order of tracks as in the file
    first_row: dict[str, int] = {}
    raw_ids = table.column("track_id").to_pylist()
    for i, tid in enumerate(raw_ids):
        first_row.setdefault(tid, i)

    def opt(name: str, i: int) -> float | None:
        if name not in cols:
            return None
        v = cols[name][i]
        return None if v is None or (isinstance(v, float) and math.isnan(v)) else float(v)

    tracks = []
    for a, b in zip(starts, ends, strict=True):
        if a == b:
            continue
        tracks.append(
            Track(
                track_id=str(ids[a]),
                object_type=str(cols["object_type"][a]),
                category=int(cols["object_category"][a]),
                timestep=cols["timestep"][a:b].astype(np.int64),
                x=cols["position_x"][a:b].astype(np.float64),
                y=cols["position_y"][a:b].astype(np.float64),
                heading=cols["heading"][a:b].astype(np.float64),
                vx=cols["velocity_x"][a:b].astype(np.float64),
                vy=cols["velocity_y"][a:b].astype(np.float64),
                length_m=opt("length_m", a),
                width_m=opt("width_m", a),
            )
        )
    tracks.sort(key=lambda t: first_row[t.track_id])
    if not len(ids):
        raise ValueError(f"{path}: the scenario has no rows")
    return ScenarioTracks(
        scenario_id=str(cols["scenario_id"][0]),
        focal_track_id=str(cols["focal_track_id"][0]),
        city=str(cols["city"][0]),
        tracks=tracks,
        map_id=int(cols["map_id"][0]) if "map_id" in cols else 0,
        slice_id=str(cols["slice_id"][0]) if "slice_id" in cols else "",
        start_timestamp_ns=float(cols["start_timestamp"][0]),
        num_timestamps=int(cols["num_timestamps"][0]),
    )


# ----------------------------------------------------------------------------- log map archive


def read_map(path: Path) -> dict[str, Any]:
    archive: dict[str, Any] = json.loads(Path(path).read_text())
    missing = [k for k in ("lane_segments", "drivable_areas", "pedestrian_crossings") if k not in archive]
    if missing:
        raise ValueError(f"{path}: not an Argoverse 2 log map archive, missing {missing}")
    return archive


def _xy(points: list[Mapping[str, float]]) -> list[list[float]]:
    return [[float(p["x"]), float(p["y"])] for p in points]


def _resample(poly: np.ndarray, n: int) -> np.ndarray:
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return np.repeat(poly[:1], n, axis=0)
    q = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(q, s, poly[:, 0]), np.interp(q, s, poly[:, 1])], axis=-1)


def map_to_spec(archive: Mapping[str, Any]) -> MapData:
    """A log map archive as the SPEC map: lanes, drivable areas, crosswalks (polygons)."""
    lanes = []
    for key, seg in archive["lane_segments"].items():
        left = _xy(seg["left_lane_boundary"])
        right = _xy(seg["right_lane_boundary"])
        if seg.get("centerline"):
            centre = _xy(seg["centerline"])
        else:  # the sensor-dataset maps have no centreline: the mid-line of the boundaries
            n = max(len(left), len(right), 2)
            centre = (0.5 * (_resample(np.array(left), n) + _resample(np.array(right), n))).tolist()
        if len(centre) < 2:
            continue
        lanes.append(
            Lane(
                id=str(seg.get("id", key)),
                centerline=centre,
                left_boundary=left if len(left) >= 2 else None,
                right_boundary=right if len(right) >= 2 else None,
            )
        )
    areas = [
        DrivableArea(polygon=_xy(a["area_boundary"]))
        for a in archive["drivable_areas"].values()
        if len(a["area_boundary"]) >= 3
    ]
    crosswalks = []
    for key, pc in archive["pedestrian_crossings"].items():
        e1, e2 = _xy(pc["edge1"]), _xy(pc["edge2"])
        poly = e1 + e2[::-1]
        if len(poly) >= 3:
            crosswalks.append(Crosswalk(id=str(pc.get("id", key)), polygon=poly))
    return MapData(lanes=lanes, drivable_areas=areas, crosswalks=crosswalks)


# ----------------------------------------------------------------------------- scene


def to_scene(
    s: ScenarioTracks,
    archive: Mapping[str, Any] | None = None,
    t0_index: int = OBSERVED_STEPS - 1,
    history_steps: int | None = None,
    ego_id: str = AV_TRACK_ID,
) -> Scene:
    """The scenario as a SPEC scene at `t0_index` (times t_s = timestep * 0.1 s).

    Each participant's track holds its states at timesteps in
    [t0_index - history_steps + 1, t0_index] (all up to t0 when `history_steps` is None); a
    participant never seen in that range is left out, one last seen before t0 stays (masked).
    The ego ("AV") must have a state at t0_index.
    """
    lo = -1 if history_steps is None else t0_index - history_steps
    participants = []
    for t in s.tracks:
        keep = (t.timestep <= t0_index) & (t.timestep > lo)
        if not keep.any():
            continue
        track = [
            TrackState(
                t_s=round(float(step) * STEP_S, 6), x=float(x), y=float(y), heading=float(h), vx=float(vx), vy=float(vy)
            )
            for step, x, y, h, vx, vy in zip(
                t.timestep[keep], t.x[keep], t.y[keep], t.heading[keep], t.vx[keep], t.vy[keep], strict=True
            )
        ]
        participants.append(
            Participant(
                id=t.track_id,
                type=spec_type(t.object_type, t.length_m),  # type: ignore[arg-type]
                length_m=t.length_m,
                width_m=t.width_m,
                track=track,
            )
        )
    ego = next((p for p in participants if p.id == ego_id), None)
    if ego is None or round(ego.track_states[-1]["t_s"] / STEP_S) != t0_index:
        raise ValueError(f"scenario {s.scenario_id}: the ego track {ego_id!r} has no state at timestep {t0_index}")
    return Scene(
        scene_id=f"{s.scenario_id}@{t0_index}",
        ego_id=ego_id,
        participants=participants,
        map=map_to_spec(archive) if archive is not None else None,
    )
