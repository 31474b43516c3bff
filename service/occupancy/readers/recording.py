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

from service.contract.schemas import MapData, Participant, ParticipantType, Scene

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
        sel = (tr.t_s > t0 - history_s + TIME_TOL_S) & (tr.t_s <= t0 + TIME_TOL_S)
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
    if found is None or abs(found.track_states[-1]["t_s"] - t0) > TIME_TOL_S:
        raise ValueError(f"recording {rec.recording_id}: the ego {ego!r} has no state at t0={t0}")
    return Scene(scene_id=f"{rec.source}:{rec.recording_id}@{t0:.2f}", ego_id=ego, participants=parts, map=rec.map)


def future_positions(
    rec: Recording, t0: float, times_s: Sequence[float], ids: Sequence[str], max_gap_s: float = 0.5
) -> np.ndarray:
    """Recorded (x, y, heading) of `ids` at t0 + times_s: [len(ids), K, 3], NaN where not recorded.

    Between two recorded states at most `max_gap_s` apart the state is interpolated linearly
    (the recordings' clocks are irregular, and ETH/UCY's steps are 0.4 s). Heading is the
    recorded one (nearest state), else the direction of travel between the bracketing states
    (NaN where the participant moves less than 5 cm/s).
    """
    out = np.full((len(ids), len(times_s), 3), np.nan)
    q = t0 + np.asarray(times_s, dtype=np.float64)
    for n, tid in enumerate(ids):
        tr = rec.track(tid)
        t = tr.t_s
        hi = np.clip(np.searchsorted(t, q - TIME_TOL_S), 1, max(len(t) - 1, 1))
        lo = hi - 1
        if len(t) < 2:
            continue
        exact_hi = np.abs(t[hi] - q) <= TIME_TOL_S
        exact_lo = np.abs(t[lo] - q) <= TIME_TOL_S
        inside = (t[lo] <= q + TIME_TOL_S) & (t[hi] >= q - TIME_TOL_S) & ((t[hi] - t[lo]) <= max_gap_s + TIME_TOL_S)
        ok = inside | exact_hi | exact_lo
        w = np.where(exact_hi, 1.0, np.where(exact_lo, 0.0, (q - t[lo]) / np.maximum(t[hi] - t[lo], 1e-12)))
        w = np.clip(w, 0.0, 1.0)
        x = tr.x[lo] + w * (tr.x[hi] - tr.x[lo])
        y = tr.y[lo] + w * (tr.y[hi] - tr.y[lo])
        if tr.heading is not None:
            h = np.where(w >= 0.5, tr.heading[hi], tr.heading[lo])
        else:
            dx, dy = tr.x[hi] - tr.x[lo], tr.y[hi] - tr.y[lo]
            moving = np.hypot(dx, dy) > 0.05 * (t[hi] - t[lo])
            h = np.where(moving, np.arctan2(dy, dx), np.nan)
        out[n, ok, 0], out[n, ok, 1], out[n, ok, 2] = x[ok], y[ok], h[ok]
    return out
