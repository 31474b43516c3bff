"""`pora plan evaluate`: the Monte Carlo benchmark of the four metrics' planners and SUMO's driver."""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sim_client.cli_common import unit

__all__ = ["Scope", "add_plan_args", "plan_scope", "register"]

METRICS = ("pora", "ttc1", "ttc2", "density")


@dataclass(frozen=True)
class Scope:
    """Which episodes: scenario folders, demand levels, stress families (checked against the catalogue)."""

    scenarios: tuple[Path, ...]
    levels: tuple[str, ...]
    families: tuple[str, ...]


def plan_scope(args: argparse.Namespace) -> Scope:
    """--scenarios/--scenario-names, --levels and --stress checked; BadInput naming the option."""
    from sim_client.planner.cli import _fail

    families: tuple[str, ...] = ("none",)
    if args.stress:
        from sim_client.stress import parse_families

        names = [f.strip() for f in args.stress.split(",") if f.strip()]
        rest = ",".join(f for f in names if f != "none")
        try:
            stressed = parse_families(rest) if rest else ()
        except ValueError as exc:
            raise _fail("--stress", str(exc).removeprefix("--stress: ")) from None
        if names.count("none") > 1:
            raise _fail("--stress", "none is named twice")
        families = (("none",) if "none" in names else ()) + stressed
    all_scen = sorted(p for p in args.scenarios.iterdir() if (p / "scenario.json").exists())
    if args.scenario_names:
        names = [n.strip() for n in args.scenario_names.split(",")]
        missing = [n for n in names if not (args.scenarios / n / "scenario.json").exists()]
        if missing:
            raise _fail("--scenario-names", f"not in {args.scenarios}: {', '.join(missing)}")
        all_scen = [args.scenarios / n for n in names]
    if not all_scen:
        raise _fail("--scenarios", f"no scenarios in {args.scenarios}")
    levels = tuple(lv.strip() for lv in args.levels.split(","))
    for scen in all_scen:
        for lv in levels:
            if not (scen / f"{lv}.rou.xml").exists():
                raise _fail("--levels", f"{scen.name} has no demand level {lv!r}")
    return Scope(tuple(all_scen), levels, families)


def add_plan_args(p: argparse.ArgumentParser) -> None:
    """The options that say which episodes run and where (shared with `pora study beta-loop`)."""
    p.add_argument("--scenario-names", default=None, help="comma-separated folders of --scenarios (default: all)")
    p.add_argument("--levels", default="low,free,congested", help="comma-separated demand levels")
    p.add_argument(
        "--stress",
        default=None,
        help="comma list of stress families to run every seed under: none (the plain demand), braking, cutin, "
        "violation, pedestrian (docs/sim_platform.md, Stress families); default: none alone",
    )
    p.add_argument("--severity", type=unit("--severity"), default=0.8, help="stress severity in [0, 1] (default 0.8)")
    p.add_argument(
        "--frequency",
        type=unit("--frequency"),
        default=0.1,
        help="share of vehicles (persons) acting out a family, in [0, 1] (default 0.1)",
    )
    p.add_argument("--executor", choices=["local", "ray"], default="local")
    p.add_argument("--workers", type=int, default=2, help="Ray workers (one CPU each; libsumo: one simulation each)")
    p.add_argument("--address", default=None, help="with --executor ray: an existing cluster")


def register(psub: argparse._SubParsersAction, common: Callable[[argparse.ArgumentParser], None]) -> None:
    e = psub.add_parser(
        "evaluate",
        help="Monte Carlo over scenarios x levels x seeds x w_risk; episodes.csv and the paper's table",
        description="Every metric's planner at every --w-risk, and SUMO's own driver as the fixed baseline, on "
        "the same seeds (seeds S .. S+N-1) in every scenario and level. Writes OUT/episodes.csv (one row per "
        "episode, appended as each finishes: rerun the same command to resume), OUT/results.md (the paper's "
        "layout: mixed, urban, highway; each metric at the w_risk it did best with on the first "
        "--calibration-seeds seeds, reported on the others; then the whole sweep) and OUT/summary.csv. "
        "With --timing lockstep an episode depends on its seed only, so --executor ray gives the same file.",
    )
    common(e)
    e.add_argument(
        "--metrics", default="pora,ttc1,ttc2,density", help="comma-separated subset of pora,ttc1,ttc2,density"
    )
    e.add_argument("--episodes", type=int, default=10, help="seeds per scenario and level (default 10)")
    e.add_argument("--seed", type=int, default=0, help="the first seed (default 0)")
    e.add_argument("--sweep", default=None, help="comma-separated w_risk values to sweep (default: --w-risk alone)")
    e.add_argument(
        "--calibration-seeds",
        type=int,
        default=0,
        help="how many of the first seeds choose each metric's w_risk (the table reports the rest)",
    )
    e.add_argument("--no-sumo", action="store_true", help="leave out SUMO's driver")
    e.add_argument(
        "--all-sweep",
        action="store_true",
        help="run the whole w_risk sweep on the test seeds too (default: with --calibration-seeds, the test "
        "seeds run each metric at the w_risk chosen on the calibration seeds only)",
    )
    e.add_argument("--out", type=Path, required=True, help="output folder")
    from sim_client.planner.cli import add_beta_arg

    add_beta_arg(e)
    e.add_argument(
        "--table-only", action="store_true", help="run nothing: write results.md from the episodes OUT already holds"
    )
    add_plan_args(e)
    e.set_defaults(func=_evaluate)


def _two_phase(plan: Any, args: argparse.Namespace, cal: set[int], bar: Any, progress: Any) -> list[dict[str, Any]]:
    """The calibration seeds' whole sweep, each metric's w_risk chosen on it, then the test seeds
    at that w_risk: 1 + (sweep - 1) x calibration share of the episodes a sweep on every seed runs."""
    import dataclasses

    from sim_client.planner.evaluate import best_w_risk, evaluate

    first = dataclasses.replace(plan, seeds=tuple(s for s in plan.seeds if s in cal))
    rows = evaluate(first, args.out, args.executor, args.workers, args.address, progress)
    chosen = {m: w for m in plan.metrics if (w := best_w_risk(rows, m, cal)) is not None}
    done = len(rows)

    def later(n: int, _total: int) -> None:
        bar.n = max(done, n)
        bar.refresh()

    both = dataclasses.replace(plan, calibration_seeds=tuple(sorted(cal)), chosen=chosen)
    return evaluate(both, args.out, args.executor, args.workers, args.address, later)


def _evaluate(args: argparse.Namespace) -> int:
    from sim_client.planner.cli import _fail, check_common, planner_config

    code = check_common(args)
    if code:
        return code
    metrics = tuple(m.strip() for m in args.metrics.split(",") if m.strip())
    bad = [m for m in metrics if m not in METRICS]
    if bad or not metrics:
        raise _fail("--metrics", f"unknown {bad}; choose from {', '.join(METRICS)}")
    if args.episodes < 1:
        raise _fail("--episodes", "must be at least 1")
    if not 0 <= args.calibration_seeds < args.episodes:
        raise _fail("--calibration-seeds", "must leave at least one test seed (0 <= it < --episodes)")
    try:
        sweep = tuple(float(w) for w in args.sweep.split(",")) if args.sweep else (args.w_risk,)
    except ValueError:
        raise _fail("--sweep", f"{args.sweep!r} is not a comma-separated list of numbers") from None
    if any(w < 0 for w in sweep):
        raise _fail("--sweep", "weights must be >= 0")
    scope = plan_scope(args)
    all_scen, levels, families = scope.scenarios, scope.levels, scope.families
    from tqdm import tqdm

    from sim_client.planner.evaluate import ConfigMismatch, EvalPlan, evaluate, write_table

    base = planner_config(args, all_scen[0], metrics[0], levels[0], args.seed)
    plan = EvalPlan(
        base=base,
        scenarios=tuple(all_scen),
        levels=levels,
        seeds=tuple(range(args.seed, args.seed + args.episodes)),
        metrics=metrics,
        w_risks=sweep,
        sumo_baseline=not args.no_sumo,
        families=families,
        severity=args.severity,
        frequency=args.frequency,
    )
    cal = set(range(args.seed, args.seed + args.calibration_seeds))
    # With a calibration split and a sweep, the test seeds run each metric at its chosen w_risk only.
    two_phase = bool(cal) and len(sweep) > 1 and not args.all_sweep
    total = len(plan.tasks())
    if two_phase:
        n_test = args.episodes - len(cal)
        total = total - n_test * len(scope.scenarios) * len(levels) * len(families) * len(metrics) * (len(sweep) - 1)
    bar = tqdm(total=total, desc="episodes", unit="episode", dynamic_ncols=True)

    def progress(n: int, total: int) -> None:
        bar.n = n
        bar.refresh()

    t0 = time.time()
    if args.table_only:
        from sim_client.planner.evaluate import read_rows

        rows = read_rows(args.out / "episodes.csv")
        if not rows:
            raise _fail("--out", f"no episodes.csv rows in {args.out}")
    else:
        try:
            rows = (
                _two_phase(plan, args, cal, bar, progress)
                if two_phase
                else evaluate(plan, args.out, args.executor, args.workers, args.address, progress)
            )
        except ConfigMismatch as exc:
            raise _fail("--out", str(exc)) from None
    bar.close()
    wall = time.time() - t0
    notes = [
        f"Command: `pora plan {' '.join(sys.argv[sys.argv.index('plan') + 1 :]) if 'plan' in sys.argv else ''}`",
        f"Scenarios {', '.join(p.name for p in all_scen)}; levels {', '.join(levels)}; seeds {args.seed}.."
        f"{args.seed + args.episodes - 1}; {args.timing} timing at {args.decision_hz:g} Hz; "
        f"{args.max_episode_s:g} s episodes after {args.warmup_s:g} s of warm-up; stress "
        + (", ".join(families) + f" (severity {args.severity:g}, frequency {args.frequency:g})"),
    ]
    path, chosen = write_table(rows, args.out / "results.md", cal, "Sampling planner: Monte Carlo", notes)
    (args.out / "run.json").write_text(
        json.dumps({"wall_s_this_run": wall, "episodes": len(rows), "chosen_w_risk": chosen}, indent=1) + "\n"
    )
    print(path.read_text())
    print(f"{len(rows)} episodes; this run {wall:.0f} s wall; {path}")
    return 0
