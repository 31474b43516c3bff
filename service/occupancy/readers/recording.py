"""A recording: tracks on one clock and, where recorded, a map; the common output of the readers.

`to_scene(rec, t0, ego_id)` is the SPEC scene at present t0 (each participant's states in the
last `history_s` up to t0; heading and velocity where the recording has them, derived from
positions by the service where it has not), `future_positions` the recorded positions after t0
that ground truth and fitting use.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from service.api.schemas import MapData, Participant, ParticipantType, Scene

__all__ = ["RecordedTrack", "Recording", "future_positions", "present_ids", "to_scene"]

TIME_TOL_S = 1e-6  # timestamps are given to microseconds at best


@dataclass
class RecordedTrack:
    """One participant: strictly increasing times and its states (None: not recorded)."""

    track_id: str
    type: ParticipantType
    t_s: np.ndarray  # [T]
    x: np.ndarray  # [T] centre, m
    y: np.ndarray
    heading: np.ndarray | None = None  # rad, CCW from +x
    vx: np.ndarray | None = None  # m/s
    vy: np.ndarray | None = None
    length_m: float | None = None
    width_m: float | None = None

    def index_at(self, t: float) -> int | None:
        """Row of the state at time t (within TIME_TOL_S), or None."""
        i = int(np.searchsorted(self.t_s, t - TIME_TOL_S))
        return i if i < len(self.t_s) and abs(self.t_s[i] - t) <= TIME_TOL_S else None


@dataclass
class Recording:
    recording_id: str
    source: str  # the format, e.g. "argoverse1"
    tracks: list[RecordedTrack]
    map: MapData | None = None
    ego_id: str | None = None  # the recording vehicle, where there is one

    def track(self, track_id: str) -> RecordedTrack:
        for t in self.tracks:
            if t.track_id == track_id:
                return t
        raise KeyError(f"recording {self.recording_id} has no track {track_id!r}")


def present_ids(rec: Recording, t0: float) -> list[str]:
    """Ids of the tracks with a state at exactly t0 (the candidates for a perspective)."""
    return [t.track_id for t in rec.tracks if t.index_at(t0) is not None]


def to_scene(rec: Recording, t0: float, ego_id: str | None = None, history_s: float = 2.0) -> Scene:
    """The SPEC scene at present t0, seen from `ego_id` (default: the recording's ego).

    A participant's track is its states in (t0 - history_s, t0] (times shifted so t0 stays t0);
    one with none there is left out, one last seen before t0 stays (masked). The ego must have
    a state at t0.
    """
    ego = ego_id if ego_id is not None else rec.ego_id
    if ego is None:
        raise ValueError(f"recording {rec.recording_id}: no ego; name a perspective participant")
    parts = []
    for tr in rec.tracks:
        sel = (tr.t_s > t0 - history_s - TIME_TOL_S) & (tr.t_s <= t0 + TIME_TOL_S)
        if not sel.any():
            continue
        states = []
        for i in np.flatnonzero(sel):
            s: dict[str, float] = {"t_s": round(float(tr.t_s[i]), 6), "x": float(tr.x[i]), "y": float(tr.y[i])}
            if tr.heading is not None and np.isfinite(tr.heading[i]):
                s["heading"] = float(tr.heading[i])
            if tr.vx is not None and tr.vy is not None and np.isfinite(tr.vx[i]) and np.isfinite(tr.vy[i]):
                s["vx"], s["vy"] = float(tr.vx[i]), float(tr.vy[i])
            states.append(s)
        parts.append(
            Participant(id=tr.track_id, type=tr.type, length_m=tr.length_m, width_m=tr.width_m, track=states)  # type: ignore[arg-type]
        )
    found = next((p for p in parts if p.id == ego), None)
    if found is None or abs(found.track[-1]["t_s"] - t0) > TIME_TOL_S:
        raise ValueError(f"recording {rec.recording_id}: the ego {ego!r} has no state at t0={t0}")
    return Scene(scene_id=f"{rec.source}:{rec.recording_id}@{t0:.2f}", ego_id=ego, participants=parts, map=rec.map)


def future_positions(rec: Recording, t0: float, times_s: Sequence[float], ids: Sequence[str]) -> np.ndarray:
    """Recorded (x, y, heading) of `ids` at t0 + times_s: [len(ids), K, 3], NaN where not recorded.

    Heading is the recorded one, else the direction of travel over the neighbouring states
    (NaN where the participant does not move).
    """
    out = np.full((len(ids), len(times_s), 3), np.nan)
    for n, tid in enumerate(ids):
        tr = rec.track(tid)
        for k, dt in enumerate(times_s):
            i = tr.index_at(t0 + dt)
            if i is None:
                continue
            out[n, k, 0], out[n, k, 1] = tr.x[i], tr.y[i]
            if tr.heading is not None:
                out[n, k, 2] = tr.heading[i]
            else:
                a, b = max(i - 1, 0), min(i + 1, len(tr.t_s) - 1)
                dx, dy = tr.x[b] - tr.x[a], tr.y[b] - tr.y[a]
                if np.hypot(dx, dy) > 0.05 * (tr.t_s[b] - tr.t_s[a]):
                    out[n, k, 2] = np.arctan2(dy, dx)
    return out
