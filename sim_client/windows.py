"""Sliding 11 s windows over a simulation, cut into Argoverse 2 scenarios around focal vehicles.

`WindowBuffer` keeps the last 110 steps (10 Hz) of every vehicle in a ring of fixed-size
arrays (one slot per vehicle), so a window costs array slicing, not a pass over the history.
`cut_sample` turns one window and one focal vehicle into a `ScenarioTracks`: the focal
vehicle becomes the "AV" track; every vehicle that comes within `radius_m` of the AV's t0
position during the window is a track; timesteps 0-49 observed, 50-109 future.
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass

import numpy as np

from service.occupancy.av2_format import (
    AV_TRACK_ID,
    FOCAL_TRACK,
    FUTURE_STEPS,
    OBSERVED_STEPS,
    SCORED_TRACK,
    TRACK_FRAGMENT,
    UNSCORED_TRACK,
    ScenarioTracks,
    Track,
    av2_type,
)

__all__ = ["WINDOW_STEPS", "Window", "WindowBuffer", "cut_sample"]

WINDOW_STEPS = OBSERVED_STEPS + FUTURE_STEPS  # 110
T0_ROW = OBSERVED_STEPS - 1  # 49


@dataclass(frozen=True)
class Window:
    """The last `WINDOW_STEPS` steps, rows in time order, columns the buffer's slots."""

    end_time_s: float
    present: np.ndarray  # [W, S] bool
    x: np.ndarray  # [W, S] footprint centres
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    lane: np.ndarray  # [W, S] int32, index into WindowBuffer.lane_names (-1: none)
    lane_pos: np.ndarray
    ids: list[str]  # per slot ("" for a free slot)
    types: list[str]  # per slot, SPEC participant types
    length: np.ndarray  # [S]
    width: np.ndarray

    @property
    def t0_time_s(self) -> float:
        return round(self.end_time_s - (WINDOW_STEPS - 1 - T0_ROW) * 0.1, 3)


class WindowBuffer:
    _FLOAT_FIELDS = ("x", "y", "heading", "speed", "lane_pos")

    def __init__(self, capacity: int = 256, history: int = WINDOW_STEPS) -> None:
        self.h = history
        self.cap = 0
        self.rows = 0  # steps recorded
        self.slot_of: dict[str, int] = {}
        self.last_seen: dict[str, int] = {}
        self.free: list[int] = []
        self.lane_index: dict[str, int] = {}
        self.lane_names: list[str] = []
        self.present = np.zeros((history, 0), dtype=bool)
        self.lane = np.zeros((history, 0), dtype=np.int32)
        self.x = np.zeros((history, 0))
        self.y = np.zeros((history, 0))
        self.heading = np.zeros((history, 0))
        self.speed = np.zeros((history, 0))
        self.lane_pos = np.zeros((history, 0))
        self.length = np.zeros(0)
        self.width = np.zeros(0)
        self.ids: list[str] = []
        self.types: list[str] = []
        self._grow(capacity)

    def _grow(self, cap: int) -> None:
        extra = cap - self.cap
        self.present = np.hstack([self.present, np.zeros((self.h, extra), dtype=bool)])
        self.lane = np.hstack([self.lane, np.full((self.h, extra), -1, dtype=np.int32)])
        for name in self._FLOAT_FIELDS:
            setattr(self, name, np.hstack([getattr(self, name), np.zeros((self.h, extra))]))
        self.length = np.concatenate([self.length, np.zeros(extra)])
        self.width = np.concatenate([self.width, np.zeros(extra)])
        self.ids += [""] * extra
        self.types += ["unknown"] * extra
        self.free += list(range(cap - 1, self.cap - 1, -1))
        self.cap = cap

    def _sweep(self) -> None:
        """Free the slots of vehicles gone for a whole window (they can no longer appear in one)."""
        gone = [v for v, last in self.last_seen.items() if self.rows - last > self.h]
        for v in gone:
            del self.last_seen[v]
            slot = self.slot_of.pop(v)
            self.ids[slot] = ""
            self.free.append(slot)

    def _slot(self, vid: str, length: float, width: float, vtype: str) -> int:
        s = self.slot_of.get(vid)
        if s is not None:
            return s
        if not self.free:
            self._sweep()
        if not self.free:
            self._grow(self.cap * 2)
        s = self.free.pop()
        self.slot_of[vid] = s
        self.ids[s] = vid
        self.types[s] = vtype
        self.length[s] = length
        self.width[s] = width
        self.present[:, s] = False
        return s

    def push(
        self,
        ids: list[str],
        xy: np.ndarray,
        heading: np.ndarray,
        speed: np.ndarray,
        lanes: list[str],
        lane_pos: np.ndarray,
        length: np.ndarray,
        width: np.ndarray,
        types: list[str],
    ) -> None:
        row = self.rows % self.h
        slots = np.array([self._slot(v, length[i], width[i], types[i]) for i, v in enumerate(ids)], dtype=np.int64)
        for v in ids:
            self.last_seen[v] = self.rows
        lane_idx = np.empty(len(ids), dtype=np.int32)
        for i, ln in enumerate(lanes):
            j = self.lane_index.get(ln)
            if j is None:
                j = self.lane_index[ln] = len(self.lane_names)
                self.lane_names.append(ln)
            lane_idx[i] = j
        self.present[row] = False
        self.present[row, slots] = True
        self.x[row, slots] = xy[:, 0]
        self.y[row, slots] = xy[:, 1]
        self.heading[row, slots] = heading
        self.speed[row, slots] = speed
        self.lane[row, slots] = lane_idx
        self.lane_pos[row, slots] = lane_pos
        self.rows += 1

    @property
    def full(self) -> bool:
        return self.rows >= self.h

    def window(self, end_time_s: float) -> Window:
        """The last `history` steps in time order (requires `full`)."""
        start = self.rows % self.h
        order = np.concatenate([np.arange(start, self.h), np.arange(0, start)])
        return Window(
            end_time_s,
            self.present[order],
            self.x[order],
            self.y[order],
            self.heading[order],
            self.speed[order],
            self.lane[order],
            self.lane_pos[order],
            list(self.ids),
            list(self.types),
            self.length.copy(),
            self.width.copy(),
        )


def cut_sample(
    w: Window,
    focal_slot: int,
    scenario_id: str,
    city: str,
    radius_m: float = 100.0,
    start_timestamp_ns: float = 0.0,
    focal_types: Collection[str] | None = None,
) -> ScenarioTracks:
    """The window around one focal vehicle (present at every step) as an Argoverse 2 scenario.
    With `focal_types`, only a participant of those SPEC types can be the focal track."""
    cx, cy = w.x[T0_ROW, focal_slot], w.y[T0_ROW, focal_slot]
    d2 = (w.x - cx) ** 2 + (w.y - cy) ** 2
    near = (w.present & (d2 <= radius_m * radius_m)).any(axis=0)
    near[focal_slot] = True
    slots = np.flatnonzero(near)
    full = np.asarray(w.present[:, slots].all(axis=0), dtype=bool)
    # focal track: the nearest other vehicle present throughout
    d_t0 = d2[T0_ROW, slots]
    cands = [
        (d_t0[i], s)
        for i, s in enumerate(slots)
        if full[i] and s != focal_slot and (focal_types is None or w.types[s] in focal_types)
    ]
    focal_other = min(cands)[1] if cands else None
    tracks = []
    steps = np.arange(WINDOW_STEPS, dtype=np.int64)
    for i, s in enumerate(slots):
        m: np.ndarray = w.present[:, s]
        h = w.heading[m, s]
        v = w.speed[m, s]
        if s == focal_slot:
            tid, cat = AV_TRACK_ID, UNSCORED_TRACK
        else:
            tid = w.ids[s]
            cat = FOCAL_TRACK if s == focal_other else (SCORED_TRACK if full[i] else TRACK_FRAGMENT)
        tracks.append(
            Track(
                tid,
                av2_type(w.types[s]),
                cat,
                steps[m],
                w.x[m, s],
                w.y[m, s],
                h,
                v * np.cos(h),
                v * np.sin(h),
                float(w.length[s]),
                float(w.width[s]),
            )
        )
    tracks.sort(key=lambda t: (t.track_id != AV_TRACK_ID, t.track_id))
    return ScenarioTracks(
        scenario_id=scenario_id,
        focal_track_id=w.ids[focal_other] if focal_other is not None else AV_TRACK_ID,
        city=city,
        tracks=tracks,
        start_timestamp_ns=start_timestamp_ns,
    )
