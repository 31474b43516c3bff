"""AV penetration: the trained policy drives a share of the traffic besides the AV (evaluation only).

`PenetrationWrapper` wraps a `PoraDrivingEnv` whose AV the same policy drives (the measured
car: its reward, conflicts and return are the episode's). From the moment the AV enters, every
passenger car of the traffic (those in the network then, and those departing later) is decided
once, when first seen (or, with `radius_m`, when it first comes within that distance of the AV):
it is driven by the policy with probability `share`, by SUMO's driver otherwise. The draw is a
hash of the episode's seed and the vehicle's id, so it is seeded, independent of the order in
which vehicles appear, and nested (every car the policy drives at 25 % it also drives at 50 %).

Each controlled car has its own observation (the same kind as the AV's: the served encoder's
latent of the scene around it, or its nearest vehicles; then its own speed, acceleration,
heading error, lateral offset, route left and elapsed share of its time limit) and its own
action, one batched policy call a decision step for all of them. It moves as the AV does: the
action held over the decision step through the same kinematic bicycle (pure pursuit of a point
beside its SUMO route, `EnvConfig`'s limits), placed with `moveToXY` every SUMO step, SUMO's
speed and lane-change models switched off for it. A controlled car stops being one at its
route's end (3 m before, the AV's margin), at a collision or when it leaves the road: it is
handed back to SUMO's driver (collisions are SUMO's "warn": nobody is removed; removing a car
that moveToXY placed this step breaks libsumo's next step) and never taken again. The other
vehicles stay SUMO's and react to every controlled car.

The environment must report every vehicle (`EnvConfig(sumo_states="all")`): a controlled car
far from the AV needs its own neighbours. With `share` 0 no car is taken and the episode is the
single-AV one (tested).
"""

from __future__ import annotations

import json
import math
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import libsumo
import numpy as np

from service.contract.schemas import EncodeResponse
from sim_client.env import (
    AV_ID,
    OVERLAP_SHRINK_M,
    PoraDrivingEnv,
    expected_travel_time_s,
    leaves_road,
    neighbour_features,
    own_state,
    route_leader,
    throttle_accel,
)
from sim_client.runner import StepStates, footprint_overlaps

__all__ = ["ControlledCar", "PenetrationSpec", "PenetrationWrapper", "PolicyFleet", "controlled"]

Policy = Callable[[np.ndarray], np.ndarray]  # [n, obs] observations -> [n, 2] actions in [-1, 1]
ARRIVAL_MARGIN_M = 3.0  # m before its route's end a car has arrived (the AV's margin)
SUMO_SPEED_MODE = 31  # SUMO's defaults, restored when a car is handed back
SUMO_LANE_CHANGE_MODE = 1621


@dataclass(frozen=True)
class PenetrationSpec:
    """How much of the traffic the policy drives."""

    share: float  # in [0, 1]: the probability that a passenger car is driven by the policy
    # m: decide a car when it first comes within this distance of the AV (None: when first seen
    # anywhere in the network). A bound on the cost: every controlled car costs an observation a step.
    radius_m: float | None = None

    def __post_init__(self) -> None:
        if not 0.0 <= self.share <= 1.0:
            raise ValueError(f"penetration share must be in [0, 1], got {self.share}")
        if self.radius_m is not None and not self.radius_m > 0:
            raise ValueError(f"penetration radius must be positive, got {self.radius_m}")


def controlled(episode_seed: int, vid: str, share: float) -> bool:
    """Whether the policy drives vehicle `vid` in the episode of `episode_seed`: a uniform draw
    in [0, 1) from a hash of both, below `share` (seeded, order-free, nested in `share`)."""
    return zlib.crc32(f"{episode_seed}:{vid}".encode()) / 2**32 < share


@dataclass
class ControlledCar:
    """One car the policy drives: its route geometry and the bicycle's state."""

    vid: str
    route: np.ndarray  # [P, 2] the centreline it pursues
    route_s: np.ndarray  # [P] arc length
    margins: np.ndarray  # [P, 2] road to its right and left (m)
    limits: np.ndarray  # [P] the lane's speed limit (m/s)
    x: float
    y: float
    heading: float
    speed: float
    accel: float
    t_start: float
    time_limit_s: float
    length_m: float
    # The action held until the next decision; a car taken over between two decisions holds
    # the zero action (its speed, along its route) until the next one.
    action: tuple[float, float] = (0.0, 0.0)
    junctions: list[np.ndarray] = field(default_factory=list)  # outlines of the junctions its route crosses

    def progress(self, x: float, y: float) -> tuple[float, float, float]:
        """(arc length, signed lateral offset (left +), route direction) of the nearest route point."""
        a = self.route[:-1]
        d = np.diff(self.route, axis=0)
        len2 = np.maximum((d * d).sum(axis=1), 1e-9)
        t = np.clip(((x - a[:, 0]) * d[:, 0] + (y - a[:, 1]) * d[:, 1]) / len2, 0.0, 1.0)
        px, py = a[:, 0] + d[:, 0] * t, a[:, 1] + d[:, 1] * t
        dist = np.hypot(px - x, py - y)
        i = int(np.argmin(dist))
        direction = math.atan2(float(d[i, 1]), float(d[i, 0]))
        side = math.copysign(1.0, float(d[i, 0]) * (y - float(py[i])) - float(d[i, 1]) * (x - float(px[i])))
        return float(self.route_s[i] + t[i] * math.sqrt(len2[i])), side * float(dist[i]), direction

    def point(self, s: float) -> tuple[float, float]:
        s = min(max(s, 0.0), float(self.route_s[-1]))
        return float(np.interp(s, self.route_s, self.route[:, 0])), float(np.interp(s, self.route_s, self.route[:, 1]))

    def limit_at(self, s: float) -> float:
        i = min(max(int(np.searchsorted(self.route_s, s)), 0), len(self.route_s) - 1)
        return float(self.limits[i])

    @property
    def route_end(self) -> float:
        return float(self.route_s[-1])


@dataclass
class FleetCounts:
    """What the fleet did in an episode (info["penetration"] at its end)."""

    share: float
    candidates: int = 0  # passenger cars decided (seen, or within radius_m of the AV)
    controlled: int = 0  # of them, driven by the policy
    decisions: int = 0  # policy actions taken for controlled cars
    arrived: int = 0
    collisions: int = 0
    off_road: int = 0
    removed: int = 0  # left the network (SUMO took it out) before an ending of ours
    controlled_ids: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if k != "controlled_ids"}


class PolicyFleet:
    """The `TrafficHook` that drives the controlled cars of one environment."""

    def __init__(self, policy: Policy, spec: PenetrationSpec):
        self.policy = policy
        self.spec = spec
        self.episode_seed = 0
        self.cars: dict[str, ControlledCar] = {}
        self.decided: set[str] = set()
        self.counts = FleetCounts(spec.share)

    def start_episode(self, episode_seed: int) -> None:
        self.episode_seed = episode_seed
        self.cars = {}
        self.decided = set()
        self.counts = FleetCounts(self.spec.share)

    # -- TrafficHook

    def on_reset(self, env: PoraDrivingEnv) -> None:
        self._decide(env, env._history[-1])

    def on_decision(self, env: PoraDrivingEnv) -> None:
        if not self.cars:
            return
        cars = list(self.cars.values())
        obs = self._observations(env, cars)
        actions = np.clip(np.asarray(self.policy(obs), dtype=np.float64).reshape(len(cars), 2), -1.0, 1.0)
        for car, a in zip(cars, actions, strict=True):
            car.action = (float(a[0]), float(a[1]))
        self.counts.decisions += len(cars)

    def before_substep(self, env: PoraDrivingEnv) -> None:
        dt = env.cfg.sumo_step_s
        for car in self.cars.values():
            car.x, car.y, car.heading, car.speed, car.accel = _bicycle(env, car, car.action, dt)
            fx = car.x + 0.5 * car.length_m * math.cos(car.heading)
            fy = car.y + 0.5 * car.length_m * math.sin(car.heading)
            libsumo.vehicle.moveToXY(car.vid, "", -1, fx, fy, 90.0 - math.degrees(car.heading), keepRoute=2)
            libsumo.vehicle.setSpeed(car.vid, car.speed)

    def after_substep(self, env: PoraDrivingEnv, st: StepStates) -> None:
        assert env.session is not None
        present = set(st.ids)
        crashed = {v for c in env.session.collisions if c.time_s >= st.time_s - 1e-9 for v in (c.collider, c.victim)}
        for vid in list(self.cars):
            car = self.cars[vid]
            if vid not in present:
                self.counts.removed += 1
                del self.cars[vid]
                continue
            ending = ""
            if vid in crashed or footprint_overlaps(st, shrink=OVERLAP_SHRINK_M, of=vid):
                ending = "collisions"
            else:
                s, lat, _ = car.progress(car.x, car.y)
                i = min(int(np.searchsorted(car.route_s, s)), len(car.route_s) - 1)
                right, left = float(car.margins[i, 0]), float(car.margins[i, 1])
                if leaves_road(lat, right, left, car.x, car.y, car.junctions, env.cfg.off_road_m):
                    ending = "off_road"
                elif s >= car.route_end - ARRIVAL_MARGIN_M:
                    ending = "arrived"
            if ending:
                setattr(self.counts, ending, getattr(self.counts, ending) + 1)
                _release(vid)
                del self.cars[vid]
        self._decide(env, st)

    # -- pieces

    def _decide(self, env: PoraDrivingEnv, st: StepStates) -> None:
        """Decide every passenger car not yet decided (within radius_m of the AV, if set)."""
        av = st.ids.index(AV_ID) if AV_ID in st.ids else None
        for i, vid in enumerate(st.ids):
            if vid == AV_ID or vid in self.decided or st.types[i] != "vehicle":
                continue
            far = self.spec.radius_m is not None and (av is None or math.dist(st.xy[i], st.xy[av]) > self.spec.radius_m)
            if far:
                continue
            self.decided.add(vid)
            self.counts.candidates += 1
            if controlled(self.episode_seed, vid, self.spec.share) and self._take(env, st, i):
                self.counts.controlled += 1
                self.counts.controlled_ids.append(vid)

    def _take(self, env: PoraDrivingEnv, st: StepStates, i: int) -> bool:
        """Hand car i to the policy: its route from where it is, SUMO's driving models off."""
        vid = st.ids[i]
        edges = list(libsumo.vehicle.getRoute(vid))[max(libsumo.vehicle.getRouteIndex(vid), 0) :]
        if not edges:
            return False
        route, margins, limits = env._route_polyline(edges, libsumo.vehicle.getLaneIndex(vid))
        if len(route) < 2:
            return False
        seg = np.diff(route, axis=0)
        route_s = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
        expected = expected_travel_time_s(
            env.net,
            edges,
            speed_factor=libsumo.vehicle.getSpeedFactor(vid),
            max_speed_mps=libsumo.vehicle.getMaxSpeed(vid),
        )
        libsumo.vehicle.setSpeedMode(vid, 0)
        libsumo.vehicle.setLaneChangeMode(vid, 0)
        self.cars[vid] = ControlledCar(
            vid,
            route,
            route_s,
            margins,
            limits,
            float(st.xy[i, 0]),
            float(st.xy[i, 1]),
            float(st.heading[i]),
            float(st.speed[i]),
            0.0,
            st.time_s,
            max(env.cfg.time_limit_factor * expected, env.cfg.decision_dt_s),
            float(st.length[i]),
            junctions=env.route_junction_shapes(edges),
        )
        return True

    def _observations(self, env: PoraDrivingEnv, cars: list[ControlledCar]) -> np.ndarray:
        """Each car's observation, of the same kind and layout as the AV's; the latents' /encode
        calls go out together (the server batches them) before the first answer is read."""
        st = env._history[-1]
        if env.cfg.observation.startswith("latent"):
            calls = [
                env.client.start_json("/encode", b'{"scene":' + _scene_json(env, car) + b"}", EncodeResponse)
                for car in cars
            ]
            env.client.flush()
            feats = [np.asarray(c.result().latent, dtype=np.float32) for c in calls]
        else:
            feats = [
                neighbour_features(st, car.vid, car.x, car.y, car.heading, car.speed, env.cfg.radius_m) for car in cars
            ]
        rows = []
        route = "+route" in env.cfg.observation
        for car, z in zip(cars, feats, strict=True):
            progress = car.progress(car.x, car.y)
            lead = None
            if env.cfg.observation.endswith("+lead"):
                gap, closing = route_leader(
                    st, car.vid, car.x, car.y, car.heading, car.speed, progress[0], car.length_m, car.progress
                )
                lead = (car.limit_at(progress[0]), gap, closing)
            own = own_state(
                car.speed,
                car.accel,
                car.heading,
                car.x,
                car.y,
                progress,
                car.route_end,
                (st.time_s - car.t_start) / car.time_limit_s,
                car.point if route else None,
                lead,
            )
            rows.append(np.concatenate([z, own]))
        return np.stack(rows).astype(np.float32)


def _release(vid: str) -> None:
    """Hand a car back to SUMO's driver (removing one that moveToXY placed this step breaks
    SUMO's next step: libsumo still holds its remote control)."""
    libsumo.vehicle.setSpeed(vid, -1.0)
    libsumo.vehicle.setSpeedMode(vid, SUMO_SPEED_MODE)
    libsumo.vehicle.setLaneChangeMode(vid, SUMO_LANE_CHANGE_MODE)


def _bicycle(
    env: PoraDrivingEnv, car: ControlledCar, action: tuple[float, float], dt: float
) -> tuple[float, float, float, float, float]:
    """The AV's bicycle step (PoraDrivingEnv._bicycle) on the car's own route."""
    cfg = env.cfg
    a = throttle_accel(action[0], cfg.max_accel_mps2, cfg.max_decel_mps2)
    s, _lat, direction = car.progress(car.x, car.y)
    target = car.point(s + max(8.0, 1.5 * car.speed))
    off = action[1] * cfg.max_lateral_offset_m
    tx, ty = target[0] - math.sin(direction) * off, target[1] + math.cos(direction) * off
    desired = math.atan2(ty - car.y, tx - car.x)
    err = (desired - car.heading + math.pi) % (2 * math.pi) - math.pi
    heading = car.heading + max(-cfg.max_yaw_rate * dt, min(cfg.max_yaw_rate * dt, err))
    speed = min(max(car.speed + a * dt, 0.0), cfg.max_speed_mps)
    return car.x + speed * math.cos(heading) * dt, car.y + speed * math.sin(heading) * dt, heading, speed, a


def _scene_json(env: PoraDrivingEnv, car: ControlledCar) -> bytes:
    """The scene around a controlled car as the AV's are sent (SPEC section 4): every vehicle
    within radius_m of it at the last state, over the history, the map around; it is the ego."""
    hist = list(env._history)
    last = hist[-1]
    r = env.cfg.radius_m
    dist = np.hypot(last.xy[:, 0] - car.x, last.xy[:, 1] - car.y)
    near = {vid for vid, d in zip(last.ids, dist.tolist(), strict=True) if vid == car.vid or d <= r}
    parts: dict[str, dict[str, Any]] = {}
    for st in hist:
        t = round(st.time_s, 3)
        for i, vid in enumerate(st.ids):
            if vid not in near:
                continue
            p = parts.get(vid)
            if p is None:
                p = parts[vid] = {
                    "id": vid,
                    "type": st.types[i],
                    "length_m": float(st.length[i]),
                    "width_m": float(st.width[i]),
                    "track": [],
                }
            vx, vy = (float(v) for v in st.velocity[i])
            p["track"].append(
                {
                    "t_s": t,
                    "x": float(st.xy[i, 0]),
                    "y": float(st.xy[i, 1]),
                    "heading": float(st.heading[i]),
                    "vx": vx,
                    "vy": vy,
                }
            )
    bbox = np.array([car.x - r, car.y - r, car.x + r, car.y + r])
    head = json.dumps(
        {
            "scene_id": f"{env.cfg.scenario_dir.name}@{last.time_s:.1f}/{car.vid}",
            "ego_id": car.vid,
            "participants": list(parts.values()),
        },
        separators=(",", ":"),
        allow_nan=False,
    )
    return (head[:-1] + ',"map":' + env.netmap.spec_map_json(bbox) + "}").encode()


class PenetrationWrapper(gym.Wrapper[np.ndarray, np.ndarray, np.ndarray, np.ndarray]):
    """A `PoraDrivingEnv` in which `policy` also drives `spec.share` of the passenger cars.

    The wrapper's own interface is the environment's (the AV's observation, action, reward);
    the controlled cars' counts come in info["penetration"] at the episode's end."""

    def __init__(self, env: PoraDrivingEnv, policy: Policy, spec: PenetrationSpec):
        super().__init__(env)
        if env.cfg.sumo_states != "all":
            raise ValueError(
                "AV penetration needs EnvConfig(sumo_states='all'): controlled cars see their own neighbours"
            )
        self.fleet = PolicyFleet(policy, spec)
        env.traffic_hooks.append(self.fleet)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        self.fleet.start_episode(0 if seed is None else int(seed))
        return self.env.reset(seed=seed, options=options)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        obs, reward, term, trunc, info = self.env.step(action)
        if term or trunc:
            info["penetration"] = self.fleet.counts.as_dict()
        return obs, float(reward), term, trunc, info
