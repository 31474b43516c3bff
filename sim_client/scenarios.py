"""The scenario catalogue: networks with demand at three levels, one folder per scenario.

`build_catalogue(out, seed)` writes, for each scenario, `<name>.net.xml`, `low.rou.xml`,
`free.rou.xml`, `congested.rou.xml` and `scenario.json` (name, kind, source, seed, demand
per level, network statistics). Sources:

* generated (netconvert from node/edge XML written here): signalised and priority four-way
  intersections, a T-junction, a three-lane highway, an on-ramp merge; and an urban grid
  (netgenerate);
* OpenStreetMap imports (`data/osm/`, or any `--osm FILE`), with the flags of data/README.md;
* the ready SUMO scenarios of `data/sumo/` (their network with sidewalks and crossings added
  by netconvert, and demand generated here over the origin-destination pairs of their own
  trips).

Demand comes with driver heterogeneity (`demand.DriverHeterogeneity`, recorded in
scenario.json) and, on urban networks, bicycles and persons.

The holdout catalogue (`build_holdout_catalogue`, from `data/holdout/` only) is separate: its
scenario.json files say `"holdout": true`, and the dataset builder refuses to mix the two.
An OSM extract that is a copy of a holdout one (same bytes or same name) is refused for the
training catalogue wherever it lies.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import sumolib

from sim_client import demand, netgen

__all__ = [
    "Scenario",
    "build_catalogue",
    "build_holdout_catalogue",
    "default_data_dir",
    "holdout_names",
    "load_scenarios",
]


def default_data_dir() -> Path:
    """`$PORA_DATA_DIR`, else `../shared/data` beside the repository."""
    env = os.environ.get("PORA_DATA_DIR")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[1].parent / "shared" / "data"


# The training catalogue's drivers: heterogeneous by default (issue 15: data that generalises).
DRIVERS = demand.DriverHeterogeneity()


@dataclass(frozen=True)
class Scenario:
    """A built scenario folder."""

    name: str
    path: Path
    meta: dict[str, Any]

    @property
    def net_file(self) -> Path:
        return self.path / self.meta["net_file"]

    def route_file(self, level: str) -> Path:
        return self.path / f"{level}.rou.xml"

    @property
    def kind(self) -> str:
        return str(self.meta["kind"])

    @property
    def holdout(self) -> bool:
        return bool(self.meta.get("holdout", False))


def network_stats(net_file: Path) -> dict[str, Any]:
    net = sumolib.net.readNet(str(net_file))
    edges = [e for e in net.getEdges(withInternal=False) if e.getFunction() == ""]
    lanes = [ln for e in edges for ln in e.getLanes()]
    xmin, ymin, xmax, ymax = net.getBBoxXY()[0] + net.getBBoxXY()[1]
    return {
        "edges": len(edges),
        "lanes": len(lanes),
        "junctions": len(net.getNodes()),
        "traffic_lights": len(net.getTrafficLights()),
        "lane_km": round(sum(ln.getLength() for ln in lanes) / 1000.0, 3),
        "max_speed_mps": round(max((e.getSpeed() for e in edges), default=0.0), 2),
        "fast_lane_share": round(
            sum(ln.getLength() for ln in lanes if ln.getSpeed() >= 22.0)
            / max(sum(ln.getLength() for ln in lanes), 1e-9),
            3,
        ),
        "bbox": [round(v, 2) for v in (xmin, ymin, xmax, ymax)],
    }


def _trip_od_pairs(route_file: Path, net_file: Path) -> list[tuple[str, str]]:
    """The distinct (from, to) edge pairs of a route file's trips (and vehicles' routes)."""
    pairs: Counter[tuple[str, str]] = Counter()
    for trip in sumolib.xml.parse_fast(str(route_file), "trip", ["from", "to"]):
        pairs[(trip.attr_from, trip.to)] += 1
    if not pairs:
        for r in sumolib.xml.parse_fast(str(route_file), "route", ["edges"]):
            e = r.edges.split()
            if len(e) >= 2:
                pairs[(e[0], e[-1])] += 1
    return [p for p, _ in pairs.most_common()]


def _write_scenario(
    out_dir: Path,
    name: str,
    kind: str,
    source: dict[str, Any],
    seed: int,
    make_net: Callable[[Path], Path],
    duration_s: float,
    holdout: bool = False,
    od_pairs: Callable[[Path], list[tuple[str, str]]] | None = None,
    drivers: demand.DriverHeterogeneity | None = None,
) -> Scenario:
    folder = out_dir / name
    folder.mkdir(parents=True, exist_ok=True)
    net = make_net(folder)
    if net.parent != folder or net.name != f"{name}.net.xml":
        target = folder / f"{name}.net.xml"
        shutil.copyfile(net, target)
        net = target
    stats = demand.write_demand(
        net, folder, kind, seed, duration_s, od_pairs=od_pairs(net) if od_pairs else None, drivers=drivers
    )
    meta = {
        "name": name,
        "kind": kind,
        "source": source,
        "seed": seed,
        "holdout": holdout,
        "net_file": net.name,
        "duration_s": duration_s,
        "drivers": drivers.as_dict() if drivers is not None else None,
        "levels": {lv: {"route_file": f"{lv}.rou.xml", **st.as_dict()} for lv, st in stats.items()},
        "network": network_stats(net),
    }
    (folder / "scenario.json").write_text(json.dumps(meta, indent=2) + "\n")
    return Scenario(name, folder, meta)


def _build_generated(spec: netgen.NetSpec, folder: Path) -> Path:
    return netgen.build_generated(spec, folder)


def _osm_kind(net_file: Path) -> str:
    """highway when at least 30 % of the lane length allows 22 m/s (80 km/h) or more."""
    return "highway" if network_stats(net_file)["fast_lane_share"] >= 0.3 else "urban"


def _osm_name(osm: Path) -> str:
    stem = osm.name
    for suffix in (".gz", ".xml", ".osm"):
        stem = stem.removesuffix(suffix)
    return "osm-" + stem


def _osm_scenario(
    out: Path,
    osm: Path,
    seed: int,
    duration_s: float,
    holdout: bool = False,
    drivers: demand.DriverHeterogeneity | None = None,
) -> Scenario:
    name = _osm_name(osm)
    tmp = out / name
    net = netgen.import_osm(osm, tmp, name)
    kind = _osm_kind(net)
    return _write_scenario(
        out, name, kind, {"type": "osm", "file": str(osm)}, seed, lambda _f: net, duration_s, holdout, drivers=drivers
    )


def _sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def holdout_names(data_dir: Path | None = None) -> set[str]:
    """The scenario names the holdout catalogue builds (never names of training scenarios)."""
    data = (data_dir or default_data_dir()) / "holdout"
    names = {_osm_name(f) for f in (data / "osm").glob("*.osm*")}
    if (data / "sumo").is_dir():
        names |= {"sumo-" + p.name for p in (data / "sumo").iterdir() if p.is_dir()}
    return names


def _refuse_holdout_copies(osm: Sequence[Path], data: Path) -> None:
    """A holdout extract copied elsewhere is still holdout: refuse it by name and by content."""
    held = sorted((data / "holdout" / "osm").glob("*.osm*"))
    names = holdout_names(data)
    digests = {_sha256(f): f for f in held}
    for f in osm:
        if _osm_name(Path(f)) in names:
            raise ValueError(f"{f}: its scenario name {_osm_name(Path(f))} is a holdout network's (evaluation only)")
        twin = digests.get(_sha256(Path(f)))
        if twin is not None:
            raise ValueError(f"{f} has the same bytes as the holdout extract {twin}: evaluation only")


def _ready_scenario(
    out: Path,
    folder: Path,
    seed: int,
    duration_s: float,
    holdout: bool = False,
    kind: str = "urban",
    drivers: demand.DriverHeterogeneity | None = None,
) -> Scenario:
    nets = sorted(folder.glob("*.net.xml"))
    routes = sorted(folder.glob("*.rou.xml"))
    if not nets:
        raise FileNotFoundError(f"{folder}: no .net.xml")
    name = "sumo-" + folder.name

    def od(_net: Path) -> list[tuple[str, str]]:
        return _trip_od_pairs(routes[0], nets[0]) if routes else []

    def walkable(f: Path) -> Path:
        # The shipped networks have almost no sidewalks and no crossings; persons need both.
        return netgen.add_walkways(nets[0], f / f"{name}.net.xml")

    return _write_scenario(
        out,
        name,
        kind,
        {"type": "sumo", "folder": str(folder), "original_routes": [str(r) for r in routes]},
        seed,
        walkable,
        duration_s,
        holdout,
        od_pairs=od,
        drivers=drivers,
    )


def build_catalogue(
    out: Path,
    seed: int = 0,
    osm_files: Sequence[Path] | None = None,
    data_dir: Path | None = None,
    duration_s: float = 3600.0,
    only: Sequence[str] | None = None,
    progress: Callable[[str], None] | None = None,
    drivers: demand.DriverHeterogeneity | None = DRIVERS,
) -> list[Scenario]:
    """Build the training catalogue (never anything under data/holdout/, nor a copy of it)."""
    data = data_dir or default_data_dir()
    out.mkdir(parents=True, exist_ok=True)
    holdout_root = (data / "holdout").resolve()
    osm = list(osm_files) if osm_files is not None else sorted((data / "osm").glob("*.osm*"))
    for f in osm:
        if holdout_root in Path(f).resolve().parents:
            raise ValueError(f"{f} is holdout data: build it with --holdout, never into a training catalogue")
    _refuse_holdout_copies(osm, data)
    jobs: list[tuple[str, Callable[[], Scenario]]] = []
    for spec in netgen.GENERATED.values():
        jobs.append(
            (
                spec.name,
                partial(
                    _write_scenario,
                    out,
                    spec.name,
                    spec.kind,
                    {"type": "generated", "description": spec.description},
                    seed,
                    partial(_build_generated, spec),
                    duration_s,
                    drivers=drivers,
                ),
            )
        )
    jobs.append(
        (
            "gen-grid-3x3",
            partial(
                _write_scenario,
                out,
                "gen-grid-3x3",
                "urban",
                {"type": "generated", "description": "3x3 urban grid, signalised (netgenerate)"},
                seed,
                partial(netgen.build_grid, "gen-grid-3x3"),
                duration_s,
                drivers=drivers,
            ),
        )
    )
    for f in osm:
        jobs.append((_osm_name(Path(f)), partial(_osm_scenario, out, Path(f), seed, duration_s, drivers=drivers)))
    if (data / "sumo").is_dir():
        for folder in sorted(p for p in (data / "sumo").iterdir() if p.is_dir()):
            jobs.append(
                ("sumo-" + folder.name, partial(_ready_scenario, out, folder, seed, duration_s, drivers=drivers))
            )
    built = []
    for name, job in jobs:
        if only and name not in only:
            continue
        built.append(job())
        if progress:
            progress(name)
    return built


def build_holdout_catalogue(
    out: Path,
    seed: int = 0,
    data_dir: Path | None = None,
    duration_s: float = 3600.0,
    progress: Callable[[str], None] | None = None,
    drivers: demand.DriverHeterogeneity | None = DRIVERS,
) -> list[Scenario]:
    """The evaluation-only catalogue from data/holdout/ (OSM extracts and SUMO scenarios)."""
    data = (data_dir or default_data_dir()) / "holdout"
    out.mkdir(parents=True, exist_ok=True)
    built = []
    for f in sorted((data / "osm").glob("*.osm*")):
        built.append(_osm_scenario(out, f, seed, duration_s, holdout=True, drivers=drivers))
        if progress:
            progress(_osm_name(f))
    for folder in sorted(p for p in (data / "sumo").iterdir() if p.is_dir()) if (data / "sumo").is_dir() else []:
        kind = _osm_kind(sorted(folder.glob("*.net.xml"))[0])
        built.append(_ready_scenario(out, folder, seed, duration_s, holdout=True, kind=kind, drivers=drivers))
        if progress:
            progress("sumo-" + folder.name)
    return built


def load_scenarios(root: Path, names: Sequence[str] | None = None) -> list[Scenario]:
    """The scenarios under `root` (folders with a scenario.json), optionally only `names`."""
    found = []
    for meta_file in sorted(Path(root).glob("*/scenario.json")):
        meta = json.loads(meta_file.read_text())
        if names and meta["name"] not in names:
            continue
        found.append(Scenario(meta["name"], meta_file.parent, meta))
    if names:
        missing = sorted(set(names) - {s.name for s in found})
        if missing:
            raise FileNotFoundError(f"{root}: no scenario named {missing}")
    return found
