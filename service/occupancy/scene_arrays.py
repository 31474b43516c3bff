"""A scene (the pydantic contract) as arrays for the domain core: no I/O, no globals.

`scene_tracks` reads every participant's track out of the scene's track block once (the object
and column forms convert into one: `Scene.track_block`); `scene_arrays` and the learned model's features both work
from that one copy, so a request pays for it once.
"""

from __future__ import annotations

import operator
from dataclasses import dataclass

import numpy as np

from service.contract.schemas import Participant, Scene
from service.contract.state_block import select_sets
from service.occupancy.grid import GridSpec
from service.occupancy.motion import (
    ACCEL_LIMITS_MPS2,
    ESTIMATION_WINDOW_S,
    YAW_RATE_LIMIT,
    MotionState,
    estimate_state,
)

__all__ = [
    "SceneArrays",
    "SceneTracks",
    "ego_frame",
    "ego_grid",
    "participant_state",
    "scene_arrays",
    "scene_tracks",
]

_POSITION = operator.itemgetter("t_s", "x", "y")


def participant_state(p: Participant) -> tuple[float, float, float, float, float, float]:
    """(x, y, heading, speed, accel, yaw_rate) at the participant's last observed state."""
    tr = p.track_states
    t = np.array([s["t_s"] for s in tr])
    x = np.array([s["x"] for s in tr])
    y = np.array([s["y"] for s in tr])
    headings = [s.get("heading") for s in tr]
    heading = np.array(headings) if all(h is not None for h in headings) else None
    vx: np.ndarray | None = None
    vy: np.ndarray | None = None
    vxs, vys = [s.get("vx") for s in tr], [s.get("vy") for s in tr]
    if all(v is not None for v in vxs) and all(v is not None for v in vys):
        vx = np.array(vxs, dtype=np.float64)
        vy = np.array(vys, dtype=np.float64)
    return estimate_state(t, x, y, heading, vx, vy)


def ego_frame(scene: Scene) -> tuple[float, float, float]:
    """(origin_x, origin_y, yaw): the ego's position and heading at t0, the heatmaps' frame."""
    x, y, heading, *_ = participant_state(scene.ego)
    return (x, y, heading)


def ego_grid(scene: Scene, grid: GridSpec) -> GridSpec:
    """`grid`'s extent placed in the scene's ego frame at t0."""
    return grid.with_frame(*ego_frame(scene))


@dataclass(frozen=True)
class SceneTracks:
    """Every participant's track, the ego first, as padded arrays [M, T] (NaN past a track's end).

    A field a state leaves out (heading, vx, vy) is NaN too: the contract refuses non-finite
    numbers, so NaN means "absent" and nothing else.
    """

    participants: list[Participant]  # the ego, then `scene.others` in scene order
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    count: np.ndarray  # [M] states per track
    valid: np.ndarray  # [M, T] a state exists
    complete: np.ndarray  # [M] every state gives heading, vx and vy (the vectorised paths need them)


def scene_tracks(scene: Scene) -> SceneTracks:
    ego = scene.ego
    parts = [ego, *scene.others]
    # Every track as one block (the form every form of tracks converts into), its sets put ego first.
    block = scene.track_block()
    lengths = np.asarray(block.lengths, dtype=np.int64)
    ego_index = block.ids.index(scene.ego_id)
    order = [ego_index, *(i for i in range(len(lengths)) if i != ego_index)]
    flat = block.states() if ego_index == 0 else select_sets(block.states(), lengths, order)
    count = lengths[order]
    m, width = len(parts), int(count.max())
    valid = np.arange(width)[None, :] < count[:, None]
    padded = np.full((m, width, 6), np.nan)
    padded[valid] = flat
    present = np.where(valid, ~np.isnan(padded[..., 3:]).any(axis=-1), True)
    return SceneTracks(
        parts,
        padded[..., 0],
        padded[..., 1],
        padded[..., 2],
        padded[..., 3],
        padded[..., 4],
        padded[..., 5],
        count,
        valid,
        np.asarray(present.all(axis=1)),
    )


@dataclass(frozen=True)
class SceneArrays:
    """The ego and every other participant at their last observed state."""

    t0: float
    ego: MotionState  # [1]
    ego_velocity: np.ndarray  # [2] vx, vy at t0
    ego_size: tuple[float, float]  # length, width
    others: MotionState  # [M]
    other_lengths: np.ndarray  # [M]
    other_widths: np.ndarray  # [M]
    other_last_seen: np.ndarray  # [M] t0 minus each one's last timestamp (>= 0; > 0 when masked)
    other_ids: list[str]


def _row_slope(t: np.ndarray, v: np.ndarray, sel: np.ndarray) -> np.ndarray:
    """`motion._slope` of v over t restricted to `sel`, per row: least-squares slope, 0 when undefined."""
    n = sel.sum(axis=1)
    safe_n = np.maximum(n, 1)
    tz = np.where(sel, t, 0.0)
    vz = np.where(sel, v, 0.0)
    tc = np.where(sel, t - (tz.sum(axis=1) / safe_n)[:, None], 0.0)
    vc = np.where(sel, v - (vz.sum(axis=1) / safe_n)[:, None], 0.0)
    denom = (tc * tc).sum(axis=1)
    num = (tc * vc).sum(axis=1)
    ok = (n >= 2) & (denom > 0)
    return np.where(ok, num / np.where(ok, denom, 1.0), 0.0)


def _row_unwrap(p: np.ndarray, sel: np.ndarray) -> np.ndarray:
    """np.unwrap of each row's selected entries (a contiguous run), same arithmetic; others untouched."""
    dd = np.diff(p, axis=1)
    pair = sel[:, :-1] & sel[:, 1:]
    with np.errstate(invalid="ignore"):
        ddmod = np.mod(dd + np.pi, 2 * np.pi) - np.pi
        ddmod = np.where((ddmod == -np.pi) & (dd > 0), np.pi, ddmod)
        correct = np.where(pair & ~(np.abs(dd) < np.pi), ddmod - dd, 0.0)
    out = p.copy()
    # Leading zeros add exactly nothing, so each run's cumulative sum equals np.unwrap's.
    out[:, 1:] = p[:, 1:] + np.cumsum(correct, axis=1)
    return out


def track_states(tracks: SceneTracks, rows: np.ndarray) -> np.ndarray:
    """`estimate_state` for the given complete tracks at once: [len(rows), 6].

    Only for tracks with heading and velocity at every state (`SceneTracks.complete`); the
    others go through `estimate_state` itself. Agrees with it to rounding (the means are summed
    in another order); tests/occupancy/test_scene_vectorised.py checks that.
    """
    t, hd = tracks.t[rows], tracks.heading[rows]
    valid = tracks.valid[rows]
    last = tracks.count[rows] - 1
    r = np.arange(rows.size)
    speed = np.hypot(tracks.vx[rows], tracks.vy[rows])
    with np.errstate(invalid="ignore"):
        sel = valid & (t >= (t[r, last] - ESTIMATION_WINDOW_S - 1e-9)[:, None])
    accel = np.clip(_row_slope(t, speed, sel), *ACCEL_LIMITS_MPS2)
    yaw_rate = np.clip(_row_slope(t, _row_unwrap(hd, sel), sel), -YAW_RATE_LIMIT, YAW_RATE_LIMIT)
    speed_last = speed[r, last]
    yaw_rate = np.where(speed_last < 0.5, 0.0, yaw_rate)  # turning in place is not how road users move
    return np.stack([tracks.x[rows][r, last], tracks.y[rows][r, last], hd[r, last], speed_last, accel, yaw_rate], 1)


def all_states(tracks: SceneTracks) -> np.ndarray:
    """(x, y, heading, speed, accel, yaw_rate) of every participant (the ego first): [M, 6]."""
    out = np.empty((len(tracks.participants), 6))
    fast = np.flatnonzero(tracks.complete)
    if fast.size:
        out[fast] = track_states(tracks, fast)
    for i in np.flatnonzero(~tracks.complete):
        out[i] = participant_state(tracks.participants[i])
    return out


def _motion(states: np.ndarray) -> MotionState:
    return MotionState(*(np.ascontiguousarray(states[:, i]) for i in range(6)))


def scene_arrays(scene: Scene, tracks: SceneTracks | None = None) -> SceneArrays:
    """The scene's motion states; `tracks` when the caller already read them (`scene_tracks`)."""
    tr = tracks if tracks is not None else scene_tracks(scene)
    states = all_states(tr)
    ego, others = tr.participants[0], tr.participants[1:]
    es = states[0]
    t0 = float(tr.t[0, tr.count[0] - 1])
    feet = np.array([p.footprint for p in others], dtype=np.float64).reshape(-1, 2)
    last_t = tr.t[np.arange(1, len(tr.participants)), tr.count[1:] - 1]
    return SceneArrays(
        t0=t0,
        ego=_motion(states[:1]),
        ego_velocity=np.array([es[3] * np.cos(es[2]), es[3] * np.sin(es[2])]),
        ego_size=ego.footprint,
        others=_motion(states[1:]),
        other_lengths=feet[:, 0],
        other_widths=feet[:, 1],
        other_last_seen=np.maximum(t0 - last_t, 0.0),
        other_ids=[p.id for p in others],
    )
