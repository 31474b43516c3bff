"""`pora sim`: the scenario catalogue, datasets, sumo2argo and Monte Carlo ground truth."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

from service.contract.errors import BadInput
from sim_client.cli_common import add_episode_limit, guard, levels, positive_float, positive_int
from sim_client.demand import LEVELS

__all__ = ["register"]


# ----------------------------------------------------------------------------- scenarios


def _scenarios(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from sim_client.scenarios import build_catalogue, build_holdout_catalogue

    for f in args.osm or []:
        if not Path(f).is_file():
            raise BadInput(f"--osm {f}: no such file")
    data = Path(args.data) if args.data else None
    bar = tqdm(desc="scenarios", unit="scenario", dynamic_ncols=True)

    def tick(name: str) -> None:  # called as each scenario is done
        bar.set_postfix_str(name)
        bar.update(1)

    if args.holdout:
        if args.osm:
            raise BadInput("--holdout builds from data/holdout/ only; do not combine it with --osm")
        built = build_holdout_catalogue(Path(args.out), args.seed, data, args.duration, progress=tick)
    else:
        built = build_catalogue(
            Path(args.out),
            args.seed,
            [Path(f) for f in args.osm] if args.osm else None,
            data,
            args.duration,
            only=args.only,
            progress=tick,
        )
    bar.close()
    if args.stress:
        from sim_client.stress import StressSpec, stress_catalogue

        stress_catalogue(built, StressSpec(args.stress, args.severity, args.frequency, args.seed))
        print(f"stressed: {','.join(args.stress)} at severity {args.severity}, frequency {args.frequency}")
    print(
        f"{'scenario':34} {'kind':8} {'low':>6} {'free':>6} {'cong.':>6} {'lanes':>6} {'tls':>4} "
        f"{'bikes':>6} {'walks':>6}"
    )
    for s in built:
        lv = s.meta["levels"]
        net = s.meta["network"]
        # bicycles and persons at the free level (older catalogues have neither key)
        print(
            f"{s.name:34} {s.kind:8} {lv['low']['vehicles']:6d} {lv['free']['vehicles']:6d} "
            f"{lv['congested']['vehicles']:6d} {net['lanes']:6d} {net['traffic_lights']:4d} "
            f"{lv['free'].get('bicycles', 0):6d} {lv['free'].get('persons', 0):6d}"
        )
    print(f"{len(built)} scenarios in {args.out}" + (" (HOLDOUT: evaluation only)" if args.holdout else ""))
    return 0


# ----------------------------------------------------------------------------- dataset


def _dataset(args: argparse.Namespace) -> int:
    from sim_client.dataset import DatasetConfig, build_dataset
    from sim_client.scenarios import load_scenarios

    root = Path(args.scenarios)
    if not root.is_dir():
        raise BadInput(f"--scenarios {root}: no such folder (build one with `pora sim scenarios`)")
    scenarios = load_scenarios(root, args.only)
    if not scenarios:
        raise BadInput(f"--scenarios {root}: no scenario folders (scenario.json) in it")
    workers = args.workers or 1
    cfg = DatasetConfig(
        samples=args.samples,
        levels=args.levels,
        seed=args.seed,
        workers=workers,
        stride_s=args.stride,
        focal_per_window=args.focal_per_window,
        max_sim_s=args.max_sim,
        chunk_samples=args.chunk,
    )
    manifest = build_dataset(
        scenarios, Path(args.out), cfg, progress_bar=not args.quiet, executor=args.executor, address=args.address
    )
    print(
        f"{manifest['samples_total']} samples in {args.out}; triggers {manifest['triggers']}; "
        f"content hash {manifest['content_hash'][:16]}"
    )
    short = [j for j in manifest["jobs"] if j["shortfall"]]
    for j in short:
        print(
            f"  note: {j['key']} produced {j['produced']} "
            f"(short by {j['shortfall']}: its demand, or its chunk's slice of it, ran out)"
        )
    return 0


# ----------------------------------------------------------------------------- sumo2argo


def _sumo2argo(args: argparse.Namespace) -> int:
    from sim_client.sumo2argo import convert

    for opt, p in (("--net", args.net), ("--fcd", args.fcd)):
        if not Path(p).is_file():
            raise BadInput(f"{opt} {p}: no such file")
    samples = convert(
        Path(args.net),
        Path(args.fcd),
        Path(args.out),
        window_s=args.window,
        stride_s=args.stride,
        focal_per_window=args.focal_per_window,
        route_files=[Path(r) for r in args.routes or []],
        name=args.name,
    )
    (Path(args.out) / "sumo2argo.json").write_text(
        json.dumps({"net": args.net, "fcd": args.fcd, "samples": samples}, indent=1) + "\n"
    )
    print(f"{len(samples)} samples in {args.out}")
    return 0


# ----------------------------------------------------------------------------- monte carlo


def _montecarlo(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from sim_client.monte_carlo import monte_carlo_for_samples

    ds = Path(args.dataset)
    if not (ds / "manifest.json").is_file():
        raise BadInput(f"--dataset {ds}: no manifest.json (build one with `pora sim dataset`)")
    ids: list[str] = list(args.sample or [])
    if not ids:
        manifest: dict[str, Any] = json.loads((ds / "manifest.json").read_text())
        ids = [s["id"] for s in manifest["samples"][: args.first]]
    bar = tqdm(total=len(ids), desc="monte carlo", unit="sample", dynamic_ncols=True)

    def done(path: Path) -> None:
        bar.update(1)
        bar.set_postfix_str(path.parent.name[-40:])

    monte_carlo_for_samples(ds, ids, rollouts=args.rollouts, seed=args.seed, progress=done)
    bar.close()
    print(f"mc_heatmaps.npz written beside {len(ids)} samples in {ds}")
    return 0


# ----------------------------------------------------------------------------- evaluate


def _evaluate_fixed_policy(args: argparse.Namespace) -> int:
    from sim_client.rl_cli import evaluate  # the fixed-policy evaluation writes the RL tables

    args.controllers = [f"{args.policy}={args.policy}"]
    args.observation = "state"  # a fixed policy ignores its observation; no encoder needed
    return evaluate(args)


# ----------------------------------------------------------------------------- parser


def register(subparsers: Any) -> None:
    sim = subparsers.add_parser(
        "sim",
        help="SUMO scenarios, datasets, sumo2argo and Monte Carlo ground truth",
        description="The simulation platform on Eclipse SUMO (libsumo). See docs/sim_platform.md.",
    )
    sub = sim.add_subparsers(dest="sim_command", metavar="SIMCOMMAND")
    sim.set_defaults(func=lambda _a: (sim.print_help(), 2)[1])

    p = sub.add_parser(
        "scenarios",
        help="build the scenario catalogue (networks + 3 demand levels)",
        description="Write one folder per scenario: <name>.net.xml, low/free/congested.rou.xml "
        "and scenario.json. Generated networks (netconvert), OpenStreetMap imports "
        "and the ready SUMO scenarios. With --holdout, only data/holdout/ "
        "(evaluation only, never for training).",
    )
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--seed", type=int, default=0, help="seed for routes, departures and vehicle types (default 0)")
    p.add_argument(
        "--osm", nargs="+", metavar="FILE", help="OpenStreetMap extracts to import (default: every file in data/osm/)"
    )
    p.add_argument("--data", help="the reference-data folder (default $PORA_DATA_DIR or ../shared/data)")
    p.add_argument("--duration", type=positive_float, default=3600.0, help="demand duration in s (default 3600)")
    p.add_argument("--only", nargs="+", metavar="NAME", help="build only these scenarios")
    p.add_argument(
        "--holdout", action="store_true", help="build the separate evaluation-only catalogue from data/holdout/"
    )
    from sim_client.study.cli import add_stress_args  # the stress families are shared with `pora study`

    add_stress_args(p)
    p.set_defaults(func=guard(_scenarios))

    p = sub.add_parser(
        "dataset",
        help="cut trigger-point samples (Argoverse 2 layout) from simulations",
        description="Simulate every (scenario, level) and write 11 s samples (5 s observed, "
        "6 s future, 10 Hz) around focal vehicles written as the AV track, in the "
        "Argoverse 2 layout, plus manifest.json. Resumable: finished jobs are kept.",
    )
    p.add_argument("--scenarios", required=True, help="a catalogue folder from `pora sim scenarios`")
    p.add_argument("--out", required=True, help="output folder (keep datasets out of git)")
    p.add_argument("--samples", required=True, type=positive_int, help="samples in total (split over jobs)")
    p.add_argument("--levels", type=levels, default=LEVELS, help="comma list of low,free,congested (default all)")
    p.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    p.add_argument(
        "--workers",
        type=positive_int,
        default=min(2, os.cpu_count() or 1),
        help="parallel simulations (processes; default min(2, cores))",
    )
    p.add_argument("--only", nargs="+", metavar="NAME", help="use only these scenarios")
    p.add_argument(
        "--stride",
        type=positive_float,
        default=2.0,
        help="seconds between windows (default 2: consecutive windows share 9 of 11 s)",
    )
    p.add_argument("--focal-per-window", type=positive_int, default=3, help="focal vehicles per window (default 3)")
    p.add_argument("--max-sim", type=positive_float, default=3600.0, help="simulated seconds per job at most")
    p.add_argument(
        "--chunk",
        type=positive_int,
        default=400,
        help="samples per job at most: a larger share of a (scenario, level) is split over slices of its "
        "demand, each a resumable job (default 400)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "--executor",
        choices=["local", "ray"],
        default="local",
        help="local processes (default) or Ray tasks; the same seed gives the same samples",
    )
    p.add_argument("--address", help="with --executor ray: an existing cluster's address (default: start one)")
    p.set_defaults(func=guard(_dataset))

    p = sub.add_parser(
        "sumo2argo",
        help="convert SUMO FCD output into the Argoverse 2 layout",
        description="Slide an 11 s window over a 10 Hz fcd-output file and write Argoverse 2 "
        "samples (as `pora sim dataset` does).",
    )
    p.add_argument("--net", required=True, help="the .net.xml the FCD was recorded on")
    p.add_argument("--fcd", required=True, help="fcd-output XML recorded every 0.1 s")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--window", type=positive_float, default=11.0, help="window length in s (must be 11)")
    p.add_argument("--stride", type=positive_float, default=1.0, help="seconds between windows (default 1)")
    p.add_argument("--routes", nargs="+", metavar="FILE", help="route files with the vTypes (footprints, classes)")
    p.add_argument("--focal-per-window", type=positive_int, default=1, help="focal vehicles per window")
    p.add_argument("--name", help="scenario name in the sample ids (default: the FCD file's name)")
    p.set_defaults(func=guard(_sumo2argo))

    p = sub.add_parser(
        "montecarlo",
        help="Monte Carlo occupancy frequencies beside dataset samples",
        description="Re-simulate a sample's run to its t0, save the state, and write "
        "mc_heatmaps.npz (per-cell frequencies over N rollouts) beside it.",
    )
    p.add_argument("--dataset", required=True, help="a dataset folder from `pora sim dataset`")
    p.add_argument("--sample", nargs="+", metavar="ID", help="sample ids (default: the first --first samples)")
    p.add_argument("--first", type=positive_int, default=1, help="without --sample: this many samples")
    p.add_argument("--rollouts", type=positive_int, default=16, help="rollouts per sample (default 16)")
    p.add_argument("--seed", type=int, default=0, help="seed of the rollouts' seeds")
    p.set_defaults(func=guard(_montecarlo))

    # `pora sim evaluate`: score a scenario set with a fixed driving policy, no training needed.
    e = sub.add_parser(
        "evaluate",
        help="Monte Carlo evaluation of a fixed driving policy (SUMO's own driver as the AV)",
        description="Runs --episodes seeded episodes per scenario and level with SUMO's driver model (or the "
        "route-following cruise policy) driving the AV and writes the same tables as `pora rl evaluate`: "
        "conflicts per episode (TTC-2 < 2 s from the server), returns, collisions, route completion and mean speed "
        "with 95 % intervals.",
    )
    e.add_argument("--policy", choices=["sumo", "cruise"], default="sumo")
    e.add_argument("--scenarios", type=Path, required=True, nargs="+")
    e.add_argument("--levels", default="low,free,congested")
    e.add_argument("--episodes", type=int, default=10)
    e.add_argument("--seed", type=int, default=1000)
    e.add_argument("--server", default="http://127.0.0.1:8000", help="base URL(s), comma-separated")
    e.add_argument("--api-key", default=None)
    e.add_argument("--out", type=Path, default=Path("runs/sim-eval"))
    e.add_argument("--executor", choices=["local", "ray"], default="local")
    e.add_argument("--address", default=None)
    e.add_argument("--workers", type=int, default=1)
    e.add_argument("--warmup-s", type=float, default=60.0)
    from sim_client.rl_cli import add_evaluation_stress

    add_evaluation_stress(e)
    add_episode_limit(e)
    e.set_defaults(func=_evaluate_fixed_policy)
