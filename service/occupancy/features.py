"""Scene -> the learned model's inputs: padded tensors and masks in the ego frame at t0.

A pure function shared by training (the dataset cache) and serving (`LearnedPredictor`), so
both see exactly the same numbers. Three streams, as the encoder reads them:

* `ego` [T, F_TRACK]: the ego's (perspective participant's) track, the last T states up to t0;
* `agents` [N, T, F_TRACK] + `agent_mask` [N, T]: every other participant's track on the same
  clock (a step with no state is masked; a participant last seen before t0 keeps its earlier
  states, masked after);
* `polylines` [P, L, F_POLY] + `polyline_mask` [P]: lane centrelines and boundaries, drivable
  area outlines and crosswalks, each resampled to L points.

Coordinates are in the ego frame at t0 (x along the ego's heading), divided by `POS_SCALE_M`;
speeds by `SPEED_SCALE_MPS`. Participants and polylines beyond `FeatureConfig.radius_m` are
dropped; the nearest `max_agents` / `max_polylines` are kept. Padding rows are all zeros with a
False mask: the encoder masks them out, so adding padding does not change its output.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from service.contract.schemas import Participant, Scene
from service.occupancy.grid import world_to_frame
from service.occupancy.map_cache import CROSSWALK, DRIVABLE, BoundedCache, polyline_sources
from service.occupancy.scene_arrays import SceneTracks, ego_frame, scene_tracks

__all__ = [
    "F_POLY",
    "F_TRACK",
    "PARTICIPANT_TYPES",
    "POLYLINE_KINDS",
    "FeatureConfig",
    "SceneFeatures",
    "collate",
    "scene_features",
    "trim_padding",
]

PARTICIPANT_TYPES = ("vehicle", "bus", "truck", "motorcyclist", "cyclist", "pedestrian", "unknown")
POLYLINE_KINDS = ("centerline", "boundary", "drivable", "crosswalk")
POS_SCALE_M = 50.0
SPEED_SCALE_MPS = 20.0
SIZE_SCALE_M = 5.0
# x, y, cos h, sin h, vx, vy, valid, length, width, dt (time before t0), type one-hot
F_TRACK = 10 + len(PARTICIPANT_TYPES)
# x, y, dx, dy (segment direction), kind one-hot
F_POLY = 4 + len(POLYLINE_KINDS)


@dataclass(frozen=True)
class FeatureConfig:
    """How a scene becomes tensors (stored in the model manifest: serving must match training)."""

    history_steps: int = 20  # T: track states per participant (2 s at 10 Hz, SPEC section 5)
    step_s: float = 0.1  # clock of the track tensors, s
    max_agents: int = 64  # N: nearest other participants kept
    max_polylines: int = 128  # P: nearest map polylines kept
    polyline_points: int = 10  # L: points per resampled polyline
    radius_m: float = 80.0  # participants and polylines farther than this from the ego are dropped
    polyline_max_len_m: float = 30.0  # longer polylines are split into pieces of at most this length

    def to_dict(self) -> dict[str, float | int]:
        return asdict(self)


@dataclass
class SceneFeatures:
    """One scene's (or, collated, a batch's) model inputs."""

    ego: np.ndarray  # [T, F_TRACK] (or [B, T, F_TRACK])
    ego_mask: np.ndarray  # [T]
    agents: np.ndarray  # [N, T, F_TRACK]
    agent_mask: np.ndarray  # [N, T]
    polylines: np.ndarray  # [P, L, F_POLY]
    polyline_mask: np.ndarray  # [P]


def _track_tensor(
    p: Participant, t0: float, origin: tuple[float, float], yaw: float, cfg: FeatureConfig
) -> tuple[np.ndarray, np.ndarray]:
    steps = cfg.history_steps
    out = np.zeros((steps, F_TRACK), dtype=np.float32)
    mask = np.zeros(steps, dtype=bool)
    ts = np.array([s["t_s"] for s in p.track_states])
    idx = np.rint((t0 - ts) / cfg.step_s).astype(np.int64)  # 0 = t0
    keep = (idx >= 0) & (idx < steps) & (np.abs(t0 - ts - idx * cfg.step_s) < 0.5 * cfg.step_s)
    if not keep.any():
        return out, mask
    sel = np.flatnonzero(keep)
    xy = np.array([[p.track_states[i]["x"], p.track_states[i]["y"]] for i in sel])
    loc = world_to_frame(xy, origin, yaw)
    hd = np.array([p.track_states[i].get("heading") for i in sel], dtype=object)
    vx = np.array([p.track_states[i].get("vx") for i in sel], dtype=object)
    vy = np.array([p.track_states[i].get("vy") for i in sel], dtype=object)
    # Headings and velocities where absent: from positions (central differences on the kept states).
    if any(h is None for h in hd) or any(v is None for v in vx) or any(v is None for v in vy):
        tt = ts[sel]
        if len(sel) >= 2:
            gx = np.gradient(xy[:, 0], tt)
            gy = np.gradient(xy[:, 1], tt)
        else:
            gx = gy = np.zeros(1)
        for j in range(len(sel)):
            if vx[j] is None or vy[j] is None:
                vx[j], vy[j] = gx[j], gy[j]
            if hd[j] is None:
                hd[j] = float(np.arctan2(vy[j], vx[j])) if np.hypot(vx[j], vy[j]) > 0.1 else yaw
    hd_f = np.asarray(hd, dtype=np.float64) - yaw
    c, s = np.cos(yaw), np.sin(yaw)
    vxf = np.asarray(vx, dtype=np.float64)
    vyf = np.asarray(vy, dtype=np.float64)
    vloc = np.stack([c * vxf + s * vyf, -s * vxf + c * vyf], axis=-1)
    length, width = p.footprint
    rows = steps - 1 - idx[sel]
    out[rows, 0] = loc[:, 0] / POS_SCALE_M
    out[rows, 1] = loc[:, 1] / POS_SCALE_M
    out[rows, 2] = np.cos(hd_f)
    out[rows, 3] = np.sin(hd_f)
    out[rows, 4] = vloc[:, 0] / SPEED_SCALE_MPS
    out[rows, 5] = vloc[:, 1] / SPEED_SCALE_MPS
    out[rows, 6] = 1.0
    out[rows, 7] = length / SIZE_SCALE_M
    out[rows, 8] = width / SIZE_SCALE_M
    out[rows, 9] = idx[sel] * cfg.step_s
    out[rows, 10 + PARTICIPANT_TYPES.index(p.type)] = 1.0
    mask[rows] = True
    return out, mask


def _split_resample(poly: np.ndarray, n: int, max_len: float) -> np.ndarray:
    """A polyline cut into equal pieces of at most `max_len`, each resampled to n points: [pieces, n, 2]."""
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    total = float(s[-1])
    pieces = max(1, int(np.ceil(total / max_len))) if total > 0 else 1
    q = ((np.arange(pieces)[:, None] + np.linspace(0.0, 1.0, n)[None, :]) * (total / pieces)).ravel()
    return np.stack([np.interp(q, s, poly[:, 0]), np.interp(q, s, poly[:, 1])], axis=-1).reshape(pieces, n, 2)


# World-frame pieces of recently seen maps (a few hundred KB each at most).
_PIECES: BoundedCache[tuple[bytes, int, float], tuple[np.ndarray, np.ndarray]] = BoundedCache(32)


def _world_pieces(scene: Scene, cfg: FeatureConfig) -> tuple[np.ndarray, np.ndarray] | None:
    """Every polyline of the map cut and resampled in the world frame ([M, L, 2], kinds [M]); None without any."""
    polys, kinds, key = polyline_sources(scene.map)
    if not polys:
        return None

    def make() -> tuple[np.ndarray, np.ndarray]:
        parts = []
        for poly, kind in zip(polys, kinds, strict=True):
            arr = np.asarray(poly, dtype=np.float64)
            if kind in (DRIVABLE, CROSSWALK):
                arr = np.concatenate([arr, arr[:1]])  # closed outlines
            parts.append(_split_resample(arr, cfg.polyline_points, cfg.polyline_max_len_m))
        kind_of = np.concatenate([np.full(len(pp), kind) for pp, kind in zip(parts, kinds, strict=True)])
        pieces = np.concatenate(parts)
        pieces.setflags(write=False)  # shared between requests
        kind_of.setflags(write=False)
        return pieces, kind_of

    return _PIECES.get_or_make((key, cfg.polyline_points, cfg.polyline_max_len_m), make)


def _polylines(
    scene: Scene, origin: tuple[float, float], yaw: float, cfg: FeatureConfig
) -> tuple[np.ndarray, np.ndarray]:
    n_pts, cap = cfg.polyline_points, cfg.max_polylines
    out = np.zeros((cap, n_pts, F_POLY), dtype=np.float32)
    mask = np.zeros(cap, dtype=bool)
    world = _world_pieces(scene, cfg)
    if world is None:
        return out, mask
    # Resampling commutes with the (rigid) frame change: cut in the world (cached), transform all pieces at once.
    pieces = world_to_frame(world[0], origin, yaw)  # [M, n, 2]
    kinds = world[1]
    dist = np.hypot(pieces[..., 0], pieces[..., 1]).min(axis=1)
    near = np.flatnonzero(dist <= cfg.radius_m)
    # Nearest first; ties broken by geometry so the order is a pure function of the map content.
    order = near[np.lexsort((pieces[near, 0, 1], pieces[near, 0, 0], kinds[near], dist[near]))][:cap]
    sel, sel_kind = pieces[order], kinds[order]
    k = len(order)
    d = np.diff(sel, axis=1, append=sel[:, -1:] + (sel[:, -1:] - sel[:, -2:-1]))
    norm = np.maximum(np.hypot(d[..., 0], d[..., 1]), 1e-6)
    out[:k, :, 0:2] = sel / POS_SCALE_M
    out[:k, :, 2] = d[..., 0] / norm
    out[:k, :, 3] = d[..., 1] / norm
    out[np.arange(k), :, 4 + sel_kind] = 1.0
    mask[:k] = True
    return out, mask


def _track_tensors(
    tracks: SceneTracks, t0: float, origin: tuple[float, float], yaw: float, cfg: FeatureConfig
) -> tuple[np.ndarray, np.ndarray]:
    """`_track_tensor` of every participant at once ([M, T, F_TRACK], [M, T]), the same arithmetic.

    Tracks without heading or velocity at some state (their derivatives depend on which states
    are kept) go through `_track_tensor` itself.
    """
    steps = cfg.history_steps
    m = len(tracks.participants)
    out = np.zeros((m, steps, F_TRACK), dtype=np.float32)
    mask = np.zeros((m, steps), dtype=bool)
    with np.errstate(invalid="ignore"):
        idx_f = np.rint((t0 - tracks.t) / cfg.step_s)
        idx = np.where(tracks.valid, idx_f, -1).astype(np.int64)
        keep = (
            tracks.valid
            & tracks.complete[:, None]
            & (idx >= 0)
            & (idx < steps)
            & (np.abs(t0 - tracks.t - idx * cfg.step_s) < 0.5 * cfg.step_s)
        )
    who, col = np.nonzero(keep)  # row-major: each participant's states in track order, as the loop assigns them
    if who.size:
        sel_idx = idx[who, col]
        loc = world_to_frame(np.stack([tracks.x[who, col], tracks.y[who, col]], -1), origin, yaw)
        hd_f = tracks.heading[who, col] - yaw
        c, s = np.cos(yaw), np.sin(yaw)
        vxf, vyf = tracks.vx[who, col], tracks.vy[who, col]
        feet = np.array([p.footprint for p in tracks.participants], dtype=np.float64)
        types = np.array([PARTICIPANT_TYPES.index(p.type) for p in tracks.participants], dtype=np.int64)
        rows = steps - 1 - sel_idx
        out[who, rows, 0] = loc[:, 0] / POS_SCALE_M
        out[who, rows, 1] = loc[:, 1] / POS_SCALE_M
        out[who, rows, 2] = np.cos(hd_f)
        out[who, rows, 3] = np.sin(hd_f)
        out[who, rows, 4] = (c * vxf + s * vyf) / SPEED_SCALE_MPS
        out[who, rows, 5] = (-s * vxf + c * vyf) / SPEED_SCALE_MPS
        out[who, rows, 6] = 1.0
        out[who, rows, 7] = feet[who, 0] / SIZE_SCALE_M
        out[who, rows, 8] = feet[who, 1] / SIZE_SCALE_M
        out[who, rows, 9] = sel_idx * cfg.step_s
        out[who, rows, 10 + types[who]] = 1.0
        mask[who, rows] = True
    for i in np.flatnonzero(~tracks.complete):
        out[i], mask[i] = _track_tensor(tracks.participants[i], t0, origin, yaw, cfg)
    return out, mask


def scene_features(
    scene: Scene,
    cfg: FeatureConfig | None = None,
    tracks: SceneTracks | None = None,
    frame: tuple[float, float, float] | None = None,
) -> SceneFeatures:
    """The model inputs of one scene (see the module docstring).

    `tracks` (`scene_tracks`) and `frame` (`ego_frame`) when the caller already has them, so a
    served request reads and fits the scene once.
    """
    cfg = cfg or FeatureConfig()
    ox, oy, yaw = frame if frame is not None else ego_frame(scene)
    tr = tracks if tracks is not None else scene_tracks(scene)
    t0 = float(tr.t[0, tr.count[0] - 1])
    all_tr, all_mk = _track_tensors(tr, t0, (ox, oy), yaw, cfg)
    ego, ego_mask = all_tr[0], all_mk[0]
    tr_o, mk_o = all_tr[1:], all_mk[1:]
    seen = mk_o.any(axis=1)
    # The last valid row is the state nearest t0; its distance in float32, as the features hold it.
    last_row = cfg.history_steps - 1 - np.argmax(mk_o[:, ::-1], axis=1)
    last = tr_o[np.arange(len(tr_o)), last_row]
    dist = np.hypot(last[:, 0], last[:, 1]) * POS_SCALE_M
    near = np.flatnonzero(seen & (dist <= cfg.radius_m))
    order = near[np.argsort(dist[near], kind="stable")][: cfg.max_agents]
    agents = np.zeros((cfg.max_agents, cfg.history_steps, F_TRACK), dtype=np.float32)
    agent_mask = np.zeros((cfg.max_agents, cfg.history_steps), dtype=bool)
    agents[: order.size] = tr_o[order]
    agent_mask[: order.size] = mk_o[order]
    polylines, polyline_mask = _polylines(scene, (ox, oy), yaw, cfg)
    return SceneFeatures(ego, ego_mask, agents, agent_mask, polylines, polyline_mask)


def trim_padding(f: SceneFeatures) -> SceneFeatures:
    """A collated batch cut after its last real participant and polyline (at least one slot of each).

    What is cut is padding only: every row past the last real one in every scene of the batch.
    """

    def used(mask: np.ndarray) -> int:
        """Rows up to the last real one in any scene: mask [B, rows, ...] (True = real)."""
        rows = np.flatnonzero(mask.reshape(mask.shape[0], mask.shape[1], -1).any(axis=(0, 2)))
        return int(rows[-1]) + 1 if rows.size else 1

    n = used(f.agent_mask)
    p = used(f.polyline_mask)
    return SceneFeatures(
        f.ego, f.ego_mask, f.agents[:, :n], f.agent_mask[:, :n], f.polylines[:, :p], f.polyline_mask[:, :p]
    )


def collate(items: Sequence[SceneFeatures]) -> SceneFeatures:
    """Stack per-scene features into a batch (leading dimension B)."""
    return SceneFeatures(
        *(
            np.stack([getattr(f, name) for f in items])
            for name in ("ego", "ego_mask", "agents", "agent_mask", "polylines", "polyline_mask")
        )
    )
