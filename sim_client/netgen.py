"""SUMO networks: generated ones (plain node/edge XML through netconvert) and OpenStreetMap imports.

Every network is built with the SUMO binaries of the `eclipse-sumo` package; nothing needs a
system install. Generated networks have no turnarounds and (urban ones) guessed sidewalks and
crossings, so the map carries pedestrian crossings.
"""

from __future__ import annotations

import os
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import sumo

__all__ = ["GENERATED", "NetSpec", "build_generated", "import_osm", "sumo_binary"]


def sumo_binary(name: str) -> str:
    """Path of a SUMO binary (netconvert, sumo, ...) from the eclipse-sumo wheel."""
    return os.path.join(sumo.SUMO_HOME, "bin", name)


@dataclass(frozen=True)
class NetSpec:
    """A generated network: nodes (id, x, y, type), edges (id, from, to, lanes, speed m/s[, shape])."""

    name: str
    kind: str  # "urban" or "highway"
    description: str
    nodes: tuple[tuple[str, float, float, str], ...]
    edges: tuple[tuple[str, str, str, int, float], ...]
    urban: bool = True


def _arms(
    centre_type: str,
    lanes_main: int,
    lanes_minor: int,
    arm: float,
    speed: float,
    directions: Sequence[str] = ("n", "e", "s", "w"),
) -> tuple[tuple, tuple]:
    pos = {"n": (0.0, arm), "e": (arm, 0.0), "s": (0.0, -arm), "w": (-arm, 0.0)}
    nodes = [("c", 0.0, 0.0, centre_type)] + [(d, *pos[d], "priority") for d in directions]
    edges = []
    for d in directions:
        lanes = lanes_main if d in ("e", "w") else lanes_minor
        edges.append((f"{d}_in", d, "c", lanes, speed))
        edges.append((f"{d}_out", "c", d, lanes, speed))
    return tuple(nodes), tuple(edges)


def _catalogue() -> dict[str, NetSpec]:
    sig_nodes, sig_edges = _arms("traffic_light", 2, 2, 250.0, 13.89)
    pri_nodes, pri_edges = _arms("priority", 2, 1, 250.0, 13.89)
    t_nodes, t_edges = _arms("priority", 1, 1, 250.0, 13.89, directions=("e", "s", "w"))
    hwy_nodes = (("a", -1500.0, 0.0, "priority"), ("m", 0.0, 40.0, "priority"), ("b", 1500.0, 0.0, "priority"))
    hwy_edges = (
        ("hw1", "a", "m", 3, 33.33),
        ("hw2", "m", "b", 3, 33.33),
        ("hw1r", "m", "a", 3, 33.33),
        ("hw2r", "b", "m", 3, 33.33),
    )
    ramp_nodes = (
        ("a", -1200.0, 0.0, "priority"),
        ("r", -700.0, -120.0, "priority"),
        ("m", 0.0, 0.0, "priority"),
        ("n", 250.0, 0.0, "priority"),
        ("b", 1500.0, 0.0, "priority"),
    )
    ramp_edges = (
        ("main_in", "a", "m", 2, 33.33),
        ("ramp", "r", "m", 1, 22.22),
        ("accel", "m", "n", 3, 33.33),
        ("main_out", "n", "b", 2, 33.33),
    )
    return {
        "gen-signalised-4way": NetSpec(
            "gen-signalised-4way",
            "urban",
            "four-way intersection with traffic lights, 2 lanes per approach",
            sig_nodes,
            sig_edges,
        ),
        "gen-priority-4way": NetSpec(
            "gen-priority-4way",
            "urban",
            "four-way priority intersection, 2-lane main road, 1-lane minor road",
            pri_nodes,
            pri_edges,
        ),
        "gen-t-junction": NetSpec("gen-t-junction", "urban", "T-junction, priority road east-west", t_nodes, t_edges),
        "gen-highway-3lane": NetSpec(
            "gen-highway-3lane",
            "highway",
            "3-lane dual carriageway, 3 km, slight bend",
            hwy_nodes,
            hwy_edges,
            urban=False,
        ),
        "gen-onramp-merge": NetSpec(
            "gen-onramp-merge",
            "highway",
            "2-lane highway with an on-ramp and a 250 m acceleration lane",
            ramp_nodes,
            ramp_edges,
            urban=False,
        ),
    }


GENERATED: dict[str, NetSpec] = _catalogue()


def _run(cmd: list[str]) -> None:
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise RuntimeError(f"{Path(cmd[0]).name} failed ({res.returncode}): {res.stderr.strip()[-2000:]}")


def build_generated(spec: NetSpec, out_dir: Path) -> Path:
    """Write the node/edge XML of `spec` into `out_dir` and netconvert it; returns the .net.xml."""
    out_dir.mkdir(parents=True, exist_ok=True)
    nod = out_dir / "plain.nod.xml"
    edg = out_dir / "plain.edg.xml"
    nod.write_text(
        "<nodes>\n"
        + "".join(f'  <node id="{n}" x="{x:.2f}" y="{y:.2f}" type="{t}"/>\n' for n, x, y, t in spec.nodes)
        + "</nodes>\n"
    )
    edg.write_text(
        "<edges>\n"
        + "".join(
            f'  <edge id="{e}" from="{a}" to="{b}" numLanes="{n}" speed="{v:.2f}" priority="{n}"/>\n'
            for e, a, b, n, v in spec.edges
        )
        + "</edges>\n"
    )
    net = out_dir / f"{spec.name}.net.xml"
    cmd = [
        sumo_binary("netconvert"),
        "-n",
        str(nod),
        "-e",
        str(edg),
        "-o",
        str(net),
        "--no-turnarounds",
        "true",
        "--lefthand",
        "false",
        "--no-warnings",
        "true",
    ]
    if spec.urban:
        cmd += ["--sidewalks.guess", "true", "--crossings.guess", "true"]
    _run(cmd)
    return net


def build_grid(name: str, out_dir: Path, number: int = 3, length: float = 150.0) -> Path:
    """An urban grid (netgenerate) with guessed traffic lights: many junction approaches."""
    out_dir.mkdir(parents=True, exist_ok=True)
    net = out_dir / f"{name}.net.xml"
    _run(
        [
            sumo_binary("netgenerate"),
            "--grid",
            "--grid.number",
            str(number),
            "--grid.length",
            str(length),
            "--grid.attach-length",
            "100",
            "--default.lanenumber",
            "1",
            "--default.speed",
            "13.89",
            "--default-junction-type",
            "traffic_light",
            "--no-turnarounds",
            "true",
            "--sidewalks.guess",
            "true",
            "--crossings.guess",
            "true",
            "-o",
            str(net),
            "--no-warnings",
            "true",
        ]
    )
    return net


# The import flags of data/README.md (checked with eclipse-sumo 1.28.0).
OSM_FLAGS = (
    "--tls.guess-signals",
    "true",
    "--junctions.join",
    "true",
    "--geometry.remove",
    "true",
    "--ramps.guess",
    "true",
)


# Sidewalks and crossings where a street would have them (netconvert's guess: edges between
# 5.8 and 13.89 m/s, so no motorway), and OSM's cycleways as bicycle lanes: persons and
# bicycles of the demand need somewhere to go.
WALKWAY_FLAGS = ("--sidewalks.guess", "true", "--crossings.guess", "true")


def add_walkways(net_file: Path, out_file: Path) -> Path:
    """A copy of a ready network with guessed sidewalks and crossings (edge ids unchanged)."""
    out_file.parent.mkdir(parents=True, exist_ok=True)
    _run(
        [
            sumo_binary("netconvert"),
            "-s",
            str(net_file),
            *WALKWAY_FLAGS,
            "-o",
            str(out_file),
            "--no-warnings",
            "true",
        ]
    )
    return out_file


def import_osm(osm_file: Path, out_dir: Path, name: str) -> Path:
    """netconvert an OpenStreetMap extract (plain or .gz) into `out_dir/name.net.xml`."""
    out_dir.mkdir(parents=True, exist_ok=True)
    net = out_dir / f"{name}.net.xml"
    _run(
        [
            sumo_binary("netconvert"),
            "--osm-files",
            str(osm_file),
            *OSM_FLAGS,
            *WALKWAY_FLAGS,
            "--osm.bike-access",
            "true",
            "--no-turnarounds",
            "true",
            "--remove-edges.isolated",
            "true",
            "--keep-edges.components",
            "1",
            "-o",
            str(net),
            "--no-warnings",
            "true",
        ]
    )
    return net
