"""Demand: route files at three levels (low, free flow, congested), reproducible from a seed.

Vehicles enter at the network's fringe (edges nobody drives into) and leave at the fringe,
along shortest routes computed here (so SUMO never routes at run time). Departures are a
Poisson process per source edge whose rate scales with its lanes and the level. Each vehicle's
type is drawn here (not by SUMO) from a realistic mix: cars of three temperaments (Krauss
`sigma`, the driver imperfection, 0.3 / 0.5 / 0.8, and individual speed factors), trucks,
buses and motorcycles.

Driver heterogeneity (`DriverHeterogeneity`): every base type is split into driver profiles
(vTypes `<base>.d<k>`) whose Krauss and lane-change parameters are drawn here from the seed,
a share of the cars and motorcycles gets an aggressive profile (`<base>.aggr`), and every
vehicle carries its own `speedFactor` drawn here, so the route file alone fixes each driver
(SUMO's random-number stream draws nothing about them). On urban networks, bicycles
(`bicycle.d<k>`, ids `b<i>`) ride fringe-to-fringe routes on lanes that admit bicycles, and
persons (`walker.d<k>`, ids `w<i>`) walk between sidewalks over crossings (SUMO routes
the walks, see `walk_routes`; vehicles' routes are all computed here).
"""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import sumolib

__all__ = [
    "LEVELS",
    "VTYPES",
    "DemandStats",
    "DriverHeterogeneity",
    "fringe_routes",
    "od_routes",
    "walk_routes",
    "walk_xml",
    "write_demand",
]

LEVELS: tuple[str, ...] = ("low", "free", "congested")

# Vehicles per hour per lane of each source edge.
RATES_PER_LANE: dict[str, dict[str, float]] = {
    "urban": {"low": 120.0, "free": 330.0, "congested": 700.0},
    "highway": {"low": 350.0, "free": 1000.0, "congested": 1800.0},
}

# id -> attributes. The SPEC participant type comes from vClass (see runner.VCLASS_TYPES).
VTYPES: dict[str, dict[str, str]] = {
    "car_calm": {
        "vClass": "passenger",
        "length": "4.5",
        "width": "1.8",
        "sigma": "0.3",
        "speedFactor": "normc(1.0,0.08,0.7,1.3)",
        "minGap": "2.5",
    },
    "car_avg": {
        "vClass": "passenger",
        "length": "4.6",
        "width": "1.85",
        "sigma": "0.5",
        "speedFactor": "normc(1.05,0.1,0.7,1.4)",
        "minGap": "2.0",
    },
    "car_sloppy": {
        "vClass": "passenger",
        "length": "4.4",
        "width": "1.8",
        "sigma": "0.8",
        "speedFactor": "normc(1.1,0.12,0.7,1.5)",
        "minGap": "1.5",
        "lcAssertive": "1.5",
    },
    "truck": {
        "vClass": "truck",
        "length": "10.0",
        "width": "2.55",
        "sigma": "0.5",
        "maxSpeed": "25",
        "speedFactor": "normc(0.95,0.05,0.8,1.1)",
        "accel": "1.0",
        "decel": "4.0",
    },
    "bus": {
        "vClass": "bus",
        "length": "12.0",
        "width": "2.55",
        "sigma": "0.4",
        "maxSpeed": "22",
        "speedFactor": "normc(0.95,0.05,0.8,1.1)",
        "accel": "1.2",
        "decel": "4.0",
    },
    "motorcycle": {
        "vClass": "motorcycle",
        "length": "2.2",
        "width": "0.8",
        "sigma": "0.6",
        "speedFactor": "normc(1.1,0.12,0.8,1.5)",
        "accel": "3.5",
        "minGap": "1.5",
    },
}

# Vulnerable road users (urban networks only; a motorway has neither). Footprints are the SPEC
# defaults (schemas.DEFAULT_FOOTPRINTS), so that the simulated body and the exported one agree
# and a pedestrian covers cells of the 0.5 m ground-truth grid (SUMO's own 0.215 x 0.478 m
# person covers none at most positions).
BICYCLE_TYPE: dict[str, str] = {
    "vClass": "bicycle",
    "length": "1.8",
    "width": "0.7",
    "sigma": "0.5",
    "maxSpeed": "6.0",
    "speedFactor": "normc(1.0,0.15,0.6,1.4)",
    "accel": "1.2",
    "decel": "3.0",
    "minGap": "1.0",
}
WALKER_TYPE: dict[str, str] = {"vClass": "pedestrian", "length": "0.6", "width": "0.6"}

# Per network and hour, spread over the routes (they are not per lane: a side street carries
# as many cyclists as an arterial's sidewalk carries walkers, roughly).
BICYCLES_PER_HOUR: dict[str, float] = {"low": 60.0, "free": 150.0, "congested": 250.0}
PERSONS_PER_HOUR: dict[str, float] = {"low": 150.0, "free": 360.0, "congested": 720.0}

# SUMO's defaults where a base type leaves them out (sumo.dlr.de vType defaults, Krauss).
_DEFAULT_ACCEL = {"passenger": 2.6, "motorcycle": 6.0, "bicycle": 1.2, "truck": 1.3, "bus": 1.2}
_DEFAULT_MIN_GAP = 2.5


@dataclass(frozen=True)
class DriverHeterogeneity:
    """How drivers differ; every value is drawn from the catalogue seed, uniform in [lo, hi].

    SUMO keeps the car-following and lane-change parameters on the vType, so each base type of
    `VTYPES` (and the bicycle) becomes `profiles` vTypes with their own draws; the desired
    speed is drawn per vehicle. Units: s, m, m/s^2 as named; the lane-change parameters are
    SUMO's dimensionless LC2013 factors (default 1).
    """

    profiles: int = 6  # driver profiles (vTypes) per base type
    # Desired speed = speedFactor x the lane's speed limit. Per vehicle: a normal draw with the
    # base type's mean and sd (its normc(...)) times this spread, truncated at its bounds.
    speed_factor_spread: float = 1.0
    # Krauss sigma (driver imperfection, 0 = perfect, 1 = most dawdling): base +- this, in [0, 1].
    sigma_jitter: float = 0.15
    tau_s: tuple[float, float] = (0.9, 1.6)  # desired time headway (Krauss tau), s; SUMO default 1
    min_gap_scale: tuple[float, float] = (0.8, 1.25)  # x the base minGap (standstill gap), m
    accel_scale: tuple[float, float] = (0.85, 1.15)  # x the base maximum acceleration, m/s^2
    # LC2013: >1 accepts smaller gaps when changing lanes (and is accepted into them less).
    lc_assertive: tuple[float, float] = (0.8, 1.6)
    # LC2013: willingness to slow down or change lanes to let others in, 0-1.
    lc_cooperative: tuple[float, float] = (0.6, 1.0)
    # LC2013: eagerness to change lanes for a faster one (0 never).
    lc_speed_gain: tuple[float, float] = (0.5, 2.0)
    # LC2013: eagerness to return to the right lane (0 never).
    lc_keep_right: tuple[float, float] = (0.5, 1.5)
    # Share of cars and motorcycles given the aggressive profile instead of a drawn one.
    aggressive_share: float = 0.08
    aggressive_speed_gain: float = 1.15  # x the base speed-factor mean
    aggressive_sigma: float = 0.9
    aggressive_tau_s: float = 0.6
    aggressive_min_gap_m: float = 1.0
    aggressive_accel_scale: float = 1.4
    aggressive_lc_assertive: float = 3.0
    aggressive_lc_cooperative: float = 0.2
    aggressive_lc_speed_gain: float = 4.0
    aggressive_lc_impatience: float = 0.8  # LC2013: how fast waiting lowers the gap wanted, 0-1
    # Pedestrians' desired walking speed (vType maxSpeed), m/s, one per walker profile.
    walker_speed_mps: tuple[float, float] = (1.0, 1.7)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


_AGGRESSIVE_BASES = ("car_calm", "car_avg", "car_sloppy", "motorcycle")
_NORMC = re.compile(r"normc\(([^,]+),([^,]+),([^,]+),([^)]+)\)")


def _normc(text: str) -> tuple[float, float, float, float]:
    """mean, sd, lo, hi of a SUMO `normc(...)` speed-factor distribution."""
    m = _NORMC.fullmatch(text.replace(" ", ""))
    if not m:
        raise ValueError(f"not a normc(mean,sd,lo,hi) distribution: {text}")
    a, b, c, d = (float(g) for g in m.groups())
    return a, b, c, d


def _u(rng: np.random.Generator, lo_hi: tuple[float, float]) -> float:
    return float(rng.uniform(lo_hi[0], lo_hi[1]))


def _profile(base: dict[str, str], h: DriverHeterogeneity, rng: np.random.Generator) -> dict[str, str]:
    """One drawn driver profile of a base vType (fixed number of draws, so streams stay aligned)."""
    vclass = base["vClass"]
    draws = (
        float(rng.uniform(-h.sigma_jitter, h.sigma_jitter)),
        _u(rng, h.tau_s),
        _u(rng, h.min_gap_scale),
        _u(rng, h.accel_scale),
        _u(rng, h.lc_assertive),
        _u(rng, h.lc_cooperative),
        _u(rng, h.lc_speed_gain),
        _u(rng, h.lc_keep_right),
    )
    sig, tau, gap, acc, assertive, coop, gain, right = draws
    out = dict(base)
    out["sigma"] = f"{min(1.0, max(0.0, float(base.get('sigma', '0.5')) + sig)):.3f}"
    out["tau"] = f"{tau:.3f}"
    out["minGap"] = f"{float(base.get('minGap', _DEFAULT_MIN_GAP)) * gap:.3f}"
    out["accel"] = f"{float(base.get('accel', _DEFAULT_ACCEL.get(vclass, 2.6))) * acc:.3f}"
    out.update(
        lcAssertive=f"{assertive:.3f}",
        lcCooperative=f"{coop:.3f}",
        lcSpeedGain=f"{gain:.3f}",
        lcKeepRight=f"{right:.3f}",
    )
    return out


def _aggressive(base: dict[str, str], h: DriverHeterogeneity) -> dict[str, str]:
    vclass = base["vClass"]
    out = dict(base)
    out.update(
        sigma=f"{h.aggressive_sigma:.3f}",
        tau=f"{h.aggressive_tau_s:.3f}",
        minGap=f"{h.aggressive_min_gap_m:.3f}",
        accel=f"{float(base.get('accel', _DEFAULT_ACCEL.get(vclass, 2.6))) * h.aggressive_accel_scale:.3f}",
        lcAssertive=f"{h.aggressive_lc_assertive:.3f}",
        lcCooperative=f"{h.aggressive_lc_cooperative:.3f}",
        lcSpeedGain=f"{h.aggressive_lc_speed_gain:.3f}",
        lcImpatience=f"{h.aggressive_lc_impatience:.3f}",
    )
    return out


def _speed_factor(rng: np.random.Generator, base: dict[str, str], h: DriverHeterogeneity, gain: float) -> float:
    mean, sd, lo, hi = _normc(base["speedFactor"])
    x = float(rng.normal(mean * gain, sd * h.speed_factor_spread))
    return min(hi, max(lo, x))


MIX: dict[str, dict[str, float]] = {
    "urban": {"car_calm": 0.3, "car_avg": 0.35, "car_sloppy": 0.2, "truck": 0.05, "bus": 0.04, "motorcycle": 0.06},
    "highway": {"car_calm": 0.3, "car_avg": 0.3, "car_sloppy": 0.15, "truck": 0.18, "bus": 0.02, "motorcycle": 0.05},
}


@dataclass(frozen=True)
class DemandStats:
    level: str
    vehicles: int
    duration_s: float
    veh_per_hour: float
    type_counts: dict[str, int]
    aggressive: int = 0  # motor vehicles with the aggressive profile
    bicycles: int = 0
    persons: int = 0

    def as_dict(self) -> dict[str, Any]:
        return {
            "level": self.level,
            "vehicles": self.vehicles,
            "duration_s": self.duration_s,
            "veh_per_hour": round(self.veh_per_hour, 1),
            "type_counts": self.type_counts,
            "aggressive": self.aggressive,
            "bicycles": self.bicycles,
            "persons": self.persons,
        }


def _road_edges(net: sumolib.net.Net, vclass: str = "passenger") -> list[Any]:
    return [
        e
        for e in net.getEdges(withInternal=False)
        if e.getFunction() == "" and any(ln.allows(vclass) for ln in e.getLanes())
    ]


def fringe_routes(
    net: sumolib.net.Net,
    rng: np.random.Generator,
    max_routes: int = 300,
    max_sources: int = 6,
    vclass: str = "passenger",
) -> list[tuple[Any, list[str]]]:
    """(source edge, route edge ids) pairs from fringe sources to fringe sinks, shortest paths.

    Large imports have many fringe edges (cut-off side streets); at most `max_sources` of them
    (the ones with most lanes, ties drawn at random) feed traffic, so a level means the same
    load on every network.
    """
    edges = _road_edges(net, vclass)
    ids = {e.getID() for e in edges}

    def reverse_of(a: Any, b: Any) -> bool:
        return a.getFromNode() == b.getToNode() and a.getToNode() == b.getFromNode()

    sources = [e for e in edges if all(reverse_of(i, e) or i.getID() not in ids for i in e.getIncoming())]
    sinks = [e for e in edges if all(reverse_of(o, e) or o.getID() not in ids for o in e.getOutgoing())]
    order = rng.permutation(len(sources))
    sources = sorted((sources[i] for i in order), key=lambda e: -e.getLaneNumber())[:max_sources]
    pairs = [(s, t) for s in sources for t in sinks if s is not t and not reverse_of(s, t)]
    pairs = [pairs[i] for i in rng.permutation(len(pairs))]
    routes: list[tuple[Any, list[str]]] = []
    for s, t in pairs[: max_routes * 3]:
        path, _cost = net.getShortestPath(s, t, vClass=vclass)
        if path:
            routes.append((s, [e.getID() for e in path]))
        if len(routes) >= max_routes:
            break
    if not routes:
        raise ValueError(f"the network has no route between fringe edges for {vclass}")
    return routes


def walk_routes(net_file: Path, rng: np.random.Generator, n: int = 40) -> list[tuple[str, str]]:
    """Up to n (from, to) pairs of distinct sidewalk edges that sumolib joins by a walk and SUMO
    accepts; write them as `<walk from= to=>` (`walk_xml`).

    SUMO routes the walk itself when the person departs (its pedestrian router, deterministic):
    sumolib's graph joins sidewalks at nodes where SUMO's walking areas do not (a sidewalk on
    one side only, no crossing there), and a walk given edge by edge over such a node stops the
    whole run ("Disconnected walk") when the person gets there.
    """
    net = sumolib.net.readNet(str(net_file), withPedestrianConnections=True)
    walk = sorted(
        (e for e in net.getEdges(withInternal=False) if e.getFunction() == "" and e.allows("pedestrian")),
        key=lambda e: e.getID(),
    )
    if len(walk) < 2:
        return []
    pairs: list[tuple[str, str]] = []
    for _ in range(n * 4):
        a, b = rng.choice(len(walk), size=2, replace=False)
        path, _cost = net.getShortestPath(walk[a], walk[b], vClass="pedestrian", ignoreDirection=True)
        if path and len(path) >= 2:
            pairs.append((walk[a].getID(), walk[b].getID()))
        if len(pairs) >= n:
            break
    bad = _sumo_rejects(net_file, pairs)
    return [p for i, p in enumerate(pairs) if i not in bad]


def walk_xml(pair: tuple[str, str]) -> str:
    return f'<walk from="{pair[0]}" to="{pair[1]}"/>'


_PERSON_MSG = re.compile(r"person '_c(\d+)'", re.IGNORECASE)


def _sumo_rejects(net_file: Path, pairs: list[tuple[str, str]]) -> set[int]:
    """Indices of the walks SUMO cannot route, from one 1 s run with every walk departing at 0
    (routing errors are then warnings naming the person)."""
    import subprocess
    import tempfile

    from sim_client.netgen import sumo_binary

    if not pairs:
        return set()
    with tempfile.TemporaryDirectory() as tmp:
        rou = Path(tmp) / "walks.rou.xml"
        rou.write_text(
            '<routes>\n  <vType id="w" vClass="pedestrian"/>\n'
            + "".join(f'  <person id="_c{i}" type="w" depart="0">{walk_xml(p)}</person>\n' for i, p in enumerate(pairs))
            + "</routes>\n"
        )
        res = subprocess.run(
            [sumo_binary("sumo"), "-n", str(net_file), "-r", str(rou), "--end", "1", "--ignore-route-errors", "true"],
            capture_output=True,
            text=True,
            check=False,
        )
    return {int(m) for m in _PERSON_MSG.findall(res.stdout + res.stderr)}


def od_routes(net: sumolib.net.Net, pairs: list[tuple[str, str]], max_routes: int = 300) -> list[tuple[Any, list[str]]]:
    """Shortest routes for given (from edge, to edge) pairs; pairs the network lacks are skipped."""
    routes: list[tuple[Any, list[str]]] = []
    for a, b in pairs:
        if not (net.hasEdge(a) and net.hasEdge(b)) or a == b:
            continue
        src, dst = net.getEdge(a), net.getEdge(b)
        path, _cost = net.getShortestPath(src, dst, vClass="passenger")
        if path:
            routes.append((src, [e.getID() for e in path]))
        if len(routes) >= max_routes:
            break
    return routes


def _vtype_line(tid: str, attrs: dict[str, str]) -> str:
    return f'  <vType id="{tid}" ' + " ".join(f'{k}="{v}"' for k, v in attrs.items()) + "/>"


def _poisson(rng: np.random.Generator, per_hour: float, duration_s: float) -> list[float]:
    out: list[float] = []
    t = float(rng.exponential(3600.0 / per_hour))
    while t < duration_s:
        out.append(t)
        t += float(rng.exponential(3600.0 / per_hour))
    return out


def write_demand(
    net_file: Path,
    out_dir: Path,
    kind: str,
    seed: int,
    duration_s: float = 3600.0,
    levels: tuple[str, ...] = LEVELS,
    od_pairs: list[tuple[str, str]] | None = None,
    drivers: DriverHeterogeneity | None = None,
    vulnerable: bool | None = None,
) -> dict[str, DemandStats]:
    """Write `<level>.rou.xml` for each level into `out_dir`; returns the demand statistics.

    Routes join fringe edges, or follow `od_pairs` (a ready scenario's own origins and
    destinations) where given and routable. With `drivers`, vehicles get drawn driver profiles
    and their own speed factors; `vulnerable` (default: on urban networks) adds bicycles and
    persons. Without either the file is the plain motor demand, byte for byte as before.
    The motor vehicles' departures and types come from the same streams either way.
    """
    net = sumolib.net.readNet(str(net_file))
    route_rng = np.random.default_rng([seed, 0])
    routes = od_routes(net, od_pairs) if od_pairs else []
    if not routes:
        routes = fringe_routes(net, route_rng)
    by_source: dict[str, list[list[str]]] = {}
    lanes_of: dict[str, int] = {}
    for src, edges in routes:
        by_source.setdefault(src.getID(), []).append(edges)
        lanes_of[src.getID()] = min(3, sum(ln.allows("passenger") for ln in src.getLanes()))
    mix = MIX[kind]
    type_ids = list(mix)
    probs = np.array([mix[t] for t in type_ids])
    probs = probs / probs.sum()
    if vulnerable is None:
        vulnerable = kind == "urban"
    bike_routes: list[list[str]] = []
    walks: list[tuple[str, str]] = []
    if vulnerable:
        try:
            bike_routes = [r for _s, r in fringe_routes(net, np.random.default_rng([seed, 4]), vclass="bicycle")]
        except ValueError:
            bike_routes = []  # no lane admits bicycles
        walks = walk_routes(net_file, np.random.default_rng([seed, 5]))
    # Profiles are the same at every level (drawn once per seed), so the levels differ in load only.
    profiles: dict[str, dict[str, str]] = {}
    bases: dict[str, dict[str, str]] = {**VTYPES, "bicycle": BICYCLE_TYPE}
    if drivers is not None:
        prng = np.random.default_rng([seed, 3])
        for tid, attrs in bases.items():
            for k in range(drivers.profiles):
                profiles[f"{tid}.d{k}"] = _profile(attrs, drivers, prng)
            if tid in _AGGRESSIVE_BASES:
                profiles[f"{tid}.aggr"] = _aggressive(attrs, drivers)
        for k in range(drivers.profiles):
            profiles[f"walker.d{k}"] = {**WALKER_TYPE, "maxSpeed": f"{_u(prng, drivers.walker_speed_mps):.3f}"}
    stats: dict[str, DemandStats] = {}
    for li, level in enumerate(levels):
        rng = np.random.default_rng([seed, 1, li])
        rate = RATES_PER_LANE[kind][level]
        departures: list[tuple[float, str, int]] = []
        for src in sorted(by_source):
            lam = rate * lanes_of[src] / 3600.0  # veh/s
            t = float(rng.exponential(1.0 / lam))
            while t < duration_s:
                departures.append((t, src, int(rng.integers(len(by_source[src])))))
                t += float(rng.exponential(1.0 / lam))
        departures.sort()
        types = rng.choice(len(type_ids), size=len(departures), p=probs)
        lines = [
            '<routes xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" '
            'xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/routes_file.xsd">'
        ]
        for tid, attrs in VTYPES.items():
            lines.append(_vtype_line(tid, attrs))
        if bike_routes or walks:
            lines.append(_vtype_line("bicycle", BICYCLE_TYPE))
            lines.append(_vtype_line("walker", WALKER_TYPE))
        for tid, attrs in profiles.items():
            lines.append(_vtype_line(tid, attrs))
        drng = np.random.default_rng([seed, 2, li])
        counts = dict.fromkeys(type_ids, 0)
        aggressive = 0
        # (depart, order, line): SUMO wants vehicles and persons sorted by departure.
        movers: list[tuple[float, int, str]] = []
        for i, ((t, src, ri), ti) in enumerate(zip(departures, types, strict=True)):
            base = type_ids[ti]
            counts[base] += 1
            tid, extra = base, ""
            if drivers is not None:
                # Always three draws per vehicle, so one vehicle's profile never shifts the next's.
                u_aggr, u_prof = float(drng.random()), int(drng.integers(drivers.profiles))
                aggr = base in _AGGRESSIVE_BASES and u_aggr < drivers.aggressive_share
                aggressive += aggr
                tid = f"{base}.aggr" if aggr else f"{base}.d{u_prof}"
                gain = drivers.aggressive_speed_gain if aggr else 1.0
                extra = f' speedFactor="{_speed_factor(drng, VTYPES[base], drivers, gain):.4f}"'
            movers.append(
                (
                    t,
                    len(movers),
                    f'  <vehicle id="v{i}" type="{tid}" depart="{t:.1f}" departLane="best" '
                    f'departSpeed="max" departPos="base"{extra}><route edges="{" ".join(by_source[src][ri])}"/>'
                    "</vehicle>",
                )
            )
        n_bikes = n_persons = 0
        if bike_routes:
            brng = np.random.default_rng([seed, 6, li])
            for i, t in enumerate(_poisson(brng, BICYCLES_PER_HOUR[level], duration_s)):
                r = bike_routes[int(brng.integers(len(bike_routes)))]
                tid, extra = "bicycle", ""
                if drivers is not None:
                    tid = f"bicycle.d{int(brng.integers(drivers.profiles))}"
                    extra = f' speedFactor="{_speed_factor(brng, BICYCLE_TYPE, drivers, 1.0):.4f}"'
                movers.append(
                    (
                        t,
                        len(movers),
                        f'  <vehicle id="b{i}" type="{tid}" depart="{t:.1f}" departLane="best" '
                        f'departSpeed="max" departPos="base"{extra}><route edges="{" ".join(r)}"/></vehicle>',
                    )
                )
                n_bikes += 1
        if walks:
            wrng = np.random.default_rng([seed, 7, li])
            for i, t in enumerate(_poisson(wrng, PERSONS_PER_HOUR[level], duration_s)):
                pair = walks[int(wrng.integers(len(walks)))]
                tid = f"walker.d{int(wrng.integers(drivers.profiles))}" if drivers is not None else "walker"
                movers.append(
                    (t, len(movers), f'  <person id="w{i}" type="{tid}" depart="{t:.1f}">{walk_xml(pair)}</person>')
                )
                n_persons += 1
        # Sorted by the printed departure (what SUMO reads), ties in the order written.
        movers.sort(key=lambda m: (float(f"{m[0]:.1f}"), m[1]))
        lines += [m[2] for m in movers]
        lines.append("</routes>\n")
        (out_dir / f"{level}.rou.xml").write_text("\n".join(lines))
        stats[level] = DemandStats(
            level,
            len(departures),
            duration_s,
            len(departures) * 3600.0 / duration_s,
            counts,
            aggressive,
            n_bikes,
            n_persons,
        )
    return stats
