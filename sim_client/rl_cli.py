"""`pora rl train | evaluate | curves`: PPO controllers against the server, Monte Carlo evaluation.

`evaluate` also runs `pora sim evaluate` (a fixed driving policy through the same tables)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from service.contract.errors import BadInput
from sim_client.cli_common import (
    ENT_COEF_HELP,
    MAX_ACCEL_HELP,
    MAX_DECEL_HELP,
    OBSERVATION_CHOICES,
    SCENARIO_CHOICE_HELP,
    SCENARIO_CHOICES,
    SPEED_CAP_HELP,
    add_episode_limit,
    non_negative_float,
    positive_float,
    unit,
)

__all__ = ["add_evaluation_stress", "evaluate", "register"]


def add_evaluation_stress(e: argparse.ArgumentParser) -> None:
    """--stress, --severity, --frequency of an evaluation (`pora rl evaluate`, `pora sim evaluate`)."""
    e.add_argument(
        "--stress",
        default="none",
        help="comma list of traffic to evaluate in: none (the plain demand), braking, cutin, violation, "
        "pedestrian (docs/sim_platform.md, Stress families); results.md adds a stress-family table",
    )
    e.add_argument("--severity", type=unit("--severity"), nargs="+", default=[0.8], help="stress severities in [0, 1]")
    e.add_argument(
        "--frequency", type=unit("--frequency"), default=0.1, help="share of vehicles acting out a family, in [0, 1]"
    )


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "rl",
        help="train and evaluate PPO controllers against the server",
        description="Controllers drive an AV in SUMO scenarios; their reward's risk term comes from a running "
        "`pora serve` (start it first). Everything here talks to the server over the network.",
    )
    rsub = p.add_subparsers(dest="rl_command", metavar="COMMAND", required=True)

    t = rsub.add_parser(
        "train",
        help="train (or resume) a PPO controller for one risk metric",
        description="PPO (stable-baselines3) on the frozen encoder's latent plus the AV's state. "
        "Checkpoints every --checkpoint-every steps under OUT/checkpoints; rerunning the same "
        "command resumes from the latest one. Logs: OUT/logs/progress.csv, OUT/curves.csv.",
    )
    t.add_argument("--metric", choices=["pora", "ttc1", "ttc2", "density"], required=True)
    t.add_argument(
        "--scenarios",
        type=Path,
        required=True,
        nargs="+",
        help="catalogue folders (one scenario each) or a catalogue root holding several",
    )
    t.add_argument("--level", default="free", choices=["low", "free", "congested"])
    t.add_argument("--timesteps", type=int, default=20_000, help="decision steps (0.5 s each) in total")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument(
        "--server",
        default="http://127.0.0.1:8000",
        help="the PORA server's base URL, or several comma-separated (calls go round robin)",
    )
    t.add_argument("--api-key", default=None)
    t.add_argument("--out", type=Path, help="run folder (default runs/rl/<metric>-seed<seed>)")
    t.add_argument(
        "--observation",
        choices=OBSERVATION_CHOICES,
        default="latent",
        help="latent: the served encoder's latent (the paper); state: nearest vehicles (no encoder); "
        "+route: the own state also gives the route 10, 25 and 50 m ahead; +route+lead: and the lane's speed "
        "limit and the vehicle ahead along the route (gap, closing speed)",
    )
    t.add_argument("--speed-cap", type=positive_float, default=None, help=SPEED_CAP_HELP)
    t.add_argument("--scenario-choice", choices=SCENARIO_CHOICES, default="episodes", help=SCENARIO_CHOICE_HELP)
    t.add_argument("--ent-coef", type=non_negative_float, default=0.0, help=ENT_COEF_HELP)
    t.add_argument("--max-accel", type=positive_float, default=2.5, help=MAX_ACCEL_HELP)
    t.add_argument("--max-decel", type=positive_float, default=5.0, help=MAX_DECEL_HELP)
    t.add_argument(
        "--risk-weight",
        type=positive_float,
        default=1.0,
        help="gamma, the weight of the metric's risk per decision step (default 1; `pora rl study --risk-share` "
        "calibrates one per metric on SUMO's driver and writes it to OUT/risk_calibration.json)",
    )
    t.add_argument(
        "--no-normalize",
        action="store_true",
        help="train on the raw observations and rewards (default: SB3's VecNormalize on both, its statistics "
        "saved beside the model as vecnormalize.pkl and applied, frozen, wherever the model is evaluated)",
    )
    t.add_argument("--n-envs", type=int, default=1, help="parallel environments")
    t.add_argument(
        "--executor",
        choices=["local", "batched", "ray"],
        default="local",
        help="environments as local subprocesses (default), as subprocesses whose server calls the parent "
        "sends together (batched), or as Ray actors",
    )
    t.add_argument("--address", default=None, help="with --executor ray: an existing cluster (default: start one)")
    t.add_argument("--n-steps", type=int, default=256, help="rollout length per environment")
    t.add_argument("--checkpoint-every", type=int, default=2048)
    t.add_argument(
        "--check-episodes",
        type=int,
        default=1,
        help="check episodes of the trained controller per scenario, printed and kept in OUT/check.json: "
        "route completion and mean speed beside conflicts (0: none)",
    )
    t.add_argument("--warmup-s", type=float, default=60.0, help="simulated seconds before the AV enters")
    add_episode_limit(t)
    t.set_defaults(func=_train)

    e = rsub.add_parser(
        "evaluate",
        help="Monte Carlo evaluation of controllers in scenarios",
        description="Runs --episodes seeded episodes per controller, scenario and level and writes "
        "episodes.csv, summary.csv and results.md (the paper's layout, 95 % intervals, with route completion "
        "and mean speed beside the conflicts, so that a controller that stopped shows as one). A "
        "controller is NAME=PATH.zip (repeat a NAME to pool seeds), NAME=sumo (SUMO's own driver as the AV) "
        "or NAME=cruise.",
    )
    e.add_argument("--controllers", nargs="+", required=True, help="NAME=MODEL.zip | NAME=sumo | NAME=cruise")
    e.add_argument("--scenarios", type=Path, required=True, nargs="+")
    e.add_argument("--levels", default="free", help="comma-separated demand levels")
    e.add_argument("--episodes", type=int, default=10, help="episodes per controller, scenario and level")
    e.add_argument("--seed", type=int, default=1000, help="first episode seed (the same for every controller)")
    e.add_argument("--server", default="http://127.0.0.1:8000", help="base URL(s), comma-separated")
    e.add_argument("--api-key", default=None)
    e.add_argument(
        "--observation", choices=OBSERVATION_CHOICES, default="latent", help="as the controllers were trained"
    )
    e.add_argument("--out", type=Path, default=Path("runs/eval"))
    e.add_argument("--executor", choices=["local", "ray"], default="local")
    e.add_argument("--address", default=None, help="Ray cluster address (default: start a local one)")
    e.add_argument("--workers", type=int, default=1)
    e.add_argument("--warmup-s", type=float, default=60.0)
    add_evaluation_stress(e)
    add_episode_limit(e)
    e.set_defaults(func=evaluate)

    c = rsub.add_parser(
        "curves",
        help="learning curves (PNG) from training runs",
        description="Average return, minimum return and conflicts per epoch from each run's curves.csv.",
    )
    c.add_argument("runs", type=Path, nargs="+", help="run folders of `pora rl train`")
    c.add_argument("--out", type=Path, default=Path("learning_curves.png"))
    c.set_defaults(func=_curves)

    from sim_client.rl_study_cli import add_parser as add_study

    add_study(rsub)


def scenario_dirs(paths: list[Path]) -> list[Path]:
    """Catalogue folders: each path is one (has scenario.json) or a root of several."""
    out: list[Path] = []
    for p in paths:
        if (p / "scenario.json").exists():
            out.append(p)
        else:
            found = sorted(q.parent for q in p.glob("*/scenario.json"))
            if not found:
                raise BadInput(f"--scenarios {p} holds no scenario (no scenario.json)")
            out += found
    for p in out:
        if json.loads((p / "scenario.json").read_text()).get("holdout"):
            print(f"pora rl: note: {p.name} is a holdout scenario (evaluation only)", file=sys.stderr)
    return out


def _train(args: argparse.Namespace) -> int:
    from sim_client.env import RewardWeights
    from sim_client.rl import TrainConfig, train

    scen = scenario_dirs(args.scenarios)
    if any(json.loads((p / "scenario.json").read_text()).get("holdout") for p in scen):
        raise BadInput("--scenarios: refusing to train on holdout scenarios")
    out = args.out or Path("runs/rl") / f"{args.metric}-seed{args.seed}"
    cfg = TrainConfig(
        metric=args.metric,
        scenarios=scen,
        level=args.level,
        timesteps=args.timesteps,
        seed=args.seed,
        server_url=args.server,
        api_key=args.api_key,
        out_dir=out,
        observation=args.observation,
        normalize_observation=not args.no_normalize,
        normalize_reward=not args.no_normalize,
        weights=RewardWeights(gamma=args.risk_weight, speed_cap=args.speed_cap),
        scenario_choice=args.scenario_choice,
        ent_coef=args.ent_coef,
        max_accel_mps2=args.max_accel,
        max_decel_mps2=args.max_decel,
        n_envs=args.n_envs,
        executor=args.executor,
        ray_address=args.address,
        n_steps=args.n_steps,
        checkpoint_every=args.checkpoint_every,
        warmup_s=args.warmup_s,
        max_episode_s=args.max_episode_s,
    )
    final = train(cfg)
    result: dict[str, Any] = {"model": str(final), "curves": str(out / "curves.csv")}
    if args.check_episodes > 0:
        from dataclasses import asdict

        from sim_client.rl import check_episodes

        checks = [asdict(r) for r in check_episodes(final, cfg, args.check_episodes)]
        (out / "check.json").write_text(json.dumps(checks, indent=2) + "\n")
        for c in checks:
            print(
                f"pora rl: check {c['controller']} {c['scenario']} seed {c['seed']}: route completion "
                f"{c['route_completion']:.2f}, mean speed {c['mean_speed_mps']:.2f} m/s, arrived {c['arrived']}, "
                f"conflicts {c['conflicts']}, collision {c['collision']}, return {c['episode_return']:.2f}",
                file=sys.stderr,
            )
        result["check"] = str(out / "check.json")
    print(json.dumps(result))
    return 0


def _parse_controllers(specs: list[str]) -> list[tuple[str, str]]:
    """NAME=POLICY pairs; a NAME given several times (e.g. one per training seed) is pooled in the tables."""
    out = []
    for spec in specs:
        name, sep, policy = spec.partition("=")
        if not sep or not name:
            raise BadInput(f"--controllers {spec!r}: expected NAME=MODEL.zip, NAME=sumo or NAME=cruise")
        if policy not in ("sumo", "cruise") and not Path(policy).exists():
            raise BadInput(f"--controllers {spec!r}: no such model file")
        out.append((name, policy))
    return out


def evaluate(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from sim_client.evaluation import write_tables
    from sim_client.rl import EpisodeTask, evaluate_episodes
    from sim_client.stress import FAMILIES

    controllers = _parse_controllers(args.controllers)
    scen = scenario_dirs(args.scenarios)
    levels = [lv.strip() for lv in args.levels.split(",") if lv.strip()]
    names = [f.strip() for f in args.stress.split(",") if f.strip()]
    bad = [f for f in names if f != "none" and f not in FAMILIES]
    if bad or not names:
        raise BadInput(f"--stress: {args.stress!r}: families are none, {', '.join(FAMILIES)}")
    traffic = [(f, sev) for f in dict.fromkeys(names) for sev in ([0.0] if f == "none" else args.severity)]
    tasks = [
        EpisodeTask(
            controller=name,
            policy=policy,
            scenario_dir=str(s),
            level=lv,
            seed=args.seed + i,
            server_url=args.server,
            observation=args.observation,
            api_key=args.api_key,
            warmup_s=args.warmup_s,
            max_episode_s=args.max_episode_s,
            family=fam,
            severity=sev,
            frequency=args.frequency,
        )
        for name, policy in controllers
        for s in scen
        for lv in levels
        for fam, sev in traffic
        for i in range(args.episodes)
    ]
    bar = tqdm(total=len(tasks), desc="episodes", unit="ep")

    def progress(done: int, total: int) -> None:
        bar.n = done
        bar.refresh()

    records = evaluate_episodes(tasks, args.executor, args.workers, args.address, progress)
    bar.close()
    path = write_tables(records, args.out)
    print(path.read_text())
    return 0


def _curves(args: argparse.Namespace) -> int:
    from sim_client.evaluation import learning_curves_png

    runs: dict[str, Any] = {p.name: p / "curves.csv" for p in args.runs}
    missing = [str(p) for p in runs.values() if not p.exists()]
    if missing:
        raise BadInput(f"no curves.csv in {', '.join(missing)}")
    print(learning_curves_png(runs, args.out))
    return 0
