"""`pora study`: the labelled corpus, the separation study and the stress collision rates (SPEC 10a)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import Any

from service.contract.errors import BadInput
from sim_client.cli_common import guard, levels, positive_float, positive_int, unit

__all__ = ["add_stress_args", "register"]


def _families(text: str) -> tuple[str, ...]:
    from sim_client.stress import parse_families

    try:
        return parse_families(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _scenarios(cmd: str, root: str, only: list[str] | None) -> Any:
    from sim_client.scenarios import load_scenarios

    path = Path(root)
    if not path.is_dir():
        raise FileNotFoundError(f"--scenarios {root}: no such folder (build one with `pora sim scenarios`)")
    found = load_scenarios(path, only)
    if not found:
        raise FileNotFoundError(f"--scenarios {root}: no scenario folders (scenario.json) in it")
    return found


# ----------------------------------------------------------------------------- corpus


def _corpus(args: argparse.Namespace) -> int:
    from sim_client.study.corpus import CorpusConfig, build_corpus

    scen = _scenarios("corpus", args.scenarios, args.only)
    cfg = CorpusConfig(
        episodes=args.episodes,
        seed=args.seed,
        sim_s=args.sim_s,
        families=args.stress or (),
        severity=args.severity,
        frequency=args.frequency,
        levels=args.levels,
    )
    t0 = time.perf_counter()
    m = build_corpus(scen, Path(args.out), cfg, progress=not args.quiet)
    c = m["counts"]
    print(
        f"{c['crash_windows']} crash and {c['safe_windows']} safe windows, {c['frames']} frames from "
        f"{cfg.episodes} episodes in {args.out} ({time.perf_counter() - t0:.0f} s); skipped {m['skipped']}"
    )
    return 0


# ----------------------------------------------------------------------------- separation


def _separation(args: argparse.Namespace) -> int:
    from sim_client.study.scoring import read_labels, score_frames
    from sim_client.study.separation import (
        Frames,
        assign_splits,
        read_frames_csv,
        report,
        write_frames_csv,
        write_histograms,
    )

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if args.frames:
        rows = read_frames_csv(Path(args.frames))
    else:
        corpus = Path(args.corpus)
        if not (corpus / "labels.jsonl").is_file():
            raise BadInput(f"--corpus {corpus}: no labels.jsonl (build one with `pora study corpus`)")
        if not args.server:
            raise BadInput("--server: required unless --frames gives scored frames")
        from sim_client.clients import PoraClient

        labels = read_labels(corpus, args.frame_stride, args.max_windows_per_episode)
        if not labels:
            raise BadInput(f"--corpus {corpus}: no frames")
        with PoraClient(args.server, api_key=args.api_key, timeout_s=120.0) as client:
            client.wait_ready(60.0)
            rows = score_frames(corpus, labels, client, progress=not args.quiet)
        splits = assign_splits([r["network"] for r in rows], args.test_networks)
        for r in rows:
            r["split"] = splits[r["network"]]
        write_frames_csv(out / "frames.csv", rows)
    t_score = time.perf_counter() - t0
    f = Frames(rows)
    results = {}
    for split in ("test", "calibration"):
        if not (f.split == split).any():
            continue
        rep = report(f, split, n_boot=args.bootstrap, seed=args.seed)
        rep["scoring_wall_s"] = round(t_score, 1)
        rep["model"] = sorted({r.get("model", "") for r in rows if r.get("model")})
        name = "separation.json" if split == "test" else "separation_calibration.json"
        (out / name).write_text(json.dumps(rep, indent=1) + "\n")
        results[split] = rep
    if "test" not in results:
        raise BadInput("no frame falls in the test split (name test networks with --test-networks)")
    kl = {m: v["overall"]["kl"]["value"] for m, v in results["test"]["metrics"].items()}
    write_histograms(out, f, "test", kl)
    _print_table(results["test"])
    print(f"frames.csv, separation.json, hist_*.png in {out} ({time.perf_counter() - t0:.0f} s)")
    return 0


def _fmt(fig: dict[str, Any]) -> str:
    v, (lo, hi) = fig["value"], fig["ci95"]
    if v is None:
        return "n/a"
    return f"{v:.3f} [{lo if lo is None else f'{lo:.3f}'}, {hi if hi is None else f'{hi:.3f}'}]"


def _print_table(rep: dict[str, Any]) -> None:
    print(f"split {rep['split']}: {rep['episodes']} episodes, frames {rep['frames']}, windows {rep['windows']}")
    cols = ("roc_auc_2s", "pr_auc_2s", "kl", "lead_time_s", "alarms_per_catch")
    print(f"{'metric':16}" + "".join(f"{c:>26}" for c in cols))
    for m, blk in rep["metrics"].items():
        print(f"{m:16}" + "".join(f"{_fmt(blk['overall'][c]):>26}" for c in cols))


# ----------------------------------------------------------------------------- beta


def _combos(betas: list[float], weightings: list[str]) -> list[tuple[float, str]]:
    return [(b, w) for w in weightings for b in betas]


def _beta(args: argparse.Namespace) -> int:
    from sim_client.clients import PoraClient
    from sim_client.study.beta import beta_sweep, choose_beta
    from sim_client.study.scoring import read_labels
    from sim_client.study.separation import assign_splits

    corpus = Path(args.corpus)
    if not (corpus / "labels.jsonl").is_file():
        raise BadInput(f"--corpus {corpus}: no labels.jsonl (build one with `pora study corpus`)")
    if any(b < 0 or b > 50 for b in args.betas):
        raise BadInput(f"--betas: each in [0, 50]; got {args.betas}")
    combos = _combos(sorted(set(args.betas) | {0.0}), args.weightings)
    labels = read_labels(corpus, args.frame_stride, args.max_windows_per_episode)
    splits = assign_splits([r["network"] for r in labels], args.test_networks)
    t0 = time.perf_counter()
    with PoraClient(args.server, api_key=args.api_key, timeout_s=120.0) as client:
        client.wait_ready(60.0)
        model = client.models()
        scores = beta_sweep(corpus, labels, client, combos, progress=not args.quiet)
    res = choose_beta(scores, labels, splits, combos, n_boot=args.bootstrap, seed=args.seed)
    res["model"] = f"{model.get('name')}/{model.get('version')}"
    res["served_default_beta"] = model.get("default_beta")
    res["frame_stride"] = args.frame_stride
    res["wall_s"] = round(time.perf_counter() - t0, 1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "beta.json").write_text(json.dumps(res, indent=1) + "\n")
    print(f"{'weighting':10} {'beta':>6} {'cal ROC2':>9} {'test ROC2':>9}")
    for g in res["grid"]:
        print(f"{g['weighting']:10} {g['beta']:6.2f} {g['calibration']:9.4f} {g['test']:9.4f}")
    print(f"chosen on calibration: {res['chosen']}; test {res['test']}")
    return 0


# ----------------------------------------------------------------------------- correlation


def _correlation(args: argparse.Namespace) -> int:
    from sim_client.clients import PoraClient
    from sim_client.study.correlation import fisher_summary, frame_pairs
    from sim_client.study.scoring import read_labels

    corpus = Path(args.corpus)
    if not (corpus / "labels.jsonl").is_file():
        raise BadInput(f"--corpus {corpus}: no labels.jsonl (build one with `pora study corpus`)")
    labels = read_labels(corpus, args.frame_stride, args.max_windows_per_episode)
    t0 = time.perf_counter()
    with PoraClient(args.server, api_key=args.api_key, timeout_s=120.0) as client:
        client.wait_ready(60.0)
        rows, dropped = frame_pairs(corpus, labels, client, progress=not args.quiet)
    res = {
        "definition": "Pearson r of dP at the peak cell (H_k(p) - H_{k-1}(p')) against the change of the "
        "centre-to-centre distance from the ego to the participant occupying the peak cell, per family; "
        "pooled with Fisher's z; 95 % intervals from z +- 1.96/sqrt(n-3)",
        "frames": len(labels),
        "used": len(rows),
        "dropped": dropped,
        "frame_stride": args.frame_stride,
        "wall_s": round(time.perf_counter() - t0, 1),
        **fisher_summary(rows),
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "correlation.json").write_text(json.dumps(res, indent=1) + "\n")
    for fam, v in res["families"].items():
        print(f"{fam:12} n {v['n']:5d}  r {v['pearson_r']}  {v['ci95']}")
    print(f"{'pooled':12} n {res['pooled']['n']:5d}  r {res['pooled']['pearson_r']}  {res['pooled']['ci95']}")
    print(f"left out: {dropped}")
    return 0


# ----------------------------------------------------------------------------- rates


def _rates(args: argparse.Namespace) -> int:
    from sim_client.stress import StressSpec
    from sim_client.study.episodes import Episode, run_episode

    scen = _scenarios("rates", args.scenarios, args.only)
    fams = args.stress or ()
    rows = []
    work = Path(args.work)
    for sc in scen:
        for level in args.levels:
            for sev in args.severity:
                for freq in args.frequency:
                    spec = StressSpec(fams, sev, freq, args.seed)
                    ep = Episode(f"rate-{sc.name}-{level}", sc, level, ",".join(fams) or "none", spec, args.seed)
                    t0 = time.perf_counter()
                    res = run_episode(ep, work, args.sim_s)
                    kinds: dict[str, int] = {}
                    for c in res.collisions:
                        kinds[c.kind] = kinds.get(c.kind, 0) + 1
                    row = {
                        "network": sc.name,
                        "level": level,
                        "stress": list(fams),
                        "severity": sev,
                        "frequency": freq,
                        "sim_s": res.sim_s,
                        "vehicles": res.vehicles,
                        "events_fired": res.fired,
                        "collisions": len(res.collisions),
                        "per_1000_vehicles": round(1000.0 * len(res.collisions) / max(res.vehicles, 1), 2),
                        "kinds": kinds,
                        "wall_s": round(time.perf_counter() - t0, 1),
                    }
                    rows.append(row)
                    print(
                        f"{sc.name:28} {level:9} sev {sev:.2f} freq {freq:.2f}: {row['collisions']:4d} collisions, "
                        f"{row['vehicles']} vehicles ({row['per_1000_vehicles']} per 1000), events {res.fired}, {kinds}"
                    )
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1) + "\n")
    return 0


# ----------------------------------------------------------------------------- beta, closed loop


def _candidates(items: list[str] | None) -> dict[str, float]:
    out: dict[str, float] = {}
    for item in items or []:
        name, sep, value = item.partition("=")
        try:
            beta = float(value)
        except ValueError:
            beta = float("nan")
        if not sep or not name or not 0.0 <= beta <= 50.0:
            raise BadInput(f"--candidates: {item!r} is not NAME=BETA with BETA in [0, 50]")
        out[name] = beta
    return out


def _beta_loop(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from sim_client.planner.cli import check_common, planner_config
    from sim_client.planner.evaluate import EvalPlan
    from sim_client.planner.evaluate_cli import plan_scope
    from sim_client.study.beta_loop import (
        BetaLoopConfig,
        argmin_interval,
        episode_costs,
        evaluate_beta,
        search,
        summarise_beta,
    )

    check_common(args)
    scope = plan_scope(args)
    try:
        cfg = BetaLoopConfig(
            lo=args.beta_range[0],
            hi=args.beta_range[1],
            evaluations=args.evaluations,
            collision_weight=args.collision_weight,
            n_boot=args.bootstrap,
            seed=args.seed,
        )
    except ValueError as exc:
        raise BadInput(str(exc)) from None
    candidates = _candidates(args.candidates)
    cal_seeds = tuple(range(args.first_seed, args.first_seed + args.calibration_seeds))
    test_seeds = tuple(range(cal_seeds[-1] + 1, cal_seeds[-1] + 1 + args.test_seeds)) if args.test_seeds else ()
    base = planner_config(args, scope.scenarios[0], "pora", scope.levels[0], cal_seeds[0])
    plan = EvalPlan(
        base=base,
        scenarios=scope.scenarios,
        levels=scope.levels,
        seeds=cal_seeds,
        metrics=("pora",),
        w_risks=(args.w_risk,),
        sumo_baseline=False,
        families=scope.families,
        severity=args.severity,
        frequency=args.frequency,
    )
    out = Path(args.out)
    per_beta = len(plan.tasks())
    total = per_beta * (args.evaluations + 2) + per_beta // len(cal_seeds) * len(test_seeds) * (len(candidates) + 1)
    bar = tqdm(total=total, desc="beta loop", unit="episode", dynamic_ncols=True, disable=args.quiet)
    done = 0
    t0 = time.perf_counter()

    def run(p: EvalPlan, beta: float, root: Path) -> list[dict[str, Any]]:
        nonlocal done
        start = done

        def progress(n: int, _total: int) -> None:
            bar.n = start + n
            bar.refresh()

        rows = evaluate_beta(p, beta, root, args.executor, args.workers, args.address, progress)
        done = start + len(rows)
        return rows

    search_rows: dict[float, list[dict[str, Any]]] = {}

    def j(beta: float) -> float:
        rows = run(plan, beta, out / "calibration")
        search_rows[beta] = rows
        cost = episode_costs(rows, cfg.collision_weight)
        return float(sum(cost.values()) / max(len(cost), 1))

    history = search(j, cfg.lo, cfg.hi, cfg.evaluations)
    costs = {b: episode_costs(search_rows[b], cfg.collision_weight) for b, _ in history}
    best, (lo, hi) = argmin_interval(costs, cfg.n_boot, cfg.seed)
    res: dict[str, Any] = {
        "criterion": f"J(beta) = mean over episodes of ({cfg.collision_weight:g} x collisions + conflicts) of the "
        "PORA planner (conflicts: TTC-2 of the followed plan < 2 s, counted as events)",
        "search": "golden section on [lo, hi] after both ends; the best beta evaluated; interval: paired bootstrap "
        "over episodes of the argmin among the evaluated betas",
        "config": dataclasses.asdict(cfg),
        "planner": {
            "scenarios": [p.name for p in scope.scenarios],
            "levels": list(scope.levels),
            "families": list(scope.families),
            "severity": args.severity,
            "frequency": args.frequency,
            "w_risk": args.w_risk,
            "timing": args.timing,
            "max_episode_s": args.max_episode_s,
            "warmup_s": args.warmup_s,
            "server": args.server,
        },
        "calibration_seeds": list(cal_seeds),
        "test_seeds": list(test_seeds),
        "evaluations": [{"beta": b, **summarise_beta(search_rows[b], cfg)} for b, _ in sorted(history)],
        "chosen": {"beta": best, "ci95": [lo, hi]},
    }
    if test_seeds:
        test_plan = dataclasses.replace(plan, seeds=test_seeds)
        named = {**candidates, "closed_loop": best}
        res["test"] = {
            name: {"beta": b, **summarise_beta(run(test_plan, b, out / "test"), cfg)} for name, b in named.items()
        }
    bar.close()
    res["wall_s"] = round(time.perf_counter() - t0, 1)
    out.mkdir(parents=True, exist_ok=True)
    (out / "beta_loop.json").write_text(json.dumps(res, indent=1) + "\n")
    _beta_loop_plot(res, out / "beta_loop.png")
    print(f"{'beta':>8} {'episodes':>8} {'J':>7}  95 % interval   collisions/100  conflicts/ep  completion")
    for e in res["evaluations"]:
        print(
            f"{e['beta']:8.4f} {e['episodes']:8d} {e['J']['value']:7.3f}  [{e['J']['ci95'][0]:.3f}, "
            f"{e['J']['ci95'][1]:.3f}]  {e['collisions_per_100']['value']:13.1f}  "
            f"{e['conflicts_per_episode']['value']:11.3f}  {e['route_completion']['value']:.3f}"
        )
    print(f"chosen on the calibration seeds: beta {best:g}, 95 % interval [{lo:g}, {hi:g}]")
    for name, t in res.get("test", {}).items():
        print(f"test seeds, {name} (beta {t['beta']:g}): J {t['J']['value']:.3f} {t['J']['ci95']}")
    print(f"{out / 'beta_loop.json'}, {out / 'beta_loop.png'} ({res['wall_s']:.0f} s)")
    return 0


def _beta_loop_plot(res: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ev = res["evaluations"]
    b = [e["beta"] for e in ev]
    v = [e["J"]["value"] for e in ev]
    lo = [e["J"]["value"] - e["J"]["ci95"][0] for e in ev]
    hi = [e["J"]["ci95"][1] - e["J"]["value"] for e in ev]
    fig, ax = plt.subplots(figsize=(6, 3.6))
    ax.errorbar(b, v, yerr=[lo, hi], fmt="o-", capsize=3, label="calibration seeds (95 % bootstrap)")
    for name, t in res.get("test", {}).items():
        ax.errorbar(
            [t["beta"]],
            [t["J"]["value"]],
            yerr=[[t["J"]["value"] - t["J"]["ci95"][0]], [t["J"]["ci95"][1] - t["J"]["value"]]],
            fmt="s",
            capsize=3,
            label=f"test seeds: {name}",
        )
    c = res["chosen"]
    ax.axvspan(c["ci95"][0], c["ci95"][1], color="tab:orange", alpha=0.15, label="argmin, 95 % interval")
    ax.set_xlabel("beta")
    ax.set_ylabel("J = collisions + conflicts per episode")
    ax.set_title("PORA planner: closed-loop cost against the Cox beta")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ----------------------------------------------------------------------------- parser


def add_frame_selection(p: argparse.ArgumentParser) -> None:
    """--frame-stride and --max-windows-per-episode: which corpus frames a study scores (read_labels)."""
    p.add_argument("--frame-stride", type=positive_int, default=1, help="score every n-th frame (default 1: all)")
    p.add_argument(
        "--max-windows-per-episode",
        type=positive_int,
        default=None,
        help="score at most this many crash and this many safe windows of each episode (a seeded draw; default all)",
    )


def add_stress_args(p: argparse.ArgumentParser, many: bool = False) -> None:
    p.add_argument(
        "--stress",
        type=_families,
        help="comma list of stress families: braking, cutin, violation, pedestrian (default: none, the plain "
        "demand); see docs/sim_platform.md, Stress families",
    )
    if many:
        p.add_argument("--severity", type=unit("--severity"), nargs="+", default=[0.8], help="severities in [0, 1]")
        p.add_argument("--frequency", type=unit("--frequency"), nargs="+", default=[0.1], help="frequencies in [0, 1]")
    else:
        p.add_argument("--severity", type=unit("--severity"), default=0.8, help="severity in [0, 1] (default 0.8)")
        p.add_argument(
            "--frequency",
            type=unit("--frequency"),
            default=0.1,
            help="share of vehicles (persons) acting out the family, in [0, 1] (default 0.1)",
        )


def register(subparsers: Any) -> None:
    study = subparsers.add_parser(
        "study",
        help="labelled crash/safe corpus, separation of the risks, stress collision rates",
        description="Evidence for the served risk (SPEC section 10a). See docs/results/separation.md.",
    )
    sub = study.add_subparsers(dest="study_command", metavar="STUDYCOMMAND")
    study.set_defaults(func=lambda _a: (study.print_help(), 2)[1])

    p = sub.add_parser(
        "corpus",
        help="simulate episodes and keep labelled crash and matched safe windows",
        description="Run --episodes simulations (cycling over networks, then stress families, then levels), "
        "and for every vehicle's first collision (SUMO's detector, junctions included) keep the 6 s before "
        "it seen from that vehicle, plus a matched safe window cut at the same moment. Frames at 10 Hz in "
        "the Argoverse 2 layout under OUT/samples/, labels in OUT/labels.jsonl, OUT/manifest.json.",
    )
    p.add_argument("--scenarios", required=True, help="a catalogue folder from `pora sim scenarios`")
    p.add_argument("--out", required=True, help="output folder (keep it out of git)")
    p.add_argument("--episodes", required=True, type=positive_int, help="simulation episodes")
    p.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    p.add_argument("--sim-s", type=positive_float, default=300.0, help="simulated seconds per episode (default 300)")
    p.add_argument(
        "--levels", type=levels, default=("free", "congested"), help="demand levels (default free,congested)"
    )
    p.add_argument("--only", nargs="+", metavar="NAME", help="use only these scenarios")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_stress_args(p)
    p.set_defaults(func=guard(_corpus))

    p = sub.add_parser(
        "separation",
        help="score a corpus through a running server and measure the separation of each risk",
        description="Score every frame (the ego's actual 3 s future as the candidate) with /pora (served model "
        "and predictor kinematic) and /surrogates (ttc1, ttc2, density); write OUT/frames.csv, "
        "OUT/separation.json (test split), OUT/separation_calibration.json and OUT/hist_<metric>.png. "
        "Networks are split into calibration and test (every second one in sorted order, or --test-networks).",
    )
    p.add_argument("--corpus", help="a folder from `pora study corpus`")
    p.add_argument("--server", help="the server's REST base URL, e.g. http://127.0.0.1:8000")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--api-key", help="API key, when the server asks for one")
    add_frame_selection(p)
    p.add_argument("--bootstrap", type=positive_int, default=500, help="bootstrap resamples (default 500)")
    p.add_argument("--seed", type=int, default=0, help="bootstrap seed (default 0)")
    p.add_argument("--test-networks", nargs="+", metavar="NAME", help="the networks of the test split")
    p.add_argument("--frames", help="recompute the figures from an existing frames.csv (no server)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=guard(_separation))

    p = sub.add_parser(
        "beta",
        help="separation-optimal beta and weighting f on the calibration split",
        description="Fetch the served model's heatmaps once per frame, score the frame's candidate with /pora on "
        "them for every (beta, weighting) of the grid, pick the pair with the largest ROC-AUC at 2 s on the "
        "calibration networks and report it on the test networks beside beta = 0. Writes OUT/beta.json.",
    )
    p.add_argument("--corpus", required=True, help="a folder from `pora study corpus`")
    p.add_argument("--server", required=True, help="the server's REST base URL")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--betas", type=float, nargs="+", default=[0.0, 0.5, 1.0, 2.0, 5.0, 10.0], help="beta grid")
    p.add_argument(
        "--weightings", nargs="+", default=["linear", "quadratic", "cosine", "uniform"], help="weightings f to try"
    )
    add_frame_selection(p)
    p.add_argument("--bootstrap", type=positive_int, default=500, help="bootstrap resamples (default 500)")
    p.add_argument("--seed", type=int, default=0, help="bootstrap seed")
    p.add_argument("--test-networks", nargs="+", metavar="NAME", help="the networks of the test split")
    p.add_argument("--api-key", help="API key, when the server asks for one")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=guard(_beta))

    p = sub.add_parser(
        "beta-loop",
        help="closed-loop beta: golden-section search of the PORA planner's collisions + conflicts over beta",
        description="The paper's simulation-based calibration, argmin_beta J(beta): the PORA planner (`pora plan`) "
        "drives the same episodes (scenarios x levels x stress families x calibration seeds, lockstep timing by "
        "default) once per beta, sending beta with every request; J = collision weight x collisions + "
        "conflicts, per episode. Golden section on --beta-range after both ends; interval by a paired bootstrap "
        "over episodes. Then every --candidates beta and the chosen one on the test seeds. Writes "
        "OUT/beta_loop.json and OUT/beta_loop.png; rerun the same command to resume (episodes under OUT/).",
    )
    from sim_client.planner.cli import _common as planner_common
    from sim_client.planner.evaluate_cli import add_plan_args

    planner_common(p)
    add_plan_args(p)
    p.set_defaults(timing="lockstep")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--first-seed", type=int, default=0, help="the first calibration seed (default 0)")
    p.add_argument("--calibration-seeds", type=positive_int, default=3, help="seeds that choose beta (default 3)")
    p.add_argument("--test-seeds", type=int, default=3, help="seeds after them that compare the candidates")
    p.add_argument("--beta-range", type=float, nargs=2, default=[0.0, 10.0], metavar=("LO", "HI"), help="default 0 10")
    p.add_argument("--evaluations", type=positive_int, default=6, help="golden-section evaluations (default 6)")
    p.add_argument("--collision-weight", type=float, default=1.0, help="a collision counts as this many conflicts")
    p.add_argument(
        "--candidates",
        nargs="*",
        metavar="NAME=BETA",
        default=["labelled=0"],
        help="other betas to compare on the test seeds, e.g. labelled=0 separation=10",
    )
    p.add_argument("--bootstrap", type=positive_int, default=500, help="bootstrap resamples (default 500)")
    p.add_argument("--seed", type=int, default=0, help="bootstrap seed")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=guard(_beta_loop))

    p = sub.add_parser(
        "correlation",
        help="dP at the peak cell against the change in distance to its occupant (Pearson, Fisher z)",
        description="For every frame, score the candidate with /pora (served model) and fetch the heatmaps; "
        "correlate dP = H_k - H_{k-1} at the peak cell with the change of the centre-to-centre distance to "
        "the participant occupying it, per family and pooled with Fisher's z. Writes OUT/correlation.json.",
    )
    p.add_argument("--corpus", required=True, help="a folder from `pora study corpus`")
    p.add_argument("--server", required=True, help="the server's REST base URL")
    p.add_argument("--out", required=True, help="output folder")
    add_frame_selection(p)
    p.add_argument("--api-key", help="API key, when the server asks for one")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=guard(_correlation))

    p = sub.add_parser(
        "rates",
        help="collision counts of stress families at given severities and frequencies",
        description="Simulate each scenario and level once per (severity, frequency) with SUMO's collision "
        "detector (junctions included) and print the distinct colliding pairs.",
    )
    p.add_argument("--scenarios", required=True, help="a catalogue folder")
    p.add_argument("--only", nargs="+", metavar="NAME", help="use only these scenarios")
    p.add_argument("--levels", type=levels, default=("free",), help="demand levels (default free)")
    p.add_argument("--sim-s", type=positive_float, default=300.0, help="simulated seconds (default 300)")
    p.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    p.add_argument("--work", default="/tmp/pora-study-rates", help="folder for the stressed route files")
    p.add_argument("--json", help="also write the rows as JSON here")
    add_stress_args(p, many=True)
    p.set_defaults(func=guard(_rates))
