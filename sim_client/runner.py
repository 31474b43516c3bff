"""A libsumo session: start, step, close; collisions; device.ssm; save and load state.

Per step it yields every vehicle's state in the SPEC conventions: the position of the
footprint's CENTRE (SUMO reports the front bumper; we move back half a length along the
heading), the heading in radians counter-clockwise from +x (SUMO: degrees clockwise from
north), the velocity vector, the longitudinal acceleration, the SPEC participant type, length
and width. libsumo runs one simulation per process; run sessions one after another in a
process, or in parallel across processes.

By default every vehicle is subscribed (SUMO evaluates each subscription inside
`simulationStep`, about as costly as the step itself at 170 vehicles). A session made with
`states_of="watched"` subscribes none: its states are empty until `watch(vid, range)`, and from
then on hold only the vehicles within that range of `vid` (SUMO's context subscription), the
same values in the same order as the full subscription gives for them.

With `persons=True` the states also hold every person (SUMO persons walking on sidewalks,
crossings and walking areas) after the vehicles, as SPEC `pedestrian`s; off by default, so
that sessions that steer or score vehicles see what they always saw.
"""

from __future__ import annotations

import contextlib
import functools
import io
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

# libsumo prints a warning about pyarrow's version on import; it does not use pyarrow here.
with contextlib.redirect_stdout(io.StringIO()):
    import libsumo

from service.occupancy.rectangles import overlap
from sim_client.netgen import sumo_binary

__all__ = [
    "VCLASS_TYPES",
    "Collision",
    "SessionConfig",
    "StepStates",
    "SumoSession",
    "footprint_overlaps",
    "on_network",
    "sumo_angle_to_heading",
]

# SUMO vehicle class -> SPEC participant type.
VCLASS_TYPES: dict[str, str] = {
    "passenger": "vehicle",
    "private": "vehicle",
    "taxi": "vehicle",
    "evehicle": "vehicle",
    "emergency": "vehicle",
    "authority": "vehicle",
    "army": "vehicle",
    "vip": "vehicle",
    "delivery": "vehicle",
    "custom1": "vehicle",
    "custom2": "vehicle",
    "truck": "truck",
    "trailer": "truck",
    "bus": "bus",
    "coach": "bus",
    "tram": "bus",
    "motorcycle": "motorcyclist",
    "moped": "motorcyclist",
    "bicycle": "cyclist",
    "pedestrian": "pedestrian",
}


def _var_ids() -> tuple[int, ...]:
    import traci.constants as tc

    return (tc.VAR_POSITION, tc.VAR_ANGLE, tc.VAR_SPEED, tc.VAR_ACCELERATION, tc.VAR_LANE_ID, tc.VAR_LANEPOSITION)


def sumo_angle_to_heading(angle_deg: np.ndarray | float) -> np.ndarray:
    """SUMO angle (degrees clockwise from north) -> heading (radians CCW from +x), in [-pi, pi]."""
    h = np.radians(90.0 - np.asarray(angle_deg, dtype=np.float64))
    return np.arctan2(np.sin(h), np.cos(h))


@dataclass(frozen=True)
class StepStates:
    """Every vehicle in the network after one step, or with a watched session the vehicles
    around the watched one (arrays aligned with `ids`, which are sorted as SUMO sorts ids)."""

    time_s: float
    ids: list[str]
    xy: np.ndarray  # [N, 2] footprint centres
    heading: np.ndarray  # [N] rad CCW from +x
    speed: np.ndarray  # [N] m/s along the heading
    accel: np.ndarray  # [N] m/s^2
    length: np.ndarray  # [N]
    width: np.ndarray  # [N]
    types: list[str]  # SPEC participant types
    lane: list[str]  # SUMO lane id ("" when unknown)
    lane_pos: np.ndarray  # [N] distance of the front bumper along the lane

    @functools.cached_property
    def velocity(self) -> np.ndarray:
        # Cached: every scene built over the history reads each step's velocities again.
        return np.stack([self.speed * np.cos(self.heading), self.speed * np.sin(self.heading)], axis=-1)


# SUMO's invalid-position marker (-2^30 m): a subscribed vehicle or person that is at no place on the network
# (which SUMO situation reports it for whole seconds was not pinned down). Recorded as a state, it put 66
# samples of a 50,000-sample dataset at a billion metres (docs/model.md, "Non-finite samples").
_INVALID_POSITION = libsumo.constants.INVALID_DOUBLE_VALUE


def on_network(position: tuple[float, float]) -> bool:
    """Whether a subscribed position is a place (not SUMO's invalid-position marker); such a step is not a state."""
    return position[0] > _INVALID_POSITION / 2 and position[1] > _INVALID_POSITION / 2


@dataclass(frozen=True)
class Collision:
    time_s: float
    collider: str
    victim: str
    kind: str  # SUMO's collision type (collision, frontal, side, junction, ...)
    lane: str


@dataclass
class SessionConfig:
    net_file: Path
    route_files: Sequence[Path] = ()
    seed: int = 0
    step_length: float = 0.1
    begin: float = 0.0
    end: float | None = None
    collision_action: str = "warn"  # none | warn | teleport | remove
    check_junctions: bool = True
    ssm: bool = False  # equip every vehicle with device.ssm (TTC, DRAC, PET)
    ssm_output: Path | None = None
    load_state: Path | None = None
    extra_args: list[str] = field(default_factory=list)
    # "all": every vehicle's state each step; "watched": only those around the vehicle given to
    # SumoSession.watch (none before), which spares SUMO the evaluation of every vehicle's subscription.
    states_of: Literal["all", "watched"] = "all"
    # Report persons too (only with states_of="all"): what a dataset of vulnerable road users needs.
    persons: bool = False

    def command(self) -> list[str]:
        cmd = [
            sumo_binary("sumo"),
            "-n",
            str(self.net_file),
            "--step-length",
            str(self.step_length),
            "--seed",
            str(self.seed),
            "--begin",
            str(self.begin),
            "--no-step-log",
            "true",
            "--no-warnings",
            "true",
            "--collision.action",
            self.collision_action,
            "--collision.check-junctions",
            str(self.check_junctions).lower(),
            "--collision.mingap-factor",
            "0",
            "--max-depart-delay",
            "30",
            "--time-to-teleport",
            "120",
            "--default.action-step-length",
            str(self.step_length),
            "--save-state.precision",
            "6",
        ]
        if self.route_files:
            cmd += ["-r", ",".join(str(p) for p in self.route_files)]
        if self.end is not None:
            cmd += ["--end", str(self.end)]
        if self.ssm:
            cmd += [
                "--device.ssm.probability",
                "1",
                "--device.ssm.measures",
                "TTC DRAC PET",
                "--device.ssm.file",
                str(self.ssm_output or os.devnull),
            ]
        if self.load_state is not None:
            cmd += ["--load-state", str(self.load_state)]
        return cmd + list(self.extra_args)


class SumoSession:
    """One running simulation (libsumo: one per process). Use as a context manager."""

    def __init__(self, config: SessionConfig) -> None:
        self.config = config
        self._vars = _var_ids()
        # SUMO has no acceleration variable for persons; theirs is reported as 0.
        self._person_vars = tuple(v for v in self._vars if v != self._vars[3])
        self._static: dict[str, tuple[float, float, str]] = {}
        self._person_static: dict[str, tuple[float, float]] = {}
        self.collisions: list[Collision] = []
        self.departed: tuple[str, ...] = ()  # the vehicles the last step inserted
        self._watched: str | None = None
        self._open = False

    # -- lifecycle
    def start(self) -> SumoSession:
        if self._open:
            raise RuntimeError("session already started")
        libsumo.start(self.config.command())
        self._open = True
        for vid in libsumo.vehicle.getIDList():  # vehicles of a loaded state
            self._track(vid)
        self._track_persons(libsumo.person.getIDList())
        return self

    def close(self) -> None:
        if self._open:
            libsumo.close()
            self._open = False
            self._static.clear()
            self._person_static.clear()
            self._watched = None

    def __enter__(self) -> SumoSession:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- state
    @property
    def time(self) -> float:
        return float(libsumo.simulation.getTime())

    def save_state(self, path: Path) -> None:
        libsumo.simulation.saveState(str(path))

    def load_state(self, path: Path) -> None:
        """Load a saved state. SUMO drops the subscriptions then: the per-vehicle ones are made
        anew; a watched session reports nothing until watch() is called again."""
        libsumo.simulation.loadState(str(path))
        self._static.clear()
        self._person_static.clear()
        self._watched = None
        for vid in libsumo.vehicle.getIDList():
            self._track(vid)
        self._track_persons(libsumo.person.getIDList())

    def perturb_speed_factors(self, rng: np.random.Generator, sd: float, exclude: Sequence[str] = ()) -> int:
        """Multiply every vehicle's speed factor by a draw of N(1, sd) clipped to [1 - 3 sd, 1 + 3 sd].

        The drivers' desired speeds are unknown to an observer; redrawing them per Monte Carlo
        rollout expresses that. Returns the number of vehicles changed.
        """
        n = 0
        for vid in libsumo.vehicle.getIDList():
            if vid in exclude:
                continue
            f = float(np.clip(rng.normal(1.0, sd), 1.0 - 3 * sd, 1.0 + 3 * sd))
            libsumo.vehicle.setSpeedFactor(vid, libsumo.vehicle.getSpeedFactor(vid) * f)
            n += 1
        return n

    def expected_remaining(self) -> int:
        return int(libsumo.simulation.getMinExpectedNumber())

    def watch(self, vid: str, range_m: float) -> StepStates:
        """From now on the states hold only the vehicles whose front bumper is within `range_m`
        of `vid`'s (SUMO's context subscription; `vid` included, none once it has left).
        Returns the present states. A second call replaces the range from the next step on;
        the states it returns hold both ranges' vehicles (SUMO adds the new subscription's
        present results to the old one's), so a wider range is already in them. Only for a
        session made with states_of="watched"."""
        if self.config.states_of != "watched":
            raise RuntimeError('watch() needs a session with states_of="watched"')
        import traci.constants as tc

        if self._watched is not None and self._watched in libsumo.vehicle.getIDList():
            # A second context subscription would add to the first (results: the union).
            libsumo.vehicle.unsubscribeContext(self._watched, tc.CMD_GET_VEHICLE_VARIABLE, 0.0)
        libsumo.vehicle.subscribeContext(vid, tc.CMD_GET_VEHICLE_VARIABLE, range_m, self._vars)
        self._watched = vid
        return self.states()

    def states(self) -> StepStates:
        """The states now (what the last step returned, read again)."""
        return self._states(self.time)

    def _read(self, vid: str) -> dict[int, Any]:
        """One vehicle's subscribed variables, read one by one (what its subscription would hold)."""
        v = libsumo.vehicle
        getters = (v.getPosition, v.getAngle, v.getSpeed, v.getAcceleration, v.getLaneID, v.getLanePosition)
        return {var: get(vid) for var, get in zip(self._vars, getters, strict=True)}

    def _track(self, vid: str) -> None:
        if self.config.states_of == "all":
            libsumo.vehicle.subscribe(vid, self._vars)
        vclass = libsumo.vehicle.getVehicleClass(vid)
        self._static[vid] = (
            libsumo.vehicle.getLength(vid),
            libsumo.vehicle.getWidth(vid),
            VCLASS_TYPES.get(vclass, "unknown"),
        )

    def _track_persons(self, pids: Sequence[str]) -> None:
        if not (self.config.persons and self.config.states_of == "all"):
            return
        for pid in pids:
            libsumo.person.subscribe(pid, self._person_vars)
            self._person_static[pid] = (libsumo.person.getLength(pid), libsumo.person.getWidth(pid))

    # -- stepping
    def step(self) -> StepStates:
        """Advance one step; returns the states after it and records SUMO's collisions."""
        libsumo.simulationStep()
        self.departed = libsumo.simulation.getDepartedIDList()
        for vid in self.departed:
            self._track(vid)
        for vid in libsumo.simulation.getArrivedIDList():
            self._static.pop(vid, None)
        if self.config.persons:
            self._track_persons(libsumo.simulation.getDepartedPersonIDList())
            for pid in libsumo.simulation.getArrivedPersonIDList():
                self._person_static.pop(pid, None)
        t = self.time
        if libsumo.simulation.getCollidingVehiclesNumber():
            for c in libsumo.simulation.getCollisions():
                self.collisions.append(Collision(t, c.collider, c.victim, c.type, c.lane))
        return self._states(t)

    def run(self, steps: int) -> Iterator[StepStates]:
        for _ in range(steps):
            yield self.step()

    def _states(self, t: float) -> StepStates:
        if self.config.states_of == "all":
            res = libsumo.vehicle.getAllSubscriptionResults()
        elif self._watched is not None:
            # Empty once the watched vehicle has left (SUMO drops its context subscription then).
            res = libsumo.vehicle.getContextSubscriptionResults(self._watched)
            w = self._watched
            if w not in res and w in self._static and w in libsumo.vehicle.getIDList():
                # SUMO leaves the watched vehicle out of its own context results while it is on no
                # lane (moveToXY with keepRoute=2 placed it where no lane is: a corner cut through a
                # junction, the road's end), although it is still driving and its neighbours are
                # still reported; read it directly, or it would look as if it had left.
                res = dict(sorted({**res, w: self._read(w)}.items()))
        else:
            res = {}
        vp, va, vs, vacc, vl, vlp = self._vars
        static = self._static
        ids = [v for v in res if v in static and on_network(res[v][vp])]
        rows = [res[v] for v in ids]
        meta = [static[v] for v in ids]
        # Whole columns at once: one array per variable instead of an element store per vehicle
        # and variable (the same float64 values either way).
        front = np.array([r[vp] for r in rows], dtype=np.float64).reshape(len(ids), 2)
        angle = np.array([r[va] for r in rows], dtype=np.float64)
        speed = np.array([r[vs] for r in rows], dtype=np.float64)
        accel = np.array([r[vacc] for r in rows], dtype=np.float64)
        lane_pos = np.array([r[vlp] for r in rows], dtype=np.float64)
        lanes = [r[vl] for r in rows]
        length = np.array([m[0] for m in meta], dtype=np.float64)
        width = np.array([m[1] for m in meta], dtype=np.float64)
        types = [m[2] for m in meta]
        heading = sumo_angle_to_heading(angle)
        centre = front - 0.5 * length[:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
        if self._person_static:
            return self._with_persons(
                StepStates(t, ids, centre, heading, speed, accel, length, width, types, lanes, lane_pos)
            )
        return StepStates(t, ids, centre, heading, speed, accel, length, width, types, lanes, lane_pos)

    def _with_persons(self, s: StepStates) -> StepStates:
        """The vehicles' states followed by the persons' (a person's position is its centre)."""
        res = libsumo.person.getAllSubscriptionResults()
        vp, va, vs, vl, vlp = self._person_vars
        pids = [p for p in res if p in self._person_static and on_network(res[p][vp])]
        rows = [res[p] for p in pids]
        xy = np.array([r[vp] for r in rows], dtype=np.float64).reshape(len(pids), 2)
        heading = sumo_angle_to_heading(np.array([r[va] for r in rows], dtype=np.float64))
        return StepStates(
            s.time_s,
            s.ids + pids,
            np.concatenate([s.xy, xy]),
            np.concatenate([s.heading, heading]),
            np.concatenate([s.speed, np.array([r[vs] for r in rows], dtype=np.float64)]),
            np.concatenate([s.accel, np.zeros(len(pids))]),
            np.concatenate([s.length, np.array([self._person_static[p][0] for p in pids], dtype=np.float64)]),
            np.concatenate([s.width, np.array([self._person_static[p][1] for p in pids], dtype=np.float64)]),
            s.types + ["pedestrian"] * len(pids),
            s.lane + [str(r[vl]) for r in rows],
            np.concatenate([s.lane_pos, np.array([r[vlp] for r in rows], dtype=np.float64)]),
        )


# ----------------------------------------------------------------------------- overlap cross-check


def footprint_overlaps(states: StepStates, shrink: float = 0.0, of: str | None = None) -> list[tuple[str, str]]:
    """Pairs of vehicles whose oriented footprints (each shrunk by `shrink` m per side) overlap;
    with `of`, only the pairs that vehicle is in (what a caller watching one vehicle needs, at
    O(N) instead of O(N^2))."""
    n = len(states.ids)
    if n < 2:
        return []
    reach = 0.5 * np.hypot(states.length, states.width)
    if of is None:
        d = np.linalg.norm(states.xy[:, None, :] - states.xy[None, :, :], axis=-1)
        near = np.argwhere(np.triu(d < reach[:, None] + reach[None, :], k=1)).tolist()
    else:
        if of not in states.ids:
            return []
        k = states.ids.index(of)
        # The same distances and sums as the all-pairs form (|a - b| = |b - a|, a + b = b + a).
        d_k = np.linalg.norm(states.xy - states.xy[k], axis=-1)
        near = [[min(k, j), max(k, j)] for j in np.flatnonzero(d_k < reach + reach[k]).tolist() if j != k]
    if not near:
        return []
    i, j = np.asarray(near).T
    length, width = states.length - 2 * shrink, states.width - 2 * shrink
    xy, hd = states.xy, states.heading
    hit = overlap(xy[i, 0], xy[i, 1], hd[i], length[i], width[i], xy[j, 0], xy[j, 1], hd[j], length[j], width[j])
    return [(states.ids[a], states.ids[b]) for (a, b), h in zip(near, hit.tolist(), strict=True) if h]
