"""`pora plan run | evaluate`: the sampling planner in the loop, against a running `pora serve`."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Any

from service.contract.errors import BadInput

__all__ = ["register"]

DRIVER_CHOICES = ["pora", "ttc1", "ttc2", "density", "sumo"]


def _fail(field: str, message: str) -> BadInput:
    """Refused input naming its option; `pora` prints it and exits 2 (the one CLI convention)."""
    return BadInput(f"{field}: {message}")


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenarios", type=Path, required=True, help="a catalogue of `pora sim scenarios`")
    p.add_argument(
        "--server",
        default="127.0.0.1:50051",
        help="the server's gRPC address HOST:PORT (default 127.0.0.1:50051), or several with commas: unary calls "
        "go to each in turn, an episode's PORA stream to one of them (episodes rotate)",
    )
    p.add_argument("--api-key", default=None)
    p.add_argument("--decision-hz", type=float, default=10.0, help="decisions per second (default 10)")
    p.add_argument(
        "--timing",
        choices=["wall", "lockstep"],
        default="wall",
        help="wall (default): an answer later than one cycle is a miss and the previous plan is kept; "
        "lockstep: SUMO waits for every answer and late ones count as overruns (episodes repeat exactly)",
    )
    p.add_argument("--warmup-s", type=float, default=60.0, help="simulated s of traffic before the AV enters")
    p.add_argument("--max-episode-s", type=float, default=40.0, help="simulated s from the AV's entry")
    p.add_argument("--w-risk", type=float, default=1.0, help="the cost's risk weight (default 1)")
    p.add_argument("--w-progress", type=float, default=1.0)
    p.add_argument("--w-comfort", type=float, default=0.1)
    p.add_argument(
        "--predictor",
        default=None,
        help="the served predictor PORA's and density's heatmaps come from, by name (GET /models lists them: "
        "learned, kinematic, fitted-prior when the store has one); default: the server's",
    )


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "plan",
        help="a sampling planner that drives a SUMO car through the server at 10 Hz",
        description="At each decision the planner builds a Frenet lattice on the AV's route (5 target speeds x "
        "lane keep, two in-lane nudges and the adjacent lanes x 3 durations, 3 s at 0.1 s, plus an emergency "
        "stop: 46 to 76 candidates), scores it through the server (PORA over the StreamScores stream with "
        "latest_only; TTC-1, TTC-2, density over ScoreSurrogates), and follows the cheapest: "
        "w_risk*risk + w_progress*(1 - progress/progress_max) + w_comfort*comfort, off-road and infeasible "
        "excluded. Start `pora serve` first.",
    )
    psub = p.add_subparsers(dest="plan_command", metavar="COMMAND", required=True)

    r = psub.add_parser(
        "run",
        help="one episode, printed as a row and optionally drawn",
        description="Drive one episode and print its row (collisions, conflicts, route completion, decision "
        "times, misses). --png draws a decision close up (heatmaps, candidates coloured by risk, the chosen one), "
        "the K heatmap frames and the AV's path.",
    )
    _common(r)
    r.add_argument("--scenario", required=True, help="a folder name in --scenarios, e.g. gen-signalised-4way")
    r.add_argument("--metric", choices=DRIVER_CHOICES, required=True, help="the risk metric, or sumo (SUMO's driver)")
    r.add_argument("--level", default="free", choices=["low", "free", "congested"])
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--png", type=Path, default=None, help="write the picture here")
    r.add_argument("--at", type=float, default=None, help="draw the decision nearest this time (s from the entry)")
    r.add_argument("--json", type=Path, default=None, help="write the row as JSON here")
    add_beta_arg(r)
    r.set_defaults(func=_run)

    from sim_client.planner import evaluate_cli

    evaluate_cli.register(psub, _common)


def add_beta_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--beta",
        type=float,
        default=None,
        help="PORA's Cox coefficient sent with every request (default: the served model's calibrated one, "
        "GET /models default_beta); fix it to compare models calibrated differently",
    )


def planner_config(args: argparse.Namespace, scenario_dir: Path, driver: str, level: str, seed: int) -> Any:
    from sim_client.planner.cost import CostWeights
    from sim_client.planner.loop import PlannerConfig, as_driver

    dt = 1.0 / args.decision_hz
    return PlannerConfig(
        scenario_dir,
        level=level,
        driver=as_driver(driver),
        grpc_target=args.server,
        api_key=args.api_key,
        seed=seed,
        decision_dt_s=dt,
        timing=args.timing,
        warmup_s=args.warmup_s,
        max_episode_s=args.max_episode_s,
        weights=CostWeights(w_risk=args.w_risk, w_progress=args.w_progress, w_comfort=args.w_comfort),
        predictor=args.predictor,
        pora_beta=getattr(args, "beta", None),  # plan run / evaluate; the beta study sets its own
    )


def check_common(args: argparse.Namespace) -> int:
    """0, or 2 after naming the field that is wrong."""
    if not args.scenarios.is_dir():
        raise _fail("--scenarios", f"{args.scenarios} is not a folder")
    hz = args.decision_hz
    if not (0 < hz <= 10) or abs(round(10.0 / hz) * hz - 10.0) > 1e-6:
        raise _fail("--decision-hz", "must divide SUMO's 10 steps per second (10, 5, 2.5, 2, 1, ...)")
    if args.max_episode_s <= 0 or args.warmup_s < 0:
        raise _fail("--max-episode-s/--warmup-s", "must be positive")
    if args.w_risk < 0 or args.w_progress < 0 or args.w_comfort < 0:
        raise _fail("--w-risk/--w-progress/--w-comfort", "weights must be >= 0")
    bad = [a for a in args.server.split(",") if ":" not in a.strip()]
    if bad or not args.server.strip(","):
        raise _fail("--server", f"{args.server!r} is not HOST:PORT (the gRPC address) or several with commas")
    return 0


def _run(args: argparse.Namespace) -> int:
    code = check_common(args)
    if code:
        return code
    scen = args.scenarios / args.scenario
    if not (scen / "scenario.json").exists():
        names = sorted(p.name for p in args.scenarios.iterdir() if (p / "scenario.json").exists())
        raise _fail("--scenario", f"no scenario {args.scenario!r} in {args.scenarios} (have: {', '.join(names)})")
    if not (scen / f"{args.level}.rou.xml").exists():
        raise _fail("--level", f"{scen.name} has no demand level {args.level!r}")
    from sim_client.planner.loop import run_episode

    cfg = planner_config(args, scen, args.metric, args.level, args.seed)
    cfg = dataclasses.replace(cfg, keep_decisions=args.png is not None)
    run = run_episode(cfg)
    row = dataclasses.asdict(run.result)
    for k, v in row.items():
        print(f"{k:>18}: {v:.3f}" if isinstance(v, float) else f"{k:>18}: {v}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(row, indent=1, default=float) + "\n")
    if args.png is not None:
        if args.metric == "sumo" or not run.decisions:
            raise _fail("--png", "SUMO's driver makes no decisions to draw")
        _draw(args, run, cfg)
        print(f"picture: {args.png}")
    return 0


def _draw(args: argparse.Namespace, run: Any, cfg: Any) -> None:
    import numpy as np

    from service.contract.grpc_stubs import pora_pb2 as pb
    from sim_client.planner.figure import pick_decision, plot_episode
    from sim_client.planner.transport import PlannerTransport, scene_bytes

    if args.at is not None:
        t0 = run.decisions[0].time_s
        index = int(np.argmin([abs(d.time_s - t0 - args.at) for d in run.decisions]))
    else:
        index = pick_decision(run)
    tr = PlannerTransport(cfg.grpc_target, cfg.api_key)
    try:
        scene = pb.Scene.FromString(scene_bytes(run.decisions[index].scene_json))
        req = pb.HeatmapsRequest(scene=scene, encoding="raw-f32", predictor=cfg.predictor)  # the planner's heatmaps
        hm = tr.heatmaps(req, timeout=30.0)
    finally:
        tr.close()
    from sim_client.sumo_map import NetMap

    net = next(iter(sorted(cfg.scenario_dir.glob("*.net.xml"))))
    lo, hi = run.trace[:, 1:3].min(axis=0) - 40.0, run.trace[:, 1:3].max(axis=0) + 40.0
    route_map = json.loads(NetMap(net).spec_map_json(np.concatenate([lo, hi])))
    title = (
        f"planner with {args.metric} risk (w_risk {cfg.weights.w_risk:g}) in {cfg.scenario_dir.name}, "
        f"{cfg.level} demand, seed {cfg.seed}"
    )
    plot_episode(run, hm, index, args.png, title, route_map)
