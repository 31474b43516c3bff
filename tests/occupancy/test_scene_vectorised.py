"""The vectorised scene reading agrees with the per-participant / per-polyline loops it replaced.

The loops are kept here, as they were, as the obviously-correct reference; random scenes cover
ragged and irregular tracks, missing headings and velocities, participants last seen early,
20 Hz tracks (two states per 0.1 s slot) and maps with every polyline kind.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from service.contract.schemas import Scene
from service.occupancy import context, features
from service.occupancy.features import (
    F_TRACK,
    POS_SCALE_M,
    FeatureConfig,
    _split_resample,
    _track_tensor,
    scene_features,
)
from service.occupancy.grid import GridSpec, world_to_frame
from service.occupancy.ground_truth import load_sample
from service.occupancy.map_cache import BoundedCache
from service.occupancy.networks.model import prior_logits
from service.occupancy.raster import rasterize_polygons
from service.occupancy.scene_arrays import ego_frame, ego_grid, participant_state, scene_arrays, scene_tracks

FIXTURES = Path(__file__).parent / "fixtures" / "heldout-mini"
TYPES = ("vehicle", "bus", "truck", "motorcyclist", "cyclist", "pedestrian", "unknown")


# ----------------------------------------------------------------------------- random scenes


def _track(rng: np.random.Generator, t_end: float) -> list[dict[str, Any]]:
    hz = float(rng.choice([10.0, 20.0, 5.0, 10.0]))
    n = int(rng.integers(1, 32))
    jitter = rng.random() < 0.3
    ts = t_end - np.arange(n)[::-1] / hz
    if jitter:  # irregular clocks: some states fall between the feature clock's slots
        ts = ts + rng.uniform(-0.3, 0.3, n) / hz
        ts = np.maximum.accumulate(ts + np.arange(n) * 1e-3)
    x, y = rng.uniform(-70, 70, 2)
    h, v = rng.uniform(-math.pi, math.pi), rng.uniform(0, 15)
    a, w = rng.uniform(-3, 3), rng.uniform(-0.5, 0.5)
    missing = rng.choice(["none", "heading", "velocity", "some", "all"], p=[0.55, 0.1, 0.1, 0.15, 0.1])
    out = []
    for i, t in enumerate(ts):
        tau = t - ts[-1]
        hh = h + w * tau + rng.normal(0, 0.02)
        vv = max(v + a * tau, 0.0)
        s: dict[str, Any] = {
            "t_s": float(t),
            "x": float(x + vv * math.cos(hh) * tau),
            "y": float(y + vv * math.sin(hh) * tau),
        }
        drop_h = missing in ("heading", "all") or (missing == "some" and i % 3 == 0)
        drop_v = missing in ("velocity", "all") or (missing == "some" and i % 4 == 1)
        if not drop_h:
            # Headings near +-pi wrap: the unwrap of the estimate must see them.
            s["heading"] = float((hh + math.pi) % (2 * math.pi) - math.pi)
        if not drop_v:
            s["vx"], s["vy"] = float(vv * math.cos(hh)), float(vv * math.sin(hh))
        out.append(s)
    return out


def _polyline(rng: np.random.Generator, n: int) -> list[list[float]]:
    p0 = rng.uniform(-120, 120, 2)
    steps = rng.normal(0, 1, (n - 1, 2)) * rng.uniform(0.5, 25)
    if rng.random() < 0.1:
        steps[0] = 0.0  # a repeated point
    return np.concatenate([p0[None], p0 + np.cumsum(steps, axis=0)]).tolist()


def _random_scene(seed: int) -> Scene:
    rng = np.random.default_rng(seed)
    t0 = float(rng.uniform(1.0, 10.0))
    parts = []
    for i in range(int(rng.integers(1, 40))):
        last = t0 if (i == 0 or rng.random() < 0.8) else t0 - float(rng.uniform(0.05, 2.5))
        p: dict[str, Any] = {"id": f"p{i}", "type": str(rng.choice(TYPES)), "track": _track(rng, last)}
        if rng.random() < 0.5:
            p["length_m"], p["width_m"] = float(rng.uniform(0.5, 12)), float(rng.uniform(0.5, 3))
        parts.append(p)
    body: dict[str, Any] = {"ego_id": "p0", "participants": parts}
    if rng.random() < 0.8:
        lanes = []
        for j in range(int(rng.integers(0, 12))):
            lane: dict[str, Any] = {"id": f"l{j}", "centerline": _polyline(rng, int(rng.integers(2, 12)))}
            for side in ("left_boundary", "right_boundary"):
                if rng.random() < 0.6:
                    lane[side] = _polyline(rng, int(rng.integers(2, 8)))
            lanes.append(lane)
        areas = [{"polygon": _polyline(rng, int(rng.integers(3, 9)))} for _ in range(int(rng.integers(0, 4)))]
        cws = [{"polygon": _polyline(rng, 4)} for _ in range(int(rng.integers(0, 3)))]
        body["map"] = {"lanes": lanes, "drivable_areas": areas, "crosswalks": cws}
    return Scene.model_validate(body)


SEEDS = range(60)


# ----------------------------------------------------------------------------- the loops, as they were


def _reference_features(scene: Scene, cfg: FeatureConfig) -> features.SceneFeatures:
    ox, oy, yaw = ego_frame(scene)
    t0 = scene.t0
    ego, ego_mask = _track_tensor(scene.ego, t0, (ox, oy), yaw, cfg)
    tracks = []
    for p in scene.others:
        tr, mk = _track_tensor(p, t0, (ox, oy), yaw, cfg)
        if not mk.any():
            continue
        last = tr[np.flatnonzero(mk)[-1]]
        dist = float(np.hypot(last[0], last[1]) * POS_SCALE_M)
        if dist <= cfg.radius_m:
            tracks.append((dist, tr, mk))
    tracks.sort(key=lambda t: t[0])
    agents = np.zeros((cfg.max_agents, cfg.history_steps, F_TRACK), dtype=np.float32)
    agent_mask = np.zeros((cfg.max_agents, cfg.history_steps), dtype=bool)
    for i, (_, tr, mk) in enumerate(tracks[: cfg.max_agents]):
        agents[i], agent_mask[i] = tr, mk
    polylines, polyline_mask = _reference_polylines(scene, (ox, oy), yaw, cfg)
    return features.SceneFeatures(ego, ego_mask, agents, agent_mask, polylines, polyline_mask)


def _reference_polylines(
    scene: Scene, origin: tuple[float, float], yaw: float, cfg: FeatureConfig
) -> tuple[np.ndarray, np.ndarray]:
    n_pts, cap = cfg.polyline_points, cfg.max_polylines
    out = np.zeros((cap, n_pts, features.F_POLY), dtype=np.float32)
    mask = np.zeros(cap, dtype=bool)
    raw: list[tuple[np.ndarray, int]] = []
    m = scene.map
    if m is not None:
        for lane in m.lanes:
            raw.append((np.asarray(lane.centerline, dtype=np.float64), 0))
            for b in (lane.left_boundary, lane.right_boundary):
                if b is not None and len(b) >= 2:
                    raw.append((np.asarray(b, dtype=np.float64), 1))
        for a in m.drivable_areas:
            poly = np.asarray(a.polygon, dtype=np.float64)
            raw.append((np.concatenate([poly, poly[:1]]), 2))
        for cw in m.crosswalks:
            poly = np.asarray(cw.polygon, dtype=np.float64)
            raw.append((np.concatenate([poly, poly[:1]]), 3))
    if not raw:
        return out, mask
    parts = [_split_resample(poly, n_pts, cfg.polyline_max_len_m) for poly, _ in raw]
    kinds = np.concatenate([np.full(len(pp), kind) for pp, (_, kind) in zip(parts, raw, strict=True)])
    pieces = world_to_frame(np.concatenate(parts), origin, yaw)
    dist = np.hypot(pieces[..., 0], pieces[..., 1]).min(axis=1)
    near = np.flatnonzero(dist <= cfg.radius_m)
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


def _states(scene: Scene) -> np.ndarray:
    arr = scene_arrays(scene)
    fields = ("x", "y", "heading", "speed", "accel", "yaw_rate")
    return np.concatenate([np.stack([getattr(s, f) for f in fields], 1) for s in (arr.ego, arr.others)])


@functools.cache
def _scenes() -> list[Scene]:
    fixtures = [load_sample(d, history_steps=20)[0] for d in sorted(FIXTURES.iterdir()) if d.is_dir()]
    return [_random_scene(s) for s in SEEDS] + fixtures[:4]


# ----------------------------------------------------------------------------- the checks


@pytest.mark.parametrize("i", range(len(SEEDS) + 4))
def test_scene_arrays_match_the_per_participant_fit(i: int) -> None:
    sc = _scenes()[i]
    ref = np.array([participant_state(p) for p in (sc.ego, *sc.others)])
    # The window means are summed in another order: rounding only.
    np.testing.assert_allclose(_states(sc), ref, rtol=1e-12, atol=1e-12)
    arr = scene_arrays(sc)
    assert arr.t0 == sc.t0
    assert arr.other_ids == [p.id for p in sc.others]
    np.testing.assert_array_equal(arr.other_last_seen, [max(sc.t0 - p.track[-1]["t_s"], 0.0) for p in sc.others])
    # The frame is the ego's last state as given, bit for bit (every raster and feature uses it).
    assert (float(arr.ego.x[0]), float(arr.ego.y[0]), float(arr.ego.heading[0])) == ego_frame(sc)


@pytest.mark.parametrize("i", range(len(SEEDS) + 4))
def test_features_equal_the_per_participant_loop(i: int) -> None:
    sc = _scenes()[i]
    cfg = FeatureConfig(max_agents=24, max_polylines=40) if i % 2 else FeatureConfig()
    ref = _reference_features(sc, cfg)
    for tracks in (None, scene_tracks(sc)):
        got = scene_features(sc, cfg, tracks=tracks)
        for name in ("ego", "ego_mask", "agents", "agent_mask", "polylines", "polyline_mask"):
            np.testing.assert_array_equal(getattr(got, name), getattr(ref, name), err_msg=name)


def test_the_polyline_cache_returns_what_a_recomputation_gives() -> None:
    features._PIECES.clear()
    sc = _random_scene(3)
    assert sc.map is not None and sc.map.lanes
    cfg = FeatureConfig()
    first = scene_features(sc, cfg).polylines
    assert len(features._PIECES) == 1
    again = scene_features(sc, cfg).polylines  # a hit
    np.testing.assert_array_equal(first, again)
    # Another map (one point moved) is another entry, with its own result.
    body = sc.model_dump()
    body["map"]["lanes"][0]["centerline"][0][0] += 0.5
    moved = Scene.model_validate(body)
    ref = _reference_features(moved, cfg).polylines
    np.testing.assert_array_equal(scene_features(moved, cfg).polylines, ref)
    assert len(features._PIECES) == 2


def test_the_drivable_cache_is_keyed_by_map_and_frame() -> None:
    context._DRIVABLE.clear()
    sc = next(s for s in (_random_scene(k) for k in range(200)) if s.map is not None and s.map.drivable_areas)
    assert sc.map is not None
    grid = GridSpec()

    def direct(scene: Scene) -> np.ndarray:
        assert scene.map is not None
        mask = rasterize_polygons(ego_grid(scene, grid), [a.polygon for a in scene.map.drivable_areas])
        return np.where(mask, 1.0, -1.0).astype(np.float32)

    a = context.drivable_channel(sc, grid)
    np.testing.assert_array_equal(a, direct(sc))
    assert not a.flags.writeable  # shared between requests
    np.testing.assert_array_equal(context.drivable_channel(sc, grid, scene_arrays(sc)), a)
    assert len(context._DRIVABLE) == 1
    # The same map seen from elsewhere (the ego moved) is rasterised again.
    body = sc.model_dump()
    for s in body["participants"][0]["track"]:
        s["x"] += 3.0
    moved = Scene.model_validate(body)
    np.testing.assert_array_equal(context.drivable_channel(moved, grid), direct(moved))
    assert len(context._DRIVABLE) == 2


def test_a_bounded_cache_keeps_the_most_recent() -> None:
    cache: BoundedCache[int, int] = BoundedCache(3)
    calls: list[int] = []

    def make(k: int) -> int:
        calls.append(k)
        return k * 10

    for k in (1, 2, 3, 1, 4, 1, 2):
        assert cache.get_or_make(k, lambda k=k: make(k)) == k * 10  # type: ignore[misc]
    assert len(cache) == 3
    assert calls == [1, 2, 3, 4, 2]  # 1 stayed (recently used), 2 was evicted by 4


def test_the_prior_table_equals_the_logit_per_cell() -> None:
    from service.occupancy.learned import LearnedPredictor
    from service.occupancy.networks import ModelConfig, OccupancyNet

    pred = LearnedPredictor(OccupancyNet(ModelConfig()))
    q = torch.as_tensor(np.random.default_rng(0).integers(0, 256, (2, 6, 192, 192), dtype=np.uint8))
    want = prior_logits(q, tuple(q.shape), pred.cfg.prior_logit_clip)
    got = torch.from_numpy(np.take(pred._prior_table(), q.numpy()))
    torch.testing.assert_close(got, want, rtol=0, atol=0)
    # And through the served path: the network sees exactly the logits `prior_logits` gives.
    sc = _random_scene(7)
    _, prior, _ = pred._inputs([sc])
    q_sc = torch.as_tensor(context.kinematic_prior(sc, GridSpec(), [0.5, 1.0, 1.5, 2.0, 2.5, 3.0]))[None]
    torch.testing.assert_close(prior, prior_logits(q_sc, tuple(q_sc.shape), pred.cfg.prior_logit_clip), rtol=0, atol=0)


def test_a_lone_ego_and_a_given_frame() -> None:
    sc = Scene.model_validate(
        {"ego_id": "av", "participants": [{"id": "av", "track": _track(np.random.default_rng(1), 3.0)}]}
    )
    ref = _reference_features(sc, FeatureConfig())
    arr = scene_arrays(sc)
    assert arr.other_ids == [] and arr.others.x.shape == (0,)
    frame = (float(arr.ego.x[0]), float(arr.ego.y[0]), float(arr.ego.heading[0]))
    for got in (scene_features(sc), scene_features(sc, tracks=scene_tracks(sc), frame=frame)):
        for name in ("ego", "ego_mask", "agents", "agent_mask", "polylines", "polyline_mask"):
            np.testing.assert_array_equal(getattr(got, name), getattr(ref, name), err_msg=name)


def test_the_compiled_quantise_and_lookup_equals_numpys() -> None:
    from service.occupancy.networks.model import PRIOR_LEVELS, quantize_prior

    table = prior_logits(torch.arange(256, dtype=torch.uint8), (256,), 8.0).numpy()
    p = np.random.default_rng(3).random((6, 192, 192), dtype=np.float32) ** 3
    # Where rounding decides: sqrt(p) * 255 at and either side of every half level, and the ends.
    half = (np.arange(PRIOR_LEVELS + 1, dtype=np.float32) + 0.5) / PRIOR_LEVELS
    edges = np.concatenate([half**2, np.nextafter(half**2, 0), np.nextafter(half**2, 1)]).astype(np.float32)
    p.reshape(-1)[: edges.size] = np.clip(edges, 0, 1)
    p[1, 0, :4] = [0.0, 1.0, 1e-30, 1.5]
    out = np.empty_like(p)
    context.quantised_logits(p, table, out)
    np.testing.assert_array_equal(out, np.take(table, quantize_prior(p)))
