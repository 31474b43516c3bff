"""`pora study`: the labelled corpus, the separation study and the stress collision rates (SPEC 10a)."""

from __future__ import annotations

import argparse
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

        labels = read_labels(corpus, args.frame_stride)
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
    labels = read_labels(corpus, args.frame_stride)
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
    labels = read_labels(corpus, args.frame_stride)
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


# ----------------------------------------------------------------------------- parser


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
    p.add_argument("--frame-stride", type=positive_int, default=1, help="score every n-th frame (default 1: all)")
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
    p.add_argument("--frame-stride", type=positive_int, default=1, help="use every n-th frame (default 1)")
    p.add_argument("--bootstrap", type=positive_int, default=500, help="bootstrap resamples (default 500)")
    p.add_argument("--seed", type=int, default=0, help="bootstrap seed")
    p.add_argument("--test-networks", nargs="+", metavar="NAME", help="the networks of the test split")
    p.add_argument("--api-key", help="API key, when the server asks for one")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=guard(_beta))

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
    p.add_argument("--frame-stride", type=positive_int, default=1, help="use every n-th frame (default 1)")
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
