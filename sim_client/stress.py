"""Stress scenario families: rare, safety-critical behaviour, parameterised by severity and frequency.

A `StressSpec` (families, severity in [0, 1], frequency in [0, 1], seed) turns a level's route
file into a stressed one (`stress_routes`) and a schedule of run-time events (`StressPlan`):

* `braking`: a share `frequency` of the vehicles brakes to a standstill once, at a drawn time
  10-60 s after departure, at `4 + 5.5 * severity` m/s^2 (beyond the 4.5 m/s^2 its followers
  assume of it at severity > 0.1, beyond their 9 m/s^2 emergency braking at severity 1), holds
  2 s and drives on. Applied through libsumo (`StressRuntime`).
* `cutin`: a share `frequency` of the cars gets an aggressive lane-change temperament
  (`lcAssertive` 1 + 4 severity, `lcCooperative` 1 - severity, `lcSpeedGain` 1 + 9 severity,
  `lcImpatience` severity) and, once, from a drawn time on, forces a lane change that ignores
  safety (laneChangeMode 0) as soon as the follower on an adjacent lane is within
  `2 + 18 (1 - severity)` m behind (`StressRuntime`).
* `violation`: a share `frequency` of the vehicles ignores right of way and red lights through
  SUMO's junction-model parameters: `jmIgnoreFoeProb` = `jmIgnoreJunctionFoeProb` = severity
  (foes at any speed: `jmIgnoreFoeSpeed` 50 m/s), `jmDriveAfterRedTime` 20 severity s,
  `jmDriveAfterYellowTime` 5 severity s, `jmTimegapMinor` 1 - severity s.
* `pedestrian`: persons walk between sidewalks (where the network has any) at 360 per hour;
  a share `frequency` of them crosses against the signal and vehicles' priority
  (`jmDriveAfterRedTime` 30 severity s, `jmIgnoreFoeProb` severity, `jmIgnoreFoeSpeed` 50).

Everything is drawn from the spec's seed and the route file, so the same inputs write the
same bytes.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "FAMILIES",
    "ROUTE_ERRORS",
    "BrakeEvent",
    "CutInEvent",
    "StressPlan",
    "StressRuntime",
    "StressSpec",
    "parse_families",
    "stress_catalogue",
    "stress_routes",
    "write_stressed_level",
]

FAMILIES: tuple[str, ...] = ("braking", "cutin", "violation", "pedestrian")
# SUMO options a stressed simulation needs: a walk SUMO cannot route is dropped, not fatal.
ROUTE_ERRORS: tuple[str, ...] = ("--ignore-route-errors", "true")
PEDESTRIANS_PER_HOUR = 360.0
BRAKE_HOLD_S = 2.0
CUTIN_ARMED_S = 60.0  # how long an armed cut-in waits for a small gap before giving up
_CAR_TYPES = ("car_calm", "car_avg", "car_sloppy", "motorcycle")
_VEHICLE_RE = re.compile(r'<vehicle id="([^"]+)" type="([^"]+)"')
_VTYPE_RE = re.compile(r'^\s*<vType id="([^"]+)" (.*?)/>\s*$')


def _file_vtypes(lines: Sequence[str]) -> dict[str, dict[str, str]]:
    """The vehicle vTypes a route file declares (id -> attributes), in file order; persons' left out.

    Stressed copies are made of these rather than of `demand.VTYPES`, so that the drawn driver
    profiles (`car_avg.d3`, `car_avg.aggr`, ...) keep their own parameters under stress.
    """
    out: dict[str, dict[str, str]] = {}
    for line in lines:
        m = _VTYPE_RE.match(line)
        if m:
            attrs = dict(re.findall(r'(\w+)="([^"]*)"', m.group(2)))
            if attrs.get("vClass") != "pedestrian":
                out[m.group(1)] = attrs
    return out


def _base(tid: str) -> str:
    """A driver profile's base type (`car_avg.d3` -> `car_avg`)."""
    return tid.split(".", 1)[0]


def parse_families(text: str) -> tuple[str, ...]:
    """A comma list of families, each once, in the order given; ValueError naming a bad one."""
    fams = tuple(f.strip() for f in text.split(",") if f.strip())
    bad = [f for f in fams if f not in FAMILIES]
    if bad or not fams:
        raise ValueError(f"--stress: families must be a comma list of {', '.join(FAMILIES)}; got {text!r}")
    if len(set(fams)) != len(fams):
        raise ValueError(f"--stress: a family is named twice in {text!r}")
    return fams


@dataclass(frozen=True)
class StressSpec:
    families: tuple[str, ...]
    severity: float = 0.5
    frequency: float = 0.1
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("severity", "frequency"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"--{name}: must lie in [0, 1]; got {v}")
        for f in self.families:
            if f not in FAMILIES:
                raise ValueError(f"--stress: unknown family {f!r} (one of {', '.join(FAMILIES)})")

    def as_dict(self) -> dict[str, Any]:
        return {
            "families": list(self.families),
            "severity": self.severity,
            "frequency": self.frequency,
            "seed": self.seed,
        }


@dataclass(frozen=True)
class BrakeEvent:
    vehicle: str
    after_depart_s: float
    decel_mps2: float
    reaction_s: float  # the follower's action step (reaction time) while it lasts


@dataclass(frozen=True)
class CutInEvent:
    vehicle: str
    after_depart_s: float
    max_gap_m: float


@dataclass
class StressPlan:
    """The run-time events of a stressed level, plus which vehicles and persons were made violators."""

    spec: StressSpec
    braking: list[BrakeEvent] = field(default_factory=list)
    cutins: list[CutInEvent] = field(default_factory=list)
    retyped: dict[str, str] = field(default_factory=dict)  # vehicle or person id -> family
    persons: int = 0

    def as_dict(self) -> dict[str, Any]:
        return {
            "spec": self.spec.as_dict(),
            "braking": [asdict(e) for e in self.braking],
            "cutins": [asdict(e) for e in self.cutins],
            "retyped": self.retyped,
            "persons": self.persons,
        }

    @staticmethod
    def from_dict(d: dict[str, Any]) -> StressPlan:
        s = d["spec"]
        spec = StressSpec(tuple(s["families"]), float(s["severity"]), float(s["frequency"]), int(s["seed"]))
        return StressPlan(
            spec,
            [BrakeEvent(**e) for e in d["braking"]],
            [CutInEvent(**e) for e in d["cutins"]],
            dict(d["retyped"]),
            int(d["persons"]),
        )


def _violator_attrs(sev: float) -> str:
    return (
        f'jmIgnoreFoeProb="{sev:.3f}" jmIgnoreJunctionFoeProb="{sev:.3f}" jmIgnoreFoeSpeed="50" '
        f'jmDriveAfterRedTime="{20 * sev:.2f}" jmDriveAfterYellowTime="{5 * sev:.2f}" '
        f'jmTimegapMinor="{1 - sev:.3f}"'
    )


def _cutin_attrs(sev: float) -> str:
    return (
        f'lcAssertive="{1 + 4 * sev:.3f}" lcCooperative="{1 - sev:.3f}" lcSpeedGain="{1 + 9 * sev:.3f}" '
        f'lcImpatience="{sev:.3f}"'
    )


def stress_routes(
    routes_xml: str, spec: StressSpec, net_file: Path | None = None, duration_s: float = 3600.0
) -> tuple[str, StressPlan]:
    """A stressed copy of a route file's text, and its run-time plan (deterministic in spec.seed)."""
    rng = np.random.default_rng([spec.seed, 16])
    sev, freq = spec.severity, spec.frequency
    plan = StressPlan(spec)
    lines = routes_xml.splitlines()
    out: list[str] = []
    extra_types: list[str] = []
    declared = _file_vtypes(lines)
    if "violation" in spec.families:
        for tid, attrs in declared.items():
            extra_types.append(_vtype(tid, attrs, "violation", _violator_attrs(sev)))
    if "cutin" in spec.families:
        for tid, attrs in declared.items():
            if _base(tid) in _CAR_TYPES:
                extra_types.append(_vtype(tid, attrs, "cutin", _cutin_attrs(sev)))
    vtypes_done = False
    for line in lines:
        m = _VEHICLE_RE.search(line)
        if m and not vtypes_done:
            out.extend(extra_types)
            vtypes_done = True
        if m:
            vid, tid = m.group(1), m.group(2)
            draws = rng.random(4)  # one draw per family whether or not it is on: plans nest across specs
            new_tid = tid
            if "violation" in spec.families and draws[0] < freq:
                new_tid = f"{tid}__violation"
                plan.retyped[vid] = "violation"
            elif "cutin" in spec.families and draws[1] < freq and _base(tid) in _CAR_TYPES:
                new_tid = f"{tid}__cutin"
                plan.retyped[vid] = "cutin"
                plan.cutins.append(
                    CutInEvent(vid, round(5.0 + 40.0 * float(draws[3]), 1), round(2 + 18 * (1 - sev), 2))
                )
            if "braking" in spec.families and draws[2] < freq:
                plan.braking.append(
                    BrakeEvent(
                        vid,
                        round(10.0 + 50.0 * float(draws[3]), 1),
                        round(4.0 + 5.5 * sev, 3),
                        round(0.1 + 1.4 * sev, 1),
                    )
                )
            if new_tid != tid:
                line = line.replace(f'type="{tid}"', f'type="{new_tid}"', 1)
        if line.strip() == "</routes>":
            if not vtypes_done:
                out.extend(extra_types)
                vtypes_done = True
            if "pedestrian" in spec.families and net_file is not None:
                out.extend(_persons(net_file, spec, duration_s, plan))
        out.append(line)
    text = "\n".join(out) + ("\n" if routes_xml.endswith("\n") else "")
    return _sort_departures(text), plan


def _persons(net_file: Path, spec: StressSpec, duration_s: float, plan: StressPlan) -> list[str]:
    rng = np.random.default_rng([spec.seed, 17])
    from sim_client.demand import walk_routes, walk_xml

    routes = walk_routes(net_file, rng)
    if not routes:
        return []
    sev = spec.severity
    lines = [
        '  <vType id="ped" vClass="pedestrian"/>',
        f'  <vType id="ped__violation" vClass="pedestrian" jmDriveAfterRedTime="{30 * sev:.2f}" '
        f'jmIgnoreFoeProb="{sev:.3f}" jmIgnoreFoeSpeed="50"/>',
    ]
    t, i = float(rng.exponential(3600.0 / PEDESTRIANS_PER_HOUR)), 0
    while t < duration_s:
        pid = f"p{i}"
        bad = bool(rng.random() < spec.frequency)
        r = routes[int(rng.integers(len(routes)))]
        if bad:
            plan.retyped[pid] = "pedestrian"
        ptype = "ped__violation" if bad else "ped"
        lines.append(f'  <person id="{pid}" type="{ptype}" depart="{t:.1f}">{walk_xml(r)}</person>')
        i += 1
        t += float(rng.exponential(3600.0 / PEDESTRIANS_PER_HOUR))
    plan.persons = i
    return lines


def _sort_departures(text: str) -> str:
    """SUMO wants vehicles and persons sorted by departure: merge the person lines into place."""
    lines = text.split("\n")
    dep = re.compile(r'^\s*<(vehicle|person) [^>]*depart="([0-9.]+)"')
    head = [ln for ln in lines if not dep.match(ln) and ln.strip() != "</routes>" and ln.strip()]
    movers = [ln for ln in lines if dep.match(ln)]
    movers.sort(key=lambda ln: float(dep.match(ln).group(2)))  # type: ignore[union-attr]  # stable: ties keep order
    tail = [ln for ln in lines if ln.strip() == "</routes>"]
    return "\n".join([*head, *movers, *tail]) + "\n"


def _vtype(tid: str, declared: dict[str, str], suffix: str, extra: str) -> str:
    """A copy of a declared vType with the stress attributes overriding its own."""
    attrs = dict(declared)
    attrs.update(re.findall(r'(\w+)="([^"]*)"', extra))
    body = " ".join(f'{k}="{v}"' for k, v in attrs.items())
    return f'  <vType id="{tid}__{suffix}" {body}/>'


def write_stressed_level(
    route_file: Path, out_file: Path, spec: StressSpec, net_file: Path, duration_s: float
) -> StressPlan:
    """Write the stressed route file and `<out stem>.stress.json` beside it; returns the plan."""
    text, plan = stress_routes(route_file.read_text(), spec, net_file, duration_s)
    out_file.write_text(text)
    plan_file = out_file.with_name(out_file.name.removesuffix(".rou.xml") + ".stress.json")
    plan_file.write_text(json.dumps(plan.as_dict(), indent=1, sort_keys=True) + "\n")
    return plan


class StressRuntime:
    """Applies a plan's run-time events through libsumo; call `step()` after every simulation step."""

    def __init__(self, plan: StressPlan, step_length: float = 0.1) -> None:
        self.plan = plan
        self.dt = step_length
        self._brakes = {e.vehicle: e for e in plan.braking}
        self._cutins = {e.vehicle: e for e in plan.cutins}
        self._depart: dict[str, float] = {}
        self._braking: dict[str, tuple[BrakeEvent, float]] = {}  # vehicle -> (event, time it stopped or -1)
        self._restore: dict[str, float] = {}  # vehicle -> time to restore its lane-change mode
        self._slow: dict[str, float] = {}  # follower -> time to restore its action step
        self.fired: list[tuple[float, str, str]] = []  # (time, kind, vehicle)

    def step(self, t: float, departed: Sequence[str]) -> None:
        import libsumo

        for v in departed:
            if v in self._brakes or v in self._cutins:
                self._depart[v] = t
        live = set(libsumo.vehicle.getIDList())
        for v, e in list(self._brakes.items()):
            t_dep = self._depart.get(v)
            if t_dep is None or v not in live:
                continue
            if t >= t_dep + e.after_depart_s:
                del self._brakes[v]
                libsumo.vehicle.setSpeedMode(v, 0b011011)  # everything but the maximum deceleration
                self._braking[v] = (e, -1.0)
                self.fired.append((round(t, 1), "braking", v))
                follower, gap = libsumo.vehicle.getFollower(v, 100.0)
                if follower and gap >= 0.0:  # the follower is looking away: it reacts late
                    libsumo.vehicle.setActionStepLength(follower, e.reaction_s, True)
                    self._slow[follower] = t + e.reaction_s + 10.0
        for v, (e, stopped) in list(self._braking.items()):
            if v not in live:
                del self._braking[v]
                continue
            speed = libsumo.vehicle.getSpeed(v)
            if stopped < 0 and speed > 1e-3:
                libsumo.vehicle.setSpeed(v, max(0.0, speed - e.decel_mps2 * self.dt))
            elif stopped < 0:
                self._braking[v] = (e, t)
            elif t >= stopped + BRAKE_HOLD_S:
                libsumo.vehicle.setSpeed(v, -1.0)
                libsumo.vehicle.setSpeedMode(v, 0b011111)
                del self._braking[v]
        for v, ec in list(self._cutins.items()):
            t_dep = self._depart.get(v)
            if t_dep is None or v not in live:
                continue
            if t < t_dep + ec.after_depart_s:
                continue
            if t > t_dep + ec.after_depart_s + CUTIN_ARMED_S:
                del self._cutins[v]
                continue
            lane = libsumo.vehicle.getLaneIndex(v)
            n_lanes = libsumo.edge.getLaneNumber(libsumo.vehicle.getRoadID(v)) if lane >= 0 else 0
            for mode, target in ((0b000, lane + 1), (0b001, lane - 1)):  # left, right followers
                if not 0 <= target < n_lanes:
                    continue
                followers = libsumo.vehicle.getNeighbors(v, mode)  # bit0: right, bit1: ahead (0: behind)
                if any(0.0 <= gap <= ec.max_gap_m for _f, gap in followers):
                    libsumo.vehicle.setLaneChangeMode(v, 0)
                    libsumo.vehicle.changeLane(v, target, 3.0)
                    self._restore[v] = t + 3.0
                    del self._cutins[v]
                    self.fired.append((round(t, 1), "cutin", v))
                    break
        for v, t_back in list(self._slow.items()):
            if t >= t_back:
                if v in live:
                    libsumo.vehicle.setActionStepLength(v, self.dt, True)
                del self._slow[v]
        for v, t_back in list(self._restore.items()):
            if t >= t_back:
                if v in live:
                    libsumo.vehicle.setLaneChangeMode(v, 0b011001010101)
                del self._restore[v]


def stress_catalogue(scenarios: Sequence[Any], spec: StressSpec) -> None:
    """Stress every level of built scenarios in place: `<level>.rou.xml` rewritten, `<level>.stress.json`
    beside it (the run-time plan) and `"stress"` in scenario.json."""
    for sc in scenarios:
        duration = float(sc.meta.get("duration_s", 3600.0))
        for level in sc.meta["levels"]:
            route = sc.route_file(level)
            plan = write_stressed_level(route, route, spec, sc.net_file, duration)
            sc.meta["levels"][level]["stress"] = {
                "braking": len(plan.braking),
                "cutins": len(plan.cutins),
                "retyped": len(plan.retyped),
                "persons": plan.persons,
            }
        sc.meta["stress"] = spec.as_dict()
        (sc.path / "scenario.json").write_text(json.dumps(sc.meta, indent=2) + "\n")
