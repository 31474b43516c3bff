"""One planner episode in SUMO: decide at 10 Hz through the server, follow the plan, count.

The AV enters a scenario exactly as in the RL environment (`PoraDrivingEnv.reset`: a warm-up,
a seeded route, the same scene the server sees) and is then moved the way that environment moves
it (`moveToXY` each 0.1 s SUMO step, free placement, every other vehicle SUMO's). At every
decision the planner builds the lattice from the state of the plan it is following (so consecutive
plans join without a jump), sends it to the server, and takes the cheapest candidate. The server
has one cycle (`decision_dt_s`, 100 ms) of wall-clock time; if no answer comes by then, the AV
keeps following its previous plan and the cycle counts as a miss. The first decision of an
episode is not timed (the server meets the episode's scene for the first time).

Measured the same way for every driver, SUMO's own included: TTC-2 of the plan the AV follows,
after each decision, from the server (a conflict starts when it falls below 2 s and lasts while
it stays there: conflicts are counted as events, not as cycles, so the count does not depend on
the decision rate); SUMO's device.ssm on the AV as the cross-check; SUMO's collision list
cross-checked by footprint overlap; route completion; mean speed.
"""

from __future__ import annotations

import contextlib
import json
import math
import tempfile
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import libsumo
import numpy as np

from sim_client.env import AV_ID, OVERLAP_SHRINK_M, EnvConfig, PoraDrivingEnv
from sim_client.planner.collision import NO_COLLISION, CollisionFacts, describe, first_collision
from sim_client.planner.cost import CostWeights, off_road, total_cost
from sim_client.planner.lattice import FrenetState, Lattice, LatticeConfig, build_lattice, reference_line, to_frenet
from sim_client.planner.transport import PlannerTransport, scene_bytes
from sim_client.runner import Collision, footprint_overlaps
from sim_client.stress import StressSpec

__all__ = ["DRIVERS", "Decision", "EpisodeResult", "EpisodeRun", "PlannerConfig", "as_driver", "run_episode"]

Driver = Literal["pora", "ttc1", "ttc2", "density", "sumo"]
DRIVERS: tuple[Driver, ...] = ("pora", "ttc1", "ttc2", "density", "sumo")


def as_driver(name: str) -> Driver:
    """A driver's name checked against DRIVERS (ValueError naming it otherwise)."""
    for d in DRIVERS:
        if d == name:
            return d
    raise ValueError(f"unknown driver {name!r}: one of {', '.join(DRIVERS)}")


FIRST_DECISION_S = 30.0  # s: the untimed first decision's limit


@dataclass(frozen=True)
class PlannerConfig:
    """One episode; units per field."""

    scenario_dir: Path  # one folder of `pora sim scenarios`
    level: str = "free"  # demand level: low | free | congested
    driver: Driver = "pora"  # the metric the planner's risk term uses, or "sumo" (SUMO's own driver)
    grpc_target: str = "127.0.0.1:50051"  # the server's gRPC address; several with commas (calls spread)
    api_key: str | None = None
    seed: int = 0  # the episode's seed (traffic, route): the same for every driver
    decision_dt_s: float = 0.1  # s between decisions (10 Hz); a multiple of the SUMO step
    cycle_budget_s: float | None = None  # s the server has per decision (default decision_dt_s)
    # "wall": a decision not answered within the budget is a miss (the previous plan is kept);
    # "lockstep": the simulation waits for every answer and a late one counts as an overrun, so
    # an episode depends on its seed only (not on the machine's load) and repeats exactly.
    timing: Literal["wall", "lockstep"] = "wall"
    sumo_step_s: float = 0.1  # s per SUMO step
    warmup_s: float = 60.0  # s of traffic before the AV enters
    max_episode_s: float = 40.0  # s from the AV's entry to the time limit
    conflict_ttc_s: float = 2.0  # s: TTC-2 below this is a conflict
    ttc_horizon_s: float = 5.0  # s: the surrogates' horizon (risk = 1 - min(TTC, T_h) / T_h)
    av_length_m: float = 4.6
    av_width_m: float = 1.9
    lattice: LatticeConfig = field(default_factory=LatticeConfig)
    weights: CostWeights = field(default_factory=CostWeights)
    ssm: bool = True  # SUMO's device.ssm on the AV, the conflicts' cross-check
    keep_decisions: bool = False  # keep every decision's lattice and scene (for the picture)
    # PORA's Cox coefficient sent with every request; None: the served model's calibrated default.
    # The closed-loop beta calibration (`pora study beta-loop`) varies it.
    pora_beta: float | None = None
    # The served predictor PORA's and density's heatmaps come from, by name (GET /models lists them:
    # learned, kinematic, fitted-prior, ...); None: the server's default.
    predictor: str | None = None
    # A stress family acted out in the episode's traffic (sim_client.stress; one family), None: the
    # plain demand. Its draws come from the episode's seed, so every driver meets the same events.
    stress: StressSpec | None = None

    @property
    def family(self) -> str:
        """The stress family's name, "none" for the plain demand."""
        return self.stress.families[0] if self.stress is not None else "none"

    def __post_init__(self) -> None:
        if self.stress is not None and len(self.stress.families) != 1:
            raise ValueError(f"stress: one family per episode; got {', '.join(self.stress.families)}")


@dataclass(frozen=True)
class Decision:
    """One decision kept for the picture."""

    time_s: float
    ids: list[str]
    states: np.ndarray  # [C, T, 6]
    risk: np.ndarray | None  # [C], None on a miss
    cost: np.ndarray | None  # [C]
    chosen: int | None  # index into ids, None on a miss
    scene_json: bytes


@dataclass(frozen=True)
class EpisodeResult:
    """One row of episodes.csv."""

    metric: str  # the driver: pora | ttc1 | ttc2 | density | sumo
    scenario: str
    kind: str  # urban | highway (scenario.json)
    level: str
    family: str  # stress family (sim_client.stress), "none" for the plain demand
    seed: int
    w_risk: float
    collisions: int  # 0 or 1: the episode ends at the first
    # Who hit whom (sim_client.planner.collision; "" and nan without a collision):
    collision_party: str  # the other participant's SPEC type
    collision_side: str  # front | rear | left | right: where it was in the AV's frame
    collision_av_role: str  # collider | victim (SUMO's report) | overlap (footprints only)
    collision_av_speed_mps: float
    collision_other_speed_mps: float
    off_road: bool
    conflicts: int  # TTC-2 < conflict_ttc_s events on the followed plan
    conflict_s: float  # s spent in conflict
    ssm_conflicts: int  # SUMO device.ssm conflicts of the AV with min TTC below the threshold
    route_completion: float  # share of the route (from the entry point) driven
    mean_speed_mps: float
    arrived: bool
    time_s: float  # s driven
    decisions: int
    decision_misses: int  # wall timing: cycles without an answer in time
    decision_overruns: int  # decisions that took longer than the budget (answered or not)
    decision_ms_p50: float
    decision_ms_p99: float
    stream_dropped: int  # frames the server skipped as stale (PORA)


@dataclass(frozen=True)
class EpisodeRun:
    """An episode's row, its kept decisions, and the AV's path as SUMO reported it after each
    step: [N, 4] (t, x, y, speed), the footprint centre."""

    result: EpisodeResult
    decisions: list[Decision]
    trace: np.ndarray


def _ssm_args(path: Path, threshold_s: float) -> tuple[str, ...]:
    return (
        "--device.ssm.explicit",
        AV_ID,
        "--device.ssm.measures",
        "TTC",
        "--device.ssm.thresholds",
        str(threshold_s),
        "--device.ssm.file",
        str(path),
    )


def ssm_conflicts(path: Path, threshold_s: float) -> int:
    """Conflicts in a device.ssm file whose minimum TTC is below the threshold."""
    if not path.exists() or path.stat().st_size == 0:
        return 0
    n = 0
    for conflict in ET.parse(path).getroot().iter("conflict"):
        m = conflict.find("minTTC")
        if m is None:
            continue
        with contextlib.suppress(ValueError):
            if float(m.get("value", "NA")) < threshold_s:
                n += 1
    return n


def _percentile(x: list[float], q: float) -> float:
    return float(np.percentile(x, q)) if x else float("nan")


class _Episode:
    """The state of one episode (one SUMO session in this process)."""

    def __init__(self, cfg: PlannerConfig, tmp: Path):
        self.cfg = cfg
        self.kind = json.loads((cfg.scenario_dir / "scenario.json").read_text()).get("kind", "urban")
        self.ssm_file = tmp / "ssm.xml"
        env_cfg = EnvConfig(
            scenario_dir=cfg.scenario_dir,
            level=cfg.level,
            # The planner talks to the server over gRPC (transport); the environment's REST
            # client is never called with metric=None and the state observation.
            server_url="http://127.0.0.1:9",
            metric=None,
            control="sumo" if cfg.driver == "sumo" else "agent",
            observation="state",
            sumo_step_s=cfg.sumo_step_s,
            warmup_s=cfg.warmup_s,
            max_episode_s=cfg.max_episode_s,
            av_length_m=cfg.av_length_m,
            av_width_m=cfg.av_width_m,
            sumo_args=_ssm_args(self.ssm_file, cfg.conflict_ttc_s) if cfg.ssm else (),
            stress=cfg.stress,
        )
        self.env = PoraDrivingEnv(env_cfg)
        self.transport = PlannerTransport(cfg.grpc_target, cfg.api_key, cfg.ttc_horizon_s, cfg.predictor, cfg.seed)

    def close(self) -> None:
        self.transport.close()
        self.env.close()


def _speed_limit(previous: float) -> float:
    with contextlib.suppress(libsumo.TraCIException):
        lane = libsumo.vehicle.getLaneID(AV_ID)
        if lane:
            return float(libsumo.lane.getMaxSpeed(lane))
    return previous


def run_episode(cfg: PlannerConfig) -> EpisodeRun:
    """Drive one episode in this process (libsumo: one simulation at a time)."""
    with tempfile.TemporaryDirectory(prefix="pora-plan-") as tmp:
        ep = _Episode(cfg, Path(tmp))
        try:
            return _drive(ep)
        finally:
            ep.close()


def _drive(ep: _Episode) -> EpisodeRun:
    cfg, env = ep.cfg, ep.env
    env.reset(seed=cfg.seed)
    assert env.session is not None
    ref = reference_line(env.route, env.route_margins)
    s_start, _lat, _dir = env._route_progress(env.x, env.y)
    route_len = float(env.route_s[-1])
    t_start = env.session.time
    budget = cfg.cycle_budget_s if cfg.cycle_budget_s is not None else cfg.decision_dt_s
    n_sub = max(round(cfg.decision_dt_s / cfg.sumo_step_s), 1)
    w = cfg.weights
    metric = cfg.driver

    plan_states: np.ndarray | None = None  # [T, 6] the plan being followed
    plan_frenet: np.ndarray | None = None
    idx = 0  # the next state of the plan to follow
    speed_limit = 13.89
    decisions: list[Decision] = []
    dec_ms: list[float] = []
    misses = frame = conflicts = overruns = 0
    conflict_steps = 0
    in_conflict = collided = off = arrived = removed = False
    facts = NO_COLLISION
    trace: list[tuple[float, float, float, float]] = []

    while True:
        t0 = env._history[-1].time_s
        scene_json = env._scene_json()
        scene = scene_bytes(scene_json)
        if metric == "sumo":
            follow = np.array(
                [[s["t_s"], s["x"], s["y"], s["vx"], s["vy"], s["heading"]] for s in env._planned((0.0, 0.0))["states"]]
            )
        else:
            tic = time.perf_counter()
            speed_limit = _speed_limit(speed_limit)
            if plan_frenet is not None and idx > 0:
                f = plan_frenet[idx - 1]
                start = FrenetState(*(float(v) for v in f))
            else:
                s0, d0, err = to_frenet(ref, env.x, env.y, env.heading)
                start = FrenetState(s0, env.speed * math.cos(err), 0.0, d0, env.speed * math.sin(err), 0.0)
            lat = build_lattice(cfg.lattice, ref, start, t0, speed_limit, w.lane_width_m)
            timed = frame > 0 and cfg.timing == "wall"
            deadline = tic + (budget if timed else FIRST_DECISION_S)
            if metric == "pora":
                risk = ep.transport.pora(frame, scene, lat.ids, lat.states, deadline, cfg.pora_beta)
            else:
                fut = ep.transport.surrogates_start(
                    scene, lat.ids, lat.states, [metric], max(deadline - time.perf_counter(), 1e-3)
                )
                risk = ep.transport.surrogate_risk(fut, metric, max(deadline - time.perf_counter(), 0.0))
            frame += 1
            cost = chosen = None
            if risk is not None:
                cost = _cost(w, lat, risk, ref, cfg.av_width_m, start.s, cfg.lattice.horizon_s)
                chosen = int(np.argmin(cost))
                plan_states, plan_frenet, idx = lat.states[chosen], lat.frenet[chosen], 0
            else:
                misses += 1
                if plan_states is None or idx + n_sub > len(plan_states):
                    # Nothing left to follow: the lattice's emergency stop, which needs no server.
                    plan_states, plan_frenet, idx = lat.states[-1], lat.frenet[-1], 0
            if frame > 1:
                dec_ms.append((time.perf_counter() - tic) * 1e3)
                overruns += int(dec_ms[-1] > budget * 1e3)
            if cfg.keep_decisions:
                decisions.append(Decision(t0, lat.ids, lat.states, risk, cost, chosen, scene_json))
            assert plan_states is not None
            follow = plan_states[idx:]
        # The conflict measurement of the plan about to be followed, computed while SUMO steps.
        meas = None
        if len(follow) >= 2:
            meas = ep.transport.surrogates_start(scene, ["follow"], follow[None], ["ttc2"], 30.0)
        for _ in range(n_sub):
            if metric != "sumo":
                assert plan_states is not None
                _place(env, plan_states[idx], cfg.av_length_m)
                idx += 1
            hit, off, arrived, removed = _sumo_step(env)
            collided = hit is not None
            facts = hit or facts
            last = env._history[-1]
            if AV_ID in last.ids:
                i = last.ids.index(AV_ID)
                trace.append((last.time_s, float(last.xy[i, 0]), float(last.xy[i, 1]), float(last.speed[i])))
            if collided or off or arrived or removed:
                break
        if meas is not None:
            ttc = PlannerTransport.ttc_s(meas)
            now = ttc < cfg.conflict_ttc_s
            conflicts += int(now and not in_conflict)
            conflict_steps += int(now)
            in_conflict = now
        elapsed = env.session.time - t_start
        if collided or off or arrived or removed or elapsed >= cfg.max_episode_s - 1e-9:
            break

    s_end = env._route_progress(env.x, env.y)[0] if not arrived else route_len
    driven = max(s_end - s_start, 0.0)
    env._close_session()  # SUMO writes the ssm file on close
    return EpisodeRun(
        EpisodeResult(
            metric=metric,
            scenario=cfg.scenario_dir.name,
            kind=ep.kind,
            level=cfg.level,
            family=cfg.family,
            seed=cfg.seed,
            w_risk=w.w_risk,
            collisions=int(collided),
            collision_party=facts.party,
            collision_side=facts.side,
            collision_av_role=facts.av_role,
            collision_av_speed_mps=facts.av_speed_mps,
            collision_other_speed_mps=facts.other_speed_mps,
            off_road=off,
            conflicts=conflicts,
            conflict_s=conflict_steps * cfg.decision_dt_s,
            ssm_conflicts=ssm_conflicts(ep.ssm_file, cfg.conflict_ttc_s) if cfg.ssm else 0,
            route_completion=min(driven / max(route_len - s_start, 1e-6), 1.0),
            mean_speed_mps=driven / max(elapsed, 1e-6),
            arrived=arrived,
            time_s=elapsed,
            decisions=frame,
            decision_misses=misses,
            decision_overruns=overruns,
            decision_ms_p50=_percentile(dec_ms, 50),
            decision_ms_p99=_percentile(dec_ms, 99),
            stream_dropped=ep.transport.dropped,
        ),
        decisions,
        np.array(trace, dtype=np.float64).reshape(-1, 4),
    )


def _cost(
    w: CostWeights, lat: Lattice, risk: np.ndarray, ref: Any, av_width_m: float, s0: float, horizon_s: float
) -> np.ndarray:
    """The lattice's costs: progress against driving the horizon at v_ref, off-road from the line's margins."""
    s, d = lat.frenet[..., 0], lat.frenet[..., 3]
    right, left = ref.margins(s)
    road = ~off_road(d, right, left, av_width_m, w.road_tolerance_m)
    progress = s[:, -1] - s0
    return total_cost(w, risk, progress, lat.v_ref * horizon_s, lat.jerk, lat.lat_accel, d[:, -1], lat.feasible, road)


def _place(env: PoraDrivingEnv, state: np.ndarray, av_length_m: float) -> None:
    """Put the AV at a plan state (SUMO places by the front bumper; the plan holds the centre)."""
    _t, x, y, vx, vy, h = (float(v) for v in state)
    env.x, env.y, env.heading, env.speed = x, y, h, math.hypot(vx, vy)
    fx, fy = x + 0.5 * av_length_m * math.cos(h), y + 0.5 * av_length_m * math.sin(h)
    libsumo.vehicle.moveToXY(AV_ID, "", -1, fx, fy, 90.0 - math.degrees(h), keepRoute=2)
    libsumo.vehicle.setSpeed(AV_ID, env.speed)


def _sumo_step(env: PoraDrivingEnv) -> tuple[CollisionFacts | None, bool, bool, bool]:
    """One SUMO step with the RL environment's end checks: (the AV's collision or None, off road,
    arrived, removed)."""
    session = env.session
    assert session is not None
    n_before = len(session.collisions)
    st = env.advance()
    if session.departed and env.cfg.sumo_states == "around_av":
        st = env._watch_departures(st)
    env._history.append(st)
    if env.cfg.control == "sumo" and AV_ID in st.ids:
        i = st.ids.index(AV_ID)
        env.x, env.y = float(st.xy[i, 0]), float(st.xy[i, 1])
        env.heading, env.speed = float(st.heading[i]), float(st.speed[i])
    reported = session.collisions[n_before:]
    if AV_ID not in st.ids:
        arrived = AV_ID in libsumo.simulation.getArrivedIDList()
        return _collision(env, reported, []), False, arrived, not arrived
    hit = _collision(env, reported, footprint_overlaps(st, shrink=OVERLAP_SHRINK_M, of=AV_ID))
    s, lat, _ = env._route_progress(env.x, env.y)
    right, left = env._margins_at(s)
    off = lat < -(right + env.cfg.off_road_m) or lat > left + env.cfg.off_road_m
    arrived = s >= env.route_s[-1] - 3.0
    return hit, off, arrived, False


def _collision(
    env: PoraDrivingEnv, reported: list[Collision], overlaps: list[tuple[str, str]]
) -> CollisionFacts | None:
    """The AV's collision in this step, described at the last states that hold the AV."""
    first = first_collision(AV_ID, reported, overlaps)
    if first is None:
        return None
    states = next((h for h in reversed(env._history) if AV_ID in h.ids), None)
    if states is None:
        return CollisionFacts("", "", first[1], math.nan, math.nan)
    return describe(states, AV_ID, *first)
