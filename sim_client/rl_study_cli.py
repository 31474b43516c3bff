"""`pora rl study`: the whole RL study as one resumable command (sim_client.rl_study)."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path

from service.contract.errors import BadInput
from sim_client.cli_common import (
    ENT_COEF_HELP,
    MAX_ACCEL_HELP,
    MAX_DECEL_HELP,
    OBSERVATION_CHOICES,
    SCENARIO_CHOICE_HELP,
    SCENARIO_CHOICES,
    SPEED_CAP_HELP,
    non_negative_float,
    positive_float,
    positive_int,
    unit,
)
from sim_client.env import METRICS
from sim_client.rl import DEFAULT_TRAINING_SCENARIOS
from sim_client.rl_study import SECTIONS
from sim_client.stress import FAMILIES

__all__ = ["add_parser"]

DESCRIPTION = """\
The RL study of issue 18 in one command: PPO controllers for each --metrics x --seeds, all with the
same frozen encoder (the running server's), budget (--timesteps), scenarios and PPO settings, then
Monte Carlo evaluation of every controller beside SUMO's own driver (the fixed baseline), then
OUT/results.md, OUT/results.json and one CSV per table:

  reading it honestly  --check-episodes per controller and training scenario: mean speed and route
                       completion beside SUMO's driver's, so a stopped policy cannot pass for safe
  main table           mixed, urban, highway: conflicts per episode, average and minimum return,
                       collisions per 100 episodes, route completion, mean speed (--levels, --episodes)
  cross-city zero-shot the holdout cities (evaluation only, `pora sim scenarios --holdout`), by city
  stress families      collisions per 100 episodes per --stress family and --severity
  AV penetration       the same policy in --penetration shares of the cars; conflicts, returns

Every figure has a 95 % interval (Student's t for means, Wilson for collision rates); each seed
is shown beside the pooled metric. Learning curves (returns and route completion per seed):
OUT/learning_curves.png.

Resumable across sittings: rerun the same command. Finished trainings (OUT/runs/*/done.json) are
skipped, unfinished ones resume from their latest checkpoint, finished episodes
(OUT/episodes.jsonl) are kept and only the missing ones run; the tables are rewritten from
everything finished. --tables-only writes them from what is there now. --evaluate-only beside a
sitting that is still training runs the finished controllers' episodes now (--sections picks the
tables, e.g. check,main first).

Start the server first (`pora serve`); with --observation latent it must serve a learned model."""


def _shares(text: str) -> tuple[float, ...]:
    out = []
    for part in text.split(","):
        part = part.strip()
        try:
            v = float(part.rstrip("%")) / (100.0 if part.endswith("%") else 1.0)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"--penetration: expected shares like 0,0.25,0.5 or 0%,25%,50%; got {text!r}"
            ) from None
        if not 0.0 <= v <= 1.0:
            raise argparse.ArgumentTypeError(f"--penetration: {part!r} is not a share in [0, 1]")
        out.append(v)
    return tuple(dict.fromkeys(out))


def _names(kind: str, allowed: tuple[str, ...]) -> Callable[[str], tuple[str, ...]]:
    def parse(text: str) -> tuple[str, ...]:
        out = tuple(dict.fromkeys(x.strip() for x in text.split(",") if x.strip()))
        bad = [x for x in out if x not in allowed]
        if bad or not out:
            raise argparse.ArgumentTypeError(f"{kind}: {text!r}: choose from {', '.join(allowed)}")
        return out

    return parse


def add_parser(rsub: argparse._SubParsersAction) -> None:
    s = rsub.add_parser(
        "study",
        help="the whole RL study (train, evaluate, all tables), resumable",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    s.add_argument("out", type=Path, help="the study folder (catalogues, runs, episodes.jsonl, tables)")
    s.add_argument(
        "--server", default="http://127.0.0.1:8000", help="the running server's base URL(s), comma-separated"
    )
    s.add_argument("--api-key", default=None)
    g = s.add_argument_group("what is trained")
    g.add_argument(
        "--metrics", type=_names("--metrics", METRICS), default=METRICS, help="comma list (default all four)"
    )
    g.add_argument("--seeds", type=positive_int, default=3, help="training seeds per metric, 0..N-1 (default 3)")
    g.add_argument(
        "--timesteps", type=positive_int, default=50_000, help="decision steps per training (default 50,000)"
    )
    g.add_argument(
        "--observation",
        choices=OBSERVATION_CHOICES,
        default="latent",
        help="latent: the frozen encoder's (default); +route: the own state also gives the route ahead; "
        "+route+lead: and the lane's speed limit and the vehicle ahead along the route (gap, closing speed)",
    )
    g.add_argument("--speed-cap", type=positive_float, default=None, help=SPEED_CAP_HELP)
    g.add_argument("--scenario-choice", choices=SCENARIO_CHOICES, default="episodes", help=SCENARIO_CHOICE_HELP)
    g.add_argument("--ent-coef", type=non_negative_float, default=0.0, help=ENT_COEF_HELP)
    g.add_argument("--max-accel", type=positive_float, default=2.5, help=MAX_ACCEL_HELP)
    g.add_argument("--max-decel", type=positive_float, default=5.0, help=MAX_DECEL_HELP)
    g.add_argument(
        "--risk-share",
        type=positive_float,
        default=None,
        help="set each metric's risk weight gamma so that its risk costs SUMO's driver this share of its "
        "progress pay on the training scenarios (e.g. 0.25; measured once, OUT/risk_calibration.json); "
        "default: gamma 1 for every metric, whatever its scale",
    )
    g.add_argument(
        "--no-normalize",
        action="store_true",
        help="train on raw observations and rewards (default: VecNormalize on both, the same for every metric; "
        "a run trained one way resumes only the same way)",
    )
    g.add_argument(
        "--catalogue", type=Path, default=None, help="training catalogue root (default: built under OUT/catalogue)"
    )
    g.add_argument(
        "--scenarios",
        nargs="+",
        default=list(DEFAULT_TRAINING_SCENARIOS),
        help="training scenarios by name (default: %(default)s)",
    )
    g.add_argument("--train-level", choices=["low", "free", "congested"], default="free")
    g.add_argument("--n-envs", type=positive_int, default=1, help="parallel environments per training")
    g.add_argument("--train-executor", choices=["local", "batched", "ray"], default="local")
    g.add_argument("--n-steps", type=positive_int, default=256, help="PPO rollout length per environment")
    g.add_argument("--checkpoint-every", type=positive_int, default=2048, help="decision steps between checkpoints")
    e = s.add_argument_group("what is evaluated")
    e.add_argument(
        "--holdout", type=Path, default=None, help="holdout catalogue root (default: built under OUT/holdout)"
    )
    e.add_argument("--levels", default="low,free,congested", help="main table's demand levels, comma list")
    e.add_argument("--episodes", type=positive_int, default=10, help="main table: per controller seed, scenario, level")
    e.add_argument("--zero-shot-episodes", type=positive_int, default=5, help="per controller seed and holdout city")
    e.add_argument(
        "--stress", type=_names("--stress", FAMILIES), default=FAMILIES, help="comma list of stress families"
    )
    e.add_argument(
        "--severity", type=unit("--severity"), nargs="+", default=[0.5, 0.9], help="stress severities in [0, 1]"
    )
    e.add_argument("--frequency", type=unit("--frequency"), default=0.1, help="share of vehicles acting out a family")
    e.add_argument(
        "--stress-episodes", type=positive_int, default=5, help="per controller seed, scenario, family, severity"
    )
    e.add_argument("--penetration", type=_shares, default=(0.0, 0.25, 0.5), help="shares of the cars the policy drives")
    e.add_argument(
        "--penetration-radius",
        type=positive_float,
        default=100.0,
        help="m: cars are decided when first within this distance of the AV (default 100; every controlled car "
        "costs an observation a step)",
    )
    e.add_argument("--all-cars", action="store_true", help="penetration over every car of the network (no radius)")
    e.add_argument("--penetration-episodes", type=positive_int, default=5, help="per controller seed, scenario, share")
    e.add_argument("--check-episodes", type=positive_int, default=1, help="per controller seed and training scenario")
    e.add_argument(
        "--seed", type=int, default=1000, help="first evaluation episode seed (the same for every controller)"
    )
    e.add_argument("--warmup-s", type=positive_float, default=60.0, help="simulated seconds before the AV enters")
    e.add_argument(
        "--max-episode-s", type=positive_float, default=None, help="s, time limit (default 2 x SUMO's expected)"
    )
    e.add_argument(
        "--routes",
        choices=["drawn", "cycled"],
        default="drawn",
        help="each evaluation episode's route: drawn from its seed (the default; a scenario's levels share "
        "the seeds' routes) or cycled (episode i drives the scenario's route i, modulo its routes: 12 "
        "episodes cover the 4-way junction's 12). SUMO's driver's episodes are per choice",
    )
    e.add_argument("--executor", choices=["local", "ray"], default="local", help="where evaluation episodes run")
    e.add_argument("--workers", type=positive_int, default=1, help="evaluation episodes at once")
    e.add_argument("--address", default=None, help="with --executor ray: an existing cluster")
    e.add_argument(
        "--sections",
        type=_names("--sections", SECTIONS),
        default=SECTIONS,
        help="the tables whose missing episodes this sitting runs, comma list (default all: %(default)s)",
    )
    s.add_argument(
        "--evaluate-only",
        action="store_true",
        help="train nothing: run the episodes of the controllers already trained and SUMO's driver (e.g. beside "
        "a sitting that is still training; both append to OUT/episodes.jsonl)",
    )
    s.add_argument("--tables-only", action="store_true", help="write the tables from what is finished; run nothing")
    s.add_argument("--quiet", action="store_true", help="no progress bars")
    s.set_defaults(func=_study)


def _study(args: argparse.Namespace) -> int:
    from sim_client.cli_common import levels
    from sim_client.rl_study import StudyConfig, run_study

    try:
        lv = levels(args.levels)
    except argparse.ArgumentTypeError as exc:
        raise BadInput(f"--levels: {exc}") from None
    for name in ("catalogue", "holdout"):
        p = getattr(args, name)
        if p is not None and not p.is_dir():
            raise BadInput(f"--{name} {p}: no such folder")
    cfg = StudyConfig(
        out=args.out,
        server_url=args.server,
        api_key=args.api_key,
        catalogue=args.catalogue,
        holdout=args.holdout,
        scenarios=tuple(args.scenarios),
        metrics=tuple(args.metrics),
        seeds=args.seeds,
        timesteps=args.timesteps,
        observation=args.observation,
        normalize=not args.no_normalize,
        speed_cap=args.speed_cap,
        scenario_choice=args.scenario_choice,
        ent_coef=args.ent_coef,
        max_accel_mps2=args.max_accel,
        max_decel_mps2=args.max_decel,
        risk_share=args.risk_share,
        train_level=args.train_level,
        n_envs=args.n_envs,
        train_executor=args.train_executor,
        n_steps=args.n_steps,
        checkpoint_every=args.checkpoint_every,
        levels=lv,
        episodes=args.episodes,
        eval_seed=args.seed,
        zero_shot_episodes=args.zero_shot_episodes,
        stress=tuple(args.stress),
        severities=tuple(args.severity),
        frequency=args.frequency,
        stress_episodes=args.stress_episodes,
        penetration=tuple(args.penetration),
        penetration_radius_m=None if args.all_cars else args.penetration_radius,
        penetration_episodes=args.penetration_episodes,
        check_episodes=args.check_episodes,
        warmup_s=args.warmup_s,
        max_episode_s=args.max_episode_s,
        executor=args.executor,
        workers=args.workers,
        ray_address=args.address,
        sections=tuple(args.sections),
        routes=args.routes,
    )
    try:
        run = run_study(
            cfg,
            progress=not args.quiet,
            tables_only=args.tables_only,
            log=lambda m: print(m, file=sys.stderr),
            train_missing=not args.evaluate_only,
        )
    except ValueError as exc:
        raise BadInput(str(exc)) from None
    assert run.tables is not None
    print(run.tables.read_text())
    print(
        json.dumps(
            {
                "results": str(run.tables),
                "trained": run.trained,
                "skipped": run.skipped,
                "episodes_run": run.episodes_run,
                "episodes_kept": run.episodes_kept,
            }
        )
    )
    return 0
