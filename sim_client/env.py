"""The driving environment: an AV in a SUMO scenario, scored by the PORA server over the network.

The AV enters a scenario of the simulation platform after a warm-up and is driven at decision
steps of 0.5 s (SUMO steps 0.1 s) by a continuous action: longitudinal acceleration and a
heading adjustment, expressed as the lateral offset (up to one lane either side) of the point on
its route it steers towards. A kinematic bicycle (speed and heading-rate limits) integrates it
and the AV is placed in SUMO each step with `moveToXY`; every other vehicle is SUMO's and
reacts to it. Steering at a point beside the route, rather than adding a raw angle, keeps a
held action from drifting off the road, which is what makes the action space learnable.

Observation: the frozen encoder's latent of the AV's scene from the server (`/encode`), or with
`observation="state"` a fixed-size vector of the nearest vehicles in the AV frame, followed by
the AV's own state; with "+route" (`"latent+route"`, `"state+route"`) the own state also gives
where the route runs ahead (`route_preview`), and with "+route+lead" also the lane's speed limit and
the vehicle ahead along the route (`route_leader`).

Reward per decision step (the paper's `r = -alpha T - delta C - gamma R` with a progress term in
front, and a collision penalty): `r = w_p * progress_m - alpha * T - delta * C - gamma * R`;
progress_m the new distance gained along the route in the step, T the time travelled in the
step, C = 1 when TTC-2 of the planned trajectory is below 2 s (a conflict, as the paper counts
it), R the risk of the planned trajectory (the current action held over the heatmap horizon) by
the chosen metric, all from the server. Without the progress term a controller that never
arrives pays the same time whether it moves or not, and standing still removes every other
penalty (docs/results/rl_study.md: the controllers learned to stand still).
An episode ends at the destination (success: terminated, info["arrived"]), at a collision
(SUMO's own detector, cross-checked by footprint overlap), when the AV leaves the road, or at
the time limit (truncated): twice the time SUMO's driver is expected to take for the route
(`expected_travel_time_s`). Every ending short of the destination charges the route left
(`w_p * remaining_m`), so neither waiting out the clock nor crashing early escapes it.
The reward's pieces are named (highway-env style) in info["reward_terms"] every step; each
episode's totals, route completion and mean speed come in info["pora_episode"] at its end
(Monitor owns "episode").
"""

from __future__ import annotations

import bisect
import dataclasses
import json
import math
import random
import tempfile
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

import gymnasium as gym
import libsumo
import numpy as np
import sumolib

from service.contract.schemas import (
    EncodeRequest,
    EncodeResponse,
    Participant,
    PoraResponse,
    Scene,
    SurrogateMetric,
    SurrogatesResponse,
    TrackState,
)
from sim_client.clients import RIDE_OUT_A_RESTART, Pending, PoraClient, PoraError, ScoringClient
from sim_client.runner import SessionConfig, StepStates, SumoSession, footprint_overlaps
from sim_client.stress import ROUTE_ERRORS, StressRuntime, StressSpec, write_stressed_level
from sim_client.sumo_map import NetMap

__all__ = [
    "EPISODE_ENDS",
    "LEAD_RANGE_M",
    "METRICS",
    "OBSERVATIONS",
    "ROUTE_PREVIEW_M",
    "EnvConfig",
    "PoraDrivingEnv",
    "RewardWeights",
    "TrafficHook",
    "distance_outside",
    "episode_end",
    "expected_travel_time_s",
    "leaves_road",
    "neighbour_features",
    "route_leader",
    "route_preview",
    "throttle_accel",
]

Observation = Literal["latent", "state", "latent+route", "state+route", "latent+route+lead", "state+route+lead"]
OBSERVATIONS: tuple[Observation, ...] = (
    "latent",
    "state",
    "latent+route",
    "state+route",
    "latent+route+lead",
    "state+route+lead",
)
# m ahead along the route of the "+route" observation's points (the junction's turn within 50 m).
ROUTE_PREVIEW_M = (10.0, 25.0, 50.0)
LEAD_RANGE_M = 100.0  # m along the route the "+lead" observation looks for the vehicle ahead
LEAD_HALF_WIDTH_M = 1.8  # m either side of the route a vehicle counts as on it (about half a lane plus a car)
Metric = Literal["pora", "ttc1", "ttc2", "density"]
METRICS: tuple[Metric, ...] = ("pora", "ttc1", "ttc2", "density")
AV_ID = "av"
NEIGHBOURS = 8  # vehicles described by the "state" observation
# The reward's named pieces (info["reward_terms"]), each already weighted: they sum to the reward.
REWARD_TERMS = ("progress", "time", "conflict", "risk", "collision", "route_left")
# Routes of up to this many segments are projected on in plain floats, longer ones over numpy
# arrays (the same numbers either way; which is faster depends on the length).
SHORT_ROUTE_SEGMENTS = 24
_TIE = 1.0 + 1e-9  # squared distances this close may order differently from np.hypot's
OVERLAP_SHRINK_M = 0.05  # bumpers that touch are not a collision (SUMO: a gap below 0 is, with mingap-factor 0)


@dataclass(frozen=True)
class RewardWeights:
    """The reward's weights, each with its unit (a decision step's reward is in reward units).

    r = progress * progress_m - alpha * T - delta * C - gamma * R - collision * [collided or off road]
    and, once at an ending short of the destination, - progress * remaining_m.

    The scale: driving at 13.9 m/s (50 km/h) earns 1.39 a second, against 0.2 a second of time,
    1 a conflicting step (2 a second at most) and up to 1 a step of risk; so risk and conflicts
    can outweigh speed locally, but a route of at least 150 m (min_route_m) is worth 15 or more
    reached and costs as much again when it is left, which no standing policy can make up.
    """

    progress: float = 0.1  # w_p, per metre gained along the route (and per metre left at an early end)
    alpha: float = 0.2  # per second travelled: the pressure to reach the destination
    delta: float = 1.0  # per conflicting decision step (TTC-2 < conflict_ttc_s on the planned trajectory)
    gamma: float = 1.0  # per unit of risk of the planned trajectory, in [0, 1], per decision step
    collision: float = 20.0  # once, at a collision or leaving the road
    conflict_ttc_s: float = 2.0  # s, the paper's conflict threshold on TTC-2
    # x the lane's speed limit: the progress paid in a step is at most this x the limit x the step's
    # time, so driving faster than the limit earns nothing more per metre than driving at it (the
    # route left is still charged in full). None: every metre pays. Why: the 50,000-step controllers
    # that crashed drove 24 m/s on 13.9 m/s urban roads and rear-ended (docs/results/rl_study.md).
    speed_cap: float | None = None


@dataclass
class EnvConfig:
    """Everything an episode depends on; units in the comments."""

    scenario_dir: Path  # one folder of `pora sim scenarios`
    level: str = "free"  # demand level: low | free | congested
    server_url: str = "http://127.0.0.1:8000"  # or several, comma-separated: calls go round robin
    api_key: str | None = None
    metric: Metric | None = "pora"  # None: no risk term (the metric-free evaluation reward)
    # Metrics whose risk of the planned trajectory is computed and logged (info["risks"]) but not
    # rewarded: the motion never depends on the metric, so one episode gives every metric's reward.
    log_risks: tuple[Metric, ...] = ()
    control: Literal["agent", "sumo"] = "agent"  # "sumo": SUMO's own driver drives the AV (a fixed policy)
    observation: Observation = "latent"  # see OBSERVATIONS and the module's docstring
    weights: RewardWeights = field(default_factory=RewardWeights)
    decision_dt_s: float = 0.5  # s between actions
    sumo_step_s: float = 0.1  # s per SUMO step
    warmup_s: float = 60.0  # s of traffic before the AV enters
    # s, the time limit (truncation); None: time_limit_factor x the time SUMO's driver is expected
    # to take for the episode's route (expected_travel_time_s), so that arriving is possible.
    max_episode_s: float | None = None
    time_limit_factor: float = 2.0  # x SUMO's driver's expected travel time, with max_episode_s None
    plan_horizon_s: float = 3.0  # s the current action is held for the planned trajectory
    history_s: float = 2.0  # s of tracks in the scene sent to the server
    radius_m: float = 60.0  # m, participants and map around the AV in the scene
    # The throttle action[0] in [-1, 1] maps linearly on each side (throttle_accel): +1 is
    # max_accel_mps2, -1 is -max_decel_mps2. Unequal limits make zero-mean exploration noise brake
    # on average; equal ones make it accelerate as much as it brakes (docs/results/rl_study.md).
    max_accel_mps2: float = 2.5  # m/s², action +1
    max_decel_mps2: float = 5.0  # m/s², action -1
    max_lateral_offset_m: float = 3.2  # action[1] = +-1: steer at a point this far left/right of the route
    max_yaw_rate: float = 0.6  # rad/s, the bicycle's heading-rate limit
    max_speed_mps: float = 25.0
    depart_speed_mps: float = 5.0  # the AV enters slowly: reaching the destination sooner is its to earn
    min_route_m: float = 150.0  # m, shortest route an episode drives
    off_road_m: float = 1.0  # m beyond the road's outer lane edge counts as leaving the road
    av_length_m: float = 4.6
    av_width_m: float = 1.9
    request_timeout_s: float = 10.0
    # "around_av": SUMO reports only the vehicles near enough to the AV to reach its scene (a
    # context subscription, see _watch_range); "all": every vehicle (the same episodes, slower).
    sumo_states: Literal["around_av", "all"] = "around_av"
    sumo_args: tuple[str, ...] = ()  # extra SUMO options (the planner's device.ssm cross-check)
    # A stress family acted out around the AV (sim_client.stress): the level's demand is rewritten
    # per episode with the spec's severity and frequency, its seed drawn from the episode's seed, and
    # its run-time events (a leader's abrupt braking, forced cut-ins) applied every SUMO step.
    stress: StressSpec | None = None


class TrafficHook(Protocol):
    """Something besides the AV's controller driving vehicles of the episode's traffic (the AV
    penetration wrapper, sim_client.penetration). The environment calls it at four points and
    otherwise runs as without it: once the AV has entered (`on_reset`), at the start of every
    decision step before the AV's own requests (`on_decision`), and around every SUMO substep
    of it (`before_substep`, `after_substep` with the states SUMO reported)."""

    def on_reset(self, env: PoraDrivingEnv) -> None: ...

    def on_decision(self, env: PoraDrivingEnv) -> None: ...

    def before_substep(self, env: PoraDrivingEnv) -> None: ...

    def after_substep(self, env: PoraDrivingEnv, st: StepStates) -> None: ...


def throttle_accel(throttle: float, max_accel_mps2: float, max_decel_mps2: float) -> float:
    """a = u max_accel for u >= 0, u max_decel for u < 0 (m/s²): the throttle u in [-1, 1] as an
    acceleration, for the AV and for every car a policy drives (sim_client.penetration)."""
    return throttle * (max_accel_mps2 if throttle >= 0 else max_decel_mps2)


def distance_outside(polygon: np.ndarray, x: float, y: float) -> float:
    """0 for a point inside the polygon [P, 2] (even-odd rule), else its distance to the outline (m)."""
    a, b = polygon, np.roll(polygon, -1, axis=0)
    crosses = (a[:, 1] > y) != (b[:, 1] > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = a[:, 0] + (y - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
    if int(np.count_nonzero(crosses & (x < x_at))) % 2 == 1:
        return 0.0
    d = b - a
    t = np.clip(((x - a[:, 0]) * d[:, 0] + (y - a[:, 1]) * d[:, 1]) / np.maximum((d * d).sum(axis=1), 1e-12), 0.0, 1.0)
    return float(np.hypot(a[:, 0] + t * d[:, 0] - x, a[:, 1] + t * d[:, 1] - y).min())


def leaves_road(
    lat: float, right: float, left: float, x: float, y: float, junctions: Sequence[np.ndarray], off_road_m: float
) -> bool:
    """Off the road: more than off_road_m beyond the route's outer lane edges (the lateral offset
    `lat`, left +, against the road's extent `right` and `left` of the route) and more than off_road_m
    outside every junction the route crosses (SUMO's junction shapes). Across a junction the route
    is a chord from one edge's lane to the next, not the curve SUMO's lanes take through it, so the
    lane margins alone call a car on a wide junction's asphalt off the road (SUMO's own driver, on
    downtown Austin)."""
    if -(right + off_road_m) <= lat <= left + off_road_m:
        return False
    return all(distance_outside(j, x, y) > off_road_m for j in junctions)


def neighbour_features(
    st: StepStates, ego_id: str, x: float, y: float, heading: float, speed: float, radius_m: float
) -> np.ndarray:
    """The `state` observation's vehicles: the NEIGHBOURS nearest others within radius_m of
    (x, y), each (forward, left, forward speed relative to `speed`, lateral speed) in the frame
    of `heading`, scaled to about [-1, 1], nearest first, zero rows for the missing."""
    c, s = math.cos(heading), math.sin(heading)
    rows = []
    vel = st.velocity
    for i, vid in enumerate(st.ids):
        if vid == ego_id:
            continue
        dx, dy = st.xy[i, 0] - x, st.xy[i, 1] - y
        if dx * dx + dy * dy > radius_m**2:
            continue
        u, v = c * dx + s * dy, -s * dx + c * dy
        du = c * vel[i, 0] + s * vel[i, 1] - speed
        dv = -s * vel[i, 0] + c * vel[i, 1]
        rows.append((u * u + v * v, [u / 50.0, v / 50.0, du / 20.0, dv / 20.0]))
    rows.sort(key=lambda r: r[0])
    feats = np.zeros((NEIGHBOURS, 4), dtype=np.float32)
    for k, (_d, f) in enumerate(rows[:NEIGHBOURS]):
        feats[k] = f
    return feats.ravel()


def route_preview(
    point: Callable[[float], tuple[float, float]], s: float, x: float, y: float, heading: float
) -> list[float]:
    """The "+route" observation's part: where the route is ROUTE_PREVIEW_M ahead of arc length `s`
    (`point(s)` -> its x, y), in the frame of (x, y, heading): (forward / 50, left / 10) each.

    Why: the latent describes the traffic, and the own state where the AV is on its route, but nothing
    said that the route turns at the junction ahead; the 50,000-step controllers entered the turn at
    25 m/s and left the road (docs/results/rl_study.md, "Fifth sitting"). MetaDrive's observation
    carries the route's next checkpoints in the vehicle's frame the same way.
    """
    c, sn = math.cos(heading), math.sin(heading)
    out: list[float] = []
    for ahead in ROUTE_PREVIEW_M:
        px, py = point(s + ahead)
        dx, dy = px - x, py - y
        out += [(c * dx + sn * dy) / 50.0, (-sn * dx + c * dy) / 10.0]
    return out


def route_leader(
    st: StepStates,
    ego_id: str,
    x: float,
    y: float,
    heading: float,
    speed: float,
    s_ego: float,
    ego_length_m: float,
    progress: Callable[[float, float], tuple[float, float, float]],
) -> tuple[float, float]:
    """The vehicle ahead along the route: (gap m, closing speed m/s) to the nearest other vehicle whose
    centre projects onto the route ahead of `s_ego` within LEAD_HALF_WIDTH_M of it, bumper to bumper
    (negative when the footprints overlap); (LEAD_RANGE_M, 0.0) when none is within LEAD_RANGE_M.
    `progress(x, y)` -> (arc length, lateral offset, route direction) on the route.

    Why: all the 50,000-step controllers' collisions were rear-ends of the car ahead at ~24 m/s, and a
    linear probe recovers the gap to it from the latent and own state with R^2 0.67 only (docs/results/
    rl_study.md, "Fifth sitting"); SUMO's driver reads its leader directly, MetaDrive's agents a lidar.
    """
    c, sn = math.cos(heading), math.sin(heading)
    reach2 = (LEAD_RANGE_M + 10.0) ** 2
    best, closing = LEAD_RANGE_M, 0.0
    for i, vid in enumerate(st.ids):
        if vid == ego_id:
            continue
        xo, yo = float(st.xy[i, 0]), float(st.xy[i, 1])
        dx, dy = xo - x, yo - y
        # Only what lies ahead in the AV's frame is projected (the projection is the costly part).
        if dx * dx + dy * dy > reach2 or c * dx + sn * dy < -ego_length_m:
            continue
        s_o, lat, direction = progress(xo, yo)
        if s_o <= s_ego or abs(lat) > LEAD_HALF_WIDTH_M:
            continue
        gap = s_o - s_ego - 0.5 * (ego_length_m + float(st.length[i]))
        if gap < best:
            best = gap
            closing = speed - float(st.speed[i]) * math.cos(float(st.heading[i]) - direction)
    return best, closing


def own_state(
    speed: float,
    accel: float,
    heading: float,
    x: float,
    y: float,
    progress: tuple[float, float, float],
    route_end: float,
    elapsed_share: float,
    point: Callable[[float], tuple[float, float]] | None = None,
    lead: tuple[float, float, float] | None = None,
) -> np.ndarray:
    """The observation's own part, for the AV and every car a policy drives (one layout for both):
    speed, acceleration, heading error, lateral offset, route left and share of the time limit used,
    scaled to about [-1, 1]; with `point` (the route's x, y at an arc length: the "+route"
    observations) followed by `route_preview`; with `lead` (the "+lead" observations: the lane's
    speed limit m/s and `route_leader`'s gap m and closing speed m/s) by those three, scaled.
    `progress`: (arc length, lateral offset, route direction)."""
    s, lat, direction = progress
    err = (heading - direction + math.pi) % (2 * math.pi) - math.pi
    own = [speed / 20.0, accel / 5.0, err, lat / 2.0, min(route_end - s, 500.0) / 500.0, elapsed_share]
    if point is not None:
        own += route_preview(point, s, x, y, heading)
    if lead is not None:
        limit, gap, closing = lead
        own += [limit / 20.0, min(max(gap, 0.0), LEAD_RANGE_M) / LEAD_RANGE_M, closing / 20.0]
    return np.array(own, dtype=np.float32)


def _find(folder: Path, suffix: str) -> Path:
    hits = sorted(folder.glob(f"*{suffix}"))
    if not hits:
        raise FileNotFoundError(f"no *{suffix} in {folder}")
    return hits[0]


def _red_intervals(states: Sequence[tuple[float, str]], link: int) -> tuple[list[float], float]:
    """The lengths (s) of the cyclic intervals in which link `link` of a signal program must stop
    (red, red-yellow, or yellow: a driver that can stop at yellow does), and the cycle (s)."""
    cycle = sum(d for d, _ in states)
    stop = [st[link] in "rRuy" if link < len(st) else False for _, st in states]
    if all(stop):
        return [cycle], cycle
    if not any(stop):
        return [], cycle
    # Rotate so the cycle starts at a green phase: every red interval is then one run.
    k = stop.index(False)
    runs: list[float] = []
    current = 0.0
    for i in range(len(states)):
        j = (k + i) % len(states)
        if stop[j]:
            current += states[j][0]
        elif current > 0.0:
            runs.append(current)
            current = 0.0
    if current > 0.0:
        runs.append(current)
    return runs, cycle


def expected_travel_time_s(
    net: Any, edges: Sequence[str], speed_factor: float = 1.0, max_speed_mps: float = float("inf")
) -> float:
    """The time (s) SUMO's driver is expected to take along `edges` with the road to itself:
    each edge at its desired speed, min(speed limit x speed_factor, the vehicle's max speed),
    plus at each signalised connection the mean wait of a driver arriving at a uniformly random
    moment of the cycle, sum(red_i^2) / (2 cycle) (the best lane's, if several lead on). `net`
    is a sumolib net read with withPrograms=True. Queues, turns and accelerating are left out:
    the time limit's factor (2 by default) is the allowance for them (measured in docs/rl.md)."""
    programs: dict[str, list[tuple[float, str]]] = {}
    for tls in net.getTrafficLights():
        progs = tls.getPrograms()
        if progs:
            first = progs[sorted(progs)[0]]  # the program SUMO runs unless told otherwise
            programs[tls.getID()] = [(float(ph.duration), ph.state) for ph in first.getPhases()]
    total = 0.0
    for i, eid in enumerate(edges):
        edge = net.getEdge(eid)
        total += edge.getLength() / max(min(edge.getSpeed() * speed_factor, max_speed_mps), 0.1)
        if i + 1 == len(edges):
            break
        waits = []
        for conn in edge.getOutgoing().get(net.getEdge(edges[i + 1]), []):
            tls_id = conn.getTLSID()
            if not tls_id or tls_id not in programs:
                waits.append(0.0)
                continue
            runs, cycle = _red_intervals(programs[tls_id], conn.getTLLinkIndex())
            waits.append(sum(r * r for r in runs) / (2.0 * cycle) if cycle > 0 else 0.0)
        total += min(waits, default=0.0)
    return total


EPISODE_ENDS: tuple[str, ...] = ("arrived", "collision", "off_road", "removed", "time_limit")


def episode_end(arrived: bool, collided: bool, off_road: bool, removed: bool) -> str:
    """Why an episode ended, one of EPISODE_ENDS. `removed`: SUMO took the AV out of the
    simulation short of its destination (a teleport out of a jam); it counts as neither a
    collision nor an arrival, so the tables show it on its own."""
    if arrived:
        return "arrived"
    if collided:
        return "collision"
    if off_road:
        return "off_road"
    return "removed" if removed else "time_limit"


class PoraDrivingEnv(gym.Env[np.ndarray, np.ndarray]):
    """A gymnasium environment; one per process (libsumo runs one simulation per process)."""

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 (gymnasium declares it an instance field)

    def __init__(self, config: EnvConfig, client: ScoringClient | None = None):
        super().__init__()
        self.cfg = config
        self.net_file = _find(config.scenario_dir, ".net.xml")
        self.route_file = config.scenario_dir / f"{config.level}.rou.xml"
        if not self.route_file.exists():
            raise FileNotFoundError(f"no demand level {config.level!r} in {config.scenario_dir}")
        self.net = sumolib.net.readNet(str(self.net_file), withInternal=False, withPrograms=True)
        self.netmap = NetMap(self.net_file)
        self._od = self._od_pairs()
        self.client: ScoringClient = client or PoraClient(
            config.server_url,
            api_key=config.api_key,
            timeout_s=config.request_timeout_s,
            retry=RIDE_OUT_A_RESTART,
        )
        if config.observation not in OBSERVATIONS:
            raise ValueError(f"observation: {config.observation!r}; one of {', '.join(OBSERVATIONS)}")
        self.latent_dim = self._latent_dim() if config.observation.startswith("latent") else 4 * NEIGHBOURS
        own = 6 + (2 * len(ROUTE_PREVIEW_M) if "+route" in config.observation else 0)
        own += 3 if config.observation.endswith("+lead") else 0
        self._obs_dim = self.latent_dim + own
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(self._obs_dim,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.session: SumoSession | None = None
        self._stress_runtime: StressRuntime | None = None
        self._tmp = tempfile.TemporaryDirectory(prefix="pora-env-")
        self._history: deque[StepStates] = deque(maxlen=round(config.history_s / config.sumo_step_s) + 1)
        # The scene JSON of the present state: the observation at the end of a step and the
        # reward's requests at the start of the next read the same history and position.
        self._scene_cache: tuple[tuple[object, ...], bytes] | None = None
        self._state_json: dict[int, tuple[StepStates, dict[str, str]]] = {}  # id(state) -> its track entries
        self._watch_m = 0.0  # the range SUMO reports vehicles in around the AV (sumo_states="around_av")
        self._seg_rows: list[tuple[float, float, float, float, float]] | None = None  # set per episode
        self.route_junctions: list[np.ndarray] = []  # outlines of the junctions the route crosses, per episode
        self._heads: dict[str, str] = {}  # per vehicle: its scene entry up to its track, per episode
        # Other drivers of the traffic (sim_client.penetration); none: SUMO drives every other vehicle.
        self.traffic_hooks: list[TrafficHook] = []

    # ------------------------------------------------------------------ set-up

    def _latent_dim(self) -> int:
        """The served encoder's latent size, probed once with a scene of the AV alone."""
        probe = Scene(
            ego_id=AV_ID,
            participants=[
                Participant(
                    id=AV_ID,
                    track=[
                        TrackState(t_s=0.0, x=0.0, y=0.0, heading=0.0, vx=5.0, vy=0.0),
                        TrackState(t_s=0.1, x=0.5, y=0.0, heading=0.0, vx=5.0, vy=0.0),
                    ],
                )
            ],
        )
        try:
            return len(self.client.encode(EncodeRequest(scene=probe)).latent)
        except PoraError as exc:
            raise RuntimeError(
                f"the server cannot encode ({exc}): serve a learned model, or use observation='state'"
            ) from None

    def _od_pairs(self) -> list[tuple[str, str]]:
        edges = [e for e in self.net.getEdges() if e.allows("passenger")]
        sources = [e for e in edges if not e.getIncoming()] or edges
        sinks = [e for e in edges if not e.getOutgoing()] or edges
        pairs = []
        for a in sources:
            for b in sinks:
                if a is b and (a.getOutgoing() or a.getIncoming()):
                    continue  # a one-edge route only on a network that has nothing else
                path, _cost = self.net.getShortestPath(a, b, vClass="passenger")
                if path and sum(e.getLength() for e in path) >= self.cfg.min_route_m:
                    pairs.append((a.getID(), b.getID()))
        if not pairs:
            raise RuntimeError(f"{self.net_file.name}: no route of at least {self.cfg.min_route_m} m")
        return sorted(pairs)

    def _route_polyline(self, edges: list[str], lane_index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The centreline the AV pursues (its entry lane, kept on every edge where it exists) and,
        per point, how far the road extends to its right and left (m) and the lane's speed limit (m/s).
        The entry lane is kept by its rank among the lanes cars may use, so that on an edge with a
        sidewalk or a bicycle lane where the entry edge had none (OSM imports) the route stays on a
        car lane; where every edge has the same lanes (the generated networks) this is the same lane."""
        pts: list[tuple[float, float]] = []
        margins: list[tuple[float, float]] = []
        limits: list[float] = []
        first = self.net.getEdge(edges[0]).getLanes()
        rank = sum(1 for ln in first[: min(lane_index, len(first) - 1)] if ln.allows("passenger"))
        for eid in edges:
            lanes = self.net.getEdge(eid).getLanes()
            usable = [ln.getIndex() for ln in lanes if ln.allows("passenger")]
            li = usable[min(rank, len(usable) - 1)] if usable else min(lane_index, len(lanes) - 1)
            right = sum(ln.getWidth() for ln in lanes[:li]) + 0.5 * lanes[li].getWidth()
            left = sum(ln.getWidth() for ln in lanes[li + 1 :]) + 0.5 * lanes[li].getWidth()
            for p in lanes[li].getShape():
                if not pts or math.dist(pts[-1], p) > 0.05:
                    pts.append((float(p[0]), float(p[1])))
                    margins.append((right, left))
                    limits.append(float(lanes[li].getSpeed()))
        return np.asarray(pts), np.asarray(margins), np.asarray(limits)

    def route_junction_shapes(self, edges: Sequence[str]) -> list[np.ndarray]:
        """The outlines [P, 2] of the junctions a route crosses (each edge's end but the last)."""
        shapes = [np.asarray(self.net.getEdge(e).getToNode().getShape(), dtype=float) for e in edges[:-1]]
        return [sh for sh in shapes if len(sh) >= 3]

    # ------------------------------------------------------------------ episode

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        episode_seed = int(self.np_random.integers(0, 2**31 - 1))
        rng = random.Random(episode_seed)
        self._close_session()
        sumo_seed = rng.randrange(1 << 30)
        self._stress_runtime = None
        route_file = self.route_file
        if self.cfg.stress is not None:
            # A stressed copy of the level's demand, drawn from the episode's seed (so every driver
            # on that seed meets the same stressed traffic) on a stream of its own: the SUMO seed
            # and the AV's route stay the plain episode's, so a stressed episode is paired with the
            # plain one on its seed and differs from it by the family alone.
            stress_seed = random.Random(f"{episode_seed}:stress").randrange(1 << 30)
            spec = dataclasses.replace(self.cfg.stress, seed=stress_seed)
            route_file = Path(self._tmp.name) / f"{self.cfg.level}.stressed.rou.xml"
            meta = json.loads((self.cfg.scenario_dir / "scenario.json").read_text())
            plan = write_stressed_level(
                self.route_file, route_file, spec, self.net_file, float(meta.get("duration_s", 3600.0))
            )
            self._stress_runtime = StressRuntime(plan, step_length=self.cfg.sumo_step_s)
        self.session = SumoSession(
            SessionConfig(
                self.net_file,
                [route_file],
                seed=sumo_seed,
                step_length=self.cfg.sumo_step_s,
                states_of="watched" if self.cfg.sumo_states == "around_av" else "all",
                extra_args=list(self.cfg.sumo_args) + (list(ROUTE_ERRORS) if self.cfg.stress is not None else []),
            )
        ).start()
        for _ in range(round(self.cfg.warmup_s / self.cfg.sumo_step_s)):
            self.advance()
        # options["route"]: this episode's route, an index into the sorted OD pairs (modulo their
        # number), so that evaluation can cover every route; otherwise drawn from the seed.
        wanted = (options or {}).get("route")
        if wanted is not None and (not isinstance(wanted, int | np.integer) or isinstance(wanted, bool) or wanted < 0):
            raise ValueError(f'options["route"]: {wanted!r}; a route index >= 0 (or None: drawn from the seed)')
        for _attempt in range(20):
            src, dst = rng.choice(self._od) if wanted is None else self._od[wanted % len(self._od)]
            edges = [
                e.getID()
                for e in self.net.getShortestPath(self.net.getEdge(src), self.net.getEdge(dst), vClass="passenger")[0]
            ]
            if self._insert(edges):
                break
        else:
            raise RuntimeError(f"could not insert the AV in {self.cfg.scenario_dir.name}")
        self.route, self.route_margins, self.route_limits = self._route_polyline(
            edges, libsumo.vehicle.getLaneIndex(AV_ID)
        )
        self.route_junctions = self.route_junction_shapes(edges)
        seg = np.diff(self.route, axis=0)
        self.route_s = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
        # The route's segments as contiguous columns, once per episode: the nearest-point search
        # runs about 40 times a decision step (the 3 s plan is 30 bicycle steps).
        a = self.route[:-1]
        self._seg_ax, self._seg_ay = a[:, 0].copy(), a[:, 1].copy()
        self._seg_dx, self._seg_dy = seg[:, 0].copy(), seg[:, 1].copy()
        self._seg_len2 = np.maximum(self._seg_dx * self._seg_dx + self._seg_dy * self._seg_dy, 1e-9)
        self._route_x, self._route_y = self.route[:, 0].copy(), self.route[:, 1].copy()
        self._route_end = float(self.route_s[-1])
        # The same numbers as plain floats for short routes (_route_progress, _route_point).
        short = len(seg) <= SHORT_ROUTE_SEGMENTS
        self._seg_rows = (
            list(
                zip(
                    *(v.tolist() for v in (self._seg_ax, self._seg_ay, self._seg_dx, self._seg_dy, self._seg_len2)),
                    strict=True,
                )
            )
            if short
            else None
        )
        self._route_s_list = self.route_s.tolist()
        self._route_x_list, self._route_y_list = self._route_x.tolist(), self._route_y.tolist()
        self._scene_cache = None
        self._heads = {}
        self.t_start = self.session.time
        self.steps = 0
        self.episode_return = 0.0
        self.conflicts = 0
        self.terms_total = dict.fromkeys(REWARD_TERMS, 0.0)
        self.risk_totals: dict[str, float] = {}
        # Progress is the furthest point reached along the route: a nearest-point projection that
        # jumps back and forth (a bend, a lateral swerve) must not pay the same metres twice.
        self.s_start = self.s_best = self._route_progress(self.x, self.y)[0]
        self.route_m = max(self._route_end - self.s_start, 1e-6)
        self.expected_s = expected_travel_time_s(
            self.net,
            edges,
            speed_factor=libsumo.vehicletype.getSpeedFactor("av_type"),
            max_speed_mps=libsumo.vehicletype.getMaxSpeed("av_type"),
        )
        self.time_limit_s = (
            self.cfg.max_episode_s
            if self.cfg.max_episode_s is not None
            else self.cfg.time_limit_factor * self.expected_s
        )
        self.odometer_m = 0.0
        info = {
            "route": f"{src}>{dst}",
            "route_m": self.route_m,
            "expected_travel_time_s": self.expected_s,
            "time_limit_s": self.time_limit_s,
        }
        for hook in self.traffic_hooks:
            hook.on_reset(self)
        return self._observe(), info

    def _insert(self, edges: list[str]) -> bool:
        assert self.session is not None
        rid = f"r_{self.session.time:.1f}"
        libsumo.route.add(rid, edges)
        # An AV from a failed attempt is still waiting to enter (pending, not yet in getIDList):
        # SUMO refuses a second vehicle of its id, so it goes first either way.
        if AV_ID in libsumo.vehicle.getIDList() or AV_ID in libsumo.simulation.getPendingVehicles():
            libsumo.vehicle.remove(AV_ID)
        if "av_type" not in libsumo.vehicletype.getIDList():
            libsumo.vehicletype.copy("DEFAULT_VEHTYPE", "av_type")
            libsumo.vehicletype.setLength("av_type", self.cfg.av_length_m)
            libsumo.vehicletype.setWidth("av_type", self.cfg.av_width_m)
        libsumo.vehicle.add(
            AV_ID, rid, typeID="av_type", depart="now", departSpeed=str(self.cfg.depart_speed_mps), departLane="best"
        )
        for _ in range(round(10.0 / self.cfg.sumo_step_s)):  # it enters when its lane has room
            st = self.advance()
            if self.cfg.sumo_states == "around_av" and AV_ID in self.session.departed:
                self._watch_m = self._watch_range(libsumo.vehicle.getIDList())
                st = self.session.watch(AV_ID, self._watch_m)
            self._history.append(st)
            if AV_ID in st.ids:
                if self.cfg.control == "agent":  # the agent, not SUMO's driver model, decides
                    libsumo.vehicle.setSpeedMode(AV_ID, 0)
                    libsumo.vehicle.setLaneChangeMode(AV_ID, 0)
                i = st.ids.index(AV_ID)
                self.x, self.y = (float(v) for v in st.xy[i])
                self.heading = float(st.heading[i])
                self.speed = float(st.speed[i])
                self.accel = 0.0
                self._history.clear()
                self._history.append(st)
                return True
        return False

    def _watch_range(self, vids: Sequence[str]) -> float:
        """How far from the AV (front bumper to front bumper) SUMO must report vehicles for the
        scene to be the one every vehicle's states give, for vehicles `vids`: one within
        radius_m of the AV at the end of the history was at most history_s * (its top speed +
        the AV's) farther from it at the start, plus half of both lengths (the scene measures
        from the centres) and a margin. Top speed: the vehicle's maxSpeed, which SUMO never
        exceeds (teleports aside: a jump out of a jam is not bounded by speed)."""
        v_av = self.cfg.max_speed_mps if self.cfg.control == "agent" else libsumo.vehicle.getMaxSpeed(AV_ID)
        reach = 0.0
        for vid in vids:
            if vid == AV_ID:
                continue
            reach = max(
                reach, self.cfg.history_s * libsumo.vehicle.getMaxSpeed(vid) + 0.5 * libsumo.vehicle.getLength(vid)
            )
        return self.cfg.radius_m + self.cfg.history_s * v_av + 0.5 * self.cfg.av_length_m + reach + 10.0

    def _watch_departures(self, st: StepStates) -> StepStates:
        """Widen the watch range when a vehicle that needs more (faster, longer) enters; the
        states of this step read again with the new range."""
        assert self.session is not None
        if AV_ID not in st.ids:
            return st  # it left (arrived, removed): nothing to watch, and SUMO knows it no more
        need = self._watch_range(self.session.departed)
        if need <= self._watch_m:
            return st
        self._watch_m = need
        return self.session.watch(AV_ID, need)

    def advance(self) -> StepStates:
        """One SUMO step, then the stress family's run-time events (if any) for the vehicles it saw."""
        assert self.session is not None
        st = self.session.step()
        if self._stress_runtime is not None:
            self._stress_runtime.step(self.session.time, self.session.departed)
        return st

    def _close_session(self) -> None:
        if self.session is not None:
            self.session.close()
            self.session = None

    def close(self) -> None:
        self._close_session()
        self.client.close()
        self._tmp.cleanup()

    # ------------------------------------------------------------------ dynamics

    def _route_progress(self, x: float, y: float) -> tuple[float, float, float]:
        """(arc length s, signed lateral offset (left +), route direction) of the nearest route point."""
        if self._seg_rows is None:
            return self._route_progress_arrays(x, y)
        # A short route (the catalogue's have 3 to 10 segments): the same float64 operations per
        # segment as the array form below, in plain floats. It runs about 40 times a decision step,
        # and numpy's per-call cost on arrays this short (a dozen ufuncs) was most of it.
        best_d2 = math.inf
        near: list[tuple[float, int, float, float, float]] = []  # (d2, segment, t, px, py), the nearest few
        for k, (ax, ay, dx, dy, len2) in enumerate(self._seg_rows):
            t = min(max(((x - ax) * dx + (y - ay) * dy) / len2, 0.0), 1.0)
            px, py = ax + dx * t, ay + dy * t
            ex, ey = px - x, py - y
            d2 = ex * ex + ey * ey
            if d2 <= best_d2 * _TIE:
                if d2 < best_d2:
                    best_d2 = d2
                    near = [c for c in near if c[0] <= d2 * _TIE]
                near.append((d2, k, t, px, py))
        # The array form picks the first least np.hypot; squared sums order the segments the same
        # except where two lie within rounding of each other (a point beside a bend's vertex, which
        # both segments end at): those few are settled by np.hypot itself, first one first.
        i, t, px, py, dist = -1, 0.0, 0.0, 0.0, math.inf
        for _d2, k, tk, pxk, pyk in near:
            h = float(np.hypot(pxk - x, pyk - y))
            if h < dist:
                i, t, px, py, dist = k, tk, pxk, pyk, h
        _ax, _ay, dxi, dyi, len2 = self._seg_rows[i]
        direction = math.atan2(dyi, dxi)
        side = math.copysign(1.0, dxi * (y - py) - dyi * (x - px))
        return self._route_s_list[i] + t * math.sqrt(len2), side * dist, direction

    def _route_progress_arrays(self, x: float, y: float) -> tuple[float, float, float]:
        """`_route_progress` on a long route, over whole columns."""
        # Per segment [a, a + d]: the projection parameter t, the projection and its distance;
        # the same float64 operations in the same order as on [N, 2] arrays, column by column.
        ax, ay, dx, dy, seg_len2 = self._seg_ax, self._seg_ay, self._seg_dx, self._seg_dy, self._seg_len2
        t = np.minimum(np.maximum(((x - ax) * dx + (y - ay) * dy) / seg_len2, 0.0), 1.0)
        px, py = ax + dx * t, ay + dy * t
        dist = np.hypot(px - x, py - y)
        i = int(np.argmin(dist))
        dxi, dyi = float(dx[i]), float(dy[i])
        direction = math.atan2(dyi, dxi)
        side = math.copysign(1.0, dxi * (y - float(py[i])) - dyi * (x - float(px[i])))
        return float(self.route_s[i] + t[i] * math.sqrt(seg_len2[i])), side * float(dist[i]), direction

    def _margins_at(self, s: float) -> tuple[float, float]:
        i = min(max(int(np.searchsorted(self.route_s, s)), 0), len(self.route_s) - 1)
        return float(self.route_margins[i, 0]), float(self.route_margins[i, 1])

    def _limit_at(self, s: float) -> float:
        """The speed limit (m/s) of the route's lane at arc length s."""
        i = min(max(int(np.searchsorted(self.route_s, s)), 0), len(self.route_s) - 1)
        return float(self.route_limits[i])

    def _route_point(self, s: float) -> tuple[float, float]:
        s = min(max(s, 0.0), self._route_end)
        if self._seg_rows is None:
            return float(np.interp(s, self.route_s, self._route_x)), float(np.interp(s, self.route_s, self._route_y))
        # np.interp's own arithmetic for one point (numpy/_core/src/multiarray/compiled_base.c):
        # xp[j] <= s < xp[j+1], fp[j] exactly at a knot and at the end, else
        # slope * (s - xp[j]) + fp[j]; in plain floats, as for _route_progress.
        xs, rx, ry = self._route_s_list, self._route_x_list, self._route_y_list
        j = bisect.bisect_right(xs, s) - 1
        if j >= len(xs) - 1:
            return rx[-1], ry[-1]
        if j < 0:
            return rx[0], ry[0]
        x0 = xs[j]
        if x0 == s:
            return rx[j], ry[j]
        h = xs[j + 1] - x0
        return (rx[j + 1] - rx[j]) / h * (s - x0) + rx[j], (ry[j + 1] - ry[j]) / h * (s - x0) + ry[j]

    def _bicycle(
        self, state: tuple[float, float, float, float], action: tuple[float, float], dt: float
    ) -> tuple[float, float, float, float, float]:
        """One integration step: pure pursuit of a point beside the route, heading rate-limited."""
        x, y, heading, speed = state
        a = throttle_accel(action[0], self.cfg.max_accel_mps2, self.cfg.max_decel_mps2)
        s, _lat, direction = self._route_progress(x, y)
        target = self._route_point(s + max(8.0, 1.5 * speed))
        off = action[1] * self.cfg.max_lateral_offset_m
        tx, ty = target[0] - math.sin(direction) * off, target[1] + math.cos(direction) * off
        desired = math.atan2(ty - y, tx - x)
        err = (desired - heading + math.pi) % (2 * math.pi) - math.pi
        heading += max(-self.cfg.max_yaw_rate * dt, min(self.cfg.max_yaw_rate * dt, err))
        speed = min(max(speed + a * dt, 0.0), self.cfg.max_speed_mps)
        return x + speed * math.cos(heading) * dt, y + speed * math.sin(heading) * dt, heading, speed, a

    def _planned(self, action: tuple[float, float]) -> dict[str, Any]:
        """The current action held over the horizon (SUMO's driver: its current velocity held),
        as the request's candidate (a Candidate's fields)."""
        if self.cfg.control == "sumo":
            action = (0.0, 0.0)
        state = (self.x, self.y, self.heading, self.speed)
        t0 = self._history[-1].time_s
        out = []
        dt = self.cfg.sumo_step_s
        for i in range(1, round(self.cfg.plan_horizon_s / dt) + 1):
            x, y, h, v, _a = self._bicycle(state, action, dt)
            state = (x, y, h, v)
            out.append({"t_s": t0 + i * dt, "x": x, "y": y, "vx": v * math.cos(h), "vy": v * math.sin(h), "heading": h})
        return {"id": "plan", "states": out}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        assert self.session is not None, "call reset() first"
        clipped = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        act = (float(clipped[0]), float(clipped[1]))
        w = self.cfg.weights
        for hook in self.traffic_hooks:
            hook.on_decision(self)
        # The reward's requests read the scene before this step's motion: send them now and let
        # the server compute while SUMO steps (same requests, same answers, collected after).
        pending = self._send_risk(self._planned(act))
        # Out now: a broker's client (sim_client.batched_vec_env) sends them together with the
        # other environments', in time for the server to answer while SUMO steps.
        self.client.flush()
        collided = off_road = arrived = removed = False
        n_sub = round(self.cfg.decision_dt_s / self.cfg.sumo_step_s)
        for _ in range(n_sub):
            if self.cfg.control == "agent":
                self.x, self.y, self.heading, self.speed, self.accel = self._bicycle(
                    (self.x, self.y, self.heading, self.speed), act, self.cfg.sumo_step_s
                )
                fx = self.x + 0.5 * self.cfg.av_length_m * math.cos(self.heading)
                fy = self.y + 0.5 * self.cfg.av_length_m * math.sin(self.heading)
                libsumo.vehicle.moveToXY(AV_ID, "", -1, fx, fy, 90.0 - math.degrees(self.heading), keepRoute=2)
                libsumo.vehicle.setSpeed(AV_ID, self.speed)
            for hook in self.traffic_hooks:
                hook.before_substep(self)
            n_before = len(self.session.collisions)
            st = self.advance()
            if self.session.departed and self.cfg.sumo_states == "around_av":
                st = self._watch_departures(st)
            self._history.append(st)
            for hook in self.traffic_hooks:
                hook.after_substep(self, st)
            if self.cfg.control == "sumo" and AV_ID in st.ids:
                i = st.ids.index(AV_ID)
                self.x, self.y = float(st.xy[i, 0]), float(st.xy[i, 1])
                self.heading, self.speed, self.accel = float(st.heading[i]), float(st.speed[i]), float(st.accel[i])
            if AV_ID in st.ids:
                self.odometer_m += self.speed * self.cfg.sumo_step_s
            if any(AV_ID in (c.collider, c.victim) for c in self.session.collisions[n_before:]):
                collided = True
            if AV_ID not in st.ids:
                # SUMO took it out: at its route's end (arrived), else a teleport out of a jam; a
                # collision was already read from SUMO's own list above.
                arrived = AV_ID in libsumo.simulation.getArrivedIDList()
                removed = not arrived
                break
            if footprint_overlaps(st, shrink=OVERLAP_SHRINK_M, of=AV_ID):
                collided = True
            s, lat, _ = self._route_progress(self.x, self.y)
            right, left = self._margins_at(s)
            # SUMO keeps its own driver on its lanes: the geometric rule can only be wrong there.
            off_road = self.cfg.control == "agent" and leaves_road(
                lat, right, left, self.x, self.y, self.route_junctions, self.cfg.off_road_m
            )
            arrived = bool(s >= self.route_s[-1] - 3.0)
            if collided or off_road or arrived:
                break
        risk, conflict, risks = self._collect_risk(*pending)
        for m, v in risks.items():
            self.risk_totals[m] = self.risk_totals.get(m, 0.0) + v
        self.steps += 1
        elapsed = self.session.time - self.t_start
        if arrived:
            s_now = self._route_end  # SUMO removes its driver at the route's end: the rest is driven
        elif AV_ID in self._history[-1].ids:
            s_now = self._route_progress(self.x, self.y)[0]
        else:
            s_now = self.s_best
        progress_m = max(s_now - self.s_best, 0.0)
        paid_m = progress_m
        if w.speed_cap is not None:
            paid_m = min(progress_m, w.speed_cap * self._limit_at(self.s_best) * self.cfg.decision_dt_s)
        self.s_best += progress_m
        self.conflicts += int(conflict)
        terminated = collided or off_road or arrived or removed
        truncated = not terminated and elapsed >= self.time_limit_s
        remaining_m = self._route_end - self.s_best
        terms = {
            "progress": w.progress * paid_m,
            "time": -w.alpha * self.cfg.decision_dt_s,
            "conflict": -w.delta * float(conflict),
            "risk": -w.gamma * risk,
            "collision": -w.collision if collided or off_road else 0.0,
            # Every ending short of the destination pays for the route left: at the time limit so
            # that waiting out the clock costs the route, at a crash so that crashing cannot dodge it.
            "route_left": -w.progress * remaining_m if (terminated or truncated) and not arrived else 0.0,
        }
        reward = 0.0
        for name in REWARD_TERMS:
            reward += terms[name]
            self.terms_total[name] += terms[name]
        self.episode_return += reward
        info: dict[str, Any] = {
            "risk": risk,
            "conflict": bool(conflict),
            "collision": collided,
            "off_road": off_road,
            "arrived": arrived,
            "removed": removed,
            "time_s": elapsed,
            "progress_m": progress_m,
            "reward_terms": terms,
            "risks": risks,
        }
        if terminated or truncated:
            driven = self.s_best - self.s_start
            info["pora_episode"] = {
                "return": self.episode_return,
                "conflicts": self.conflicts,
                "steps": self.steps,
                "collision": collided or off_road,
                "arrived": arrived,
                "end": episode_end(arrived, collided, off_road, removed),
                "time_s": elapsed,
                "time_limit_s": self.time_limit_s,
                "expected_travel_time_s": self.expected_s,
                "route_m": self.route_m,
                "route_completion": min(max(driven / self.route_m, 0.0), 1.0),
                "mean_speed_mps": self.odometer_m / elapsed if elapsed > 0 else 0.0,
                "terms": dict(self.terms_total),
                "risk_totals": dict(self.risk_totals),  # per metric computed: the sum of its risk over the steps
            }
        obs = self._observe() if AV_ID in self._history[-1].ids else np.zeros(self._obs_dim, np.float32)
        return obs, float(reward), terminated, truncated, info

    # ------------------------------------------------------------------ server

    def scene(self) -> Scene:
        """The AV's scene: every vehicle within radius over the last history_s, and the map around."""
        return Scene.model_validate_json(self._scene_json())

    def _scene_json(self) -> bytes:
        """The scene as the requests carry it, built once per state: JSON straight from the step
        arrays (the server validates it), the map's JSON cached by the elements it crops."""
        hist = self._history
        last = hist[-1]
        key = (last, hist[0], len(hist), self.x, self.y)
        if self._scene_cache is not None and self._scene_cache[0] == key:
            return self._scene_cache[1]
        cx, cy = self.x, self.y
        dist = np.hypot(last.xy[:, 0] - cx, last.xy[:, 1] - cy)
        near = {vid for vid, d in zip(last.ids, dist.tolist(), strict=True) if vid == AV_ID or d <= self.cfg.radius_m}
        tracks: dict[str, list[str]] = {}
        heads = self._heads
        live: dict[int, tuple[StepStates, dict[str, str]]] = {}
        for st in hist:
            # A state's track entries are written once and reused by the next scenes that hold it
            # (a 2 s history at 10 Hz spans four decision steps); repr is the float text json writes.
            entry = self._state_json.get(id(st))
            if entry is None or entry[0] is not st:
                entry = (st, {})
            live[id(st)] = entry
            written = entry[1]
            ids = st.ids
            idx = [i for i, vid in enumerate(ids) if vid in near]
            new = [i for i in idx if ids[i] not in written]
            if new:
                t = round(st.time_s, 3)
                vel = st.velocity[new].tolist()
                xy = st.xy[new].tolist()
                heading = st.heading[new].tolist()
                for k, i in enumerate(new):
                    written[ids[i]] = (
                        f'{{"t_s":{t!r},"x":{xy[k][0]!r},"y":{xy[k][1]!r},"heading":{heading[k]!r},'
                        f'"vx":{vel[k][0]!r},"vy":{vel[k][1]!r}}}'
                    )
            for i in idx:
                vid = ids[i]
                tr = tracks.get(vid)
                if tr is None:
                    tracks[vid] = tr = []
                    if vid not in heads:
                        # A vehicle's id, type and footprint are SUMO's static ones (SumoSession
                        # reads them at departure): written once an episode, not once a scene.
                        heads[vid] = (
                            f'{{"id":{json.dumps(vid)},"type":{json.dumps(st.types[i])},'
                            f'"length_m":{float(st.length[i])!r},"width_m":{float(st.width[i])!r},"track":['
                        )
                tr.append(written[vid])
        self._state_json = live
        parts = ",".join(f"{heads[vid]}{','.join(tr)}]}}" for vid, tr in tracks.items())
        r = self.cfg.radius_m
        bbox = np.array([cx - r, cy - r, cx + r, cy + r])
        scene_id = json.dumps(f"{self.cfg.scenario_dir.name}@{last.time_s:.1f}")
        body = (
            f'{{"scene_id":{scene_id},"ego_id":{json.dumps(AV_ID)},"participants":[{parts}],'
            f'"map":{self.netmap.spec_map_json(bbox)}}}'
        ).encode()
        self._scene_cache = (key, body)
        return body

    def _risk_metrics(self) -> list[Metric]:
        """The metrics whose risk each step computes: the reward's and those only logged."""
        out: list[Metric] = [self.cfg.metric] if self.cfg.metric is not None else []
        return out + [m for m in self.cfg.log_risks if m not in out]

    def _send_risk(self, plan: dict[str, Any]) -> tuple[Pending[SurrogatesResponse], Pending[PoraResponse] | None]:
        """Send the reward's requests for the planned trajectory: /surrogates (TTC-2 for the
        conflict, and the metrics that are surrogates) and, for PORA, /pora."""
        sc = self._scene_json()
        cand = json.dumps(plan, separators=(",", ":"), allow_nan=False).encode()
        wanted = self._risk_metrics()
        metrics: list[SurrogateMetric] = ["ttc2"]
        for m in ("ttc1", "density"):
            if m in wanted:
                metrics.append(m)
        sur_body = b'{"scene":' + sc + b',"candidates":[' + cand + b'],"metrics":' + json.dumps(metrics).encode() + b"}"
        sur = self.client.start_json("/surrogates", sur_body, SurrogatesResponse)
        pora = None
        if "pora" in wanted:
            pora = self.client.start_json("/pora", b'{"scene":' + sc + b',"candidates":[' + cand + b"]}", PoraResponse)
        return sur, pora

    def _collect_risk(
        self, sur_call: Pending[SurrogatesResponse], pora_call: Pending[PoraResponse] | None
    ) -> tuple[float, bool, dict[str, float]]:
        """(the reward's risk, the conflict, every computed metric's risk by name)."""
        res = sur_call.result().results[0]
        pora = pora_call.result() if pora_call is not None else None
        ttc2 = res.ttc2
        conflict = ttc2 is not None and ttc2.ttc_s is not None and ttc2.ttc_s < self.cfg.weights.conflict_ttc_s
        risks: dict[str, float] = {}
        for m in self._risk_metrics():
            if m == "pora":
                assert pora is not None
                risks[m] = float(pora.results[0].score)
            elif m == "density":
                risks[m] = float(res.density.value) if res.density else 0.0
            else:
                val = getattr(res, m)
                risks[m] = float(val.risk) if val else 0.0
        risk = risks[self.cfg.metric] if self.cfg.metric is not None else 0.0
        return risk, bool(conflict), risks

    def _own_state(self) -> np.ndarray:
        progress = self._route_progress(self.x, self.y)
        lead = None
        if self.cfg.observation.endswith("+lead"):
            gap, closing = route_leader(
                self._history[-1],
                AV_ID,
                self.x,
                self.y,
                self.heading,
                self.speed,
                progress[0],
                self.cfg.av_length_m,
                self._route_progress,
            )
            lead = (self._limit_at(progress[0]), gap, closing)
        return own_state(
            self.speed,
            self.accel,
            self.heading,
            self.x,
            self.y,
            progress,
            self._route_end,
            (self._history[-1].time_s - self.t_start) / self.time_limit_s,
            self._route_point if "+route" in self.cfg.observation else None,
            lead,
        )

    def _observe(self) -> np.ndarray:
        if self.cfg.observation.startswith("latent"):
            enc = self.client.post_json("/encode", b'{"scene":' + self._scene_json() + b"}", EncodeResponse)
            z = np.asarray(enc.latent, dtype=np.float32)
        else:
            z = self._neighbour_features()
        return np.concatenate([z, self._own_state()]).astype(np.float32)

    def _neighbour_features(self) -> np.ndarray:
        return neighbour_features(self._history[-1], AV_ID, self.x, self.y, self.heading, self.speed, self.cfg.radius_m)
