"""`pora train fit-prior`: fit the kinematic prior's spread to recorded motion and report its calibration.

pora train fit-prior --data DIR [DIR ...] --out FILE [--validate DIR ...] [--report DIR] [--store NAME/VERSION]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["register_fit_prior"]

# folders that are evaluation only (data/README.md): the hold-out tree and the real Argoverse 2 Austin scenario
EVALUATION_ONLY = {"holdout", "austin-0a1e6f0a"}

DESCRIPTION = """\
Fit the spread of the kinematic prior (sigma along and across the heading, per horizon
0.5 ... 3 s) as a function of participant class, speed and acceleration, by minimum Brier
score on the recorded motion in --data (service/occupancy/prior_fit.py), and write the
parameters as JSON to --out.

--data takes training folders of any of these kinds (detected from their contents):
  Argoverse 2 layout samples (`pora sim dataset`), the Argoverse 1 forecasting parquet's
  folder, CommonRoad XML folders, ETH/UCY text files. Hold-out data (a path through a
  'holdout' folder, or the Argoverse 2 Austin scenario) is refused: evaluation only.
1 in 20 recordings of --data (by a hash of its id) is held back from the fit and scored.

Calibration is reported per set and per horizon on the heatmap grid (Brier, ECE with 15
equal-width bins, PR-AUC, soft-IoU), for the fitted prior beside today's kinematic
predictor and the constant-velocity footprint: on that validation split and on each
--validate set (evaluation only; ScenarioNet pickles allowed there). --report DIR writes
report.json and one reliability diagram PNG per set (a panel per horizon).
--store NAME/VERSION also writes the tables into the model store (safetensors + manifest).
"""


def register_fit_prior(sub: argparse._SubParsersAction) -> None:
    q = sub.add_parser(
        "fit-prior",
        help="fit the kinematic prior's spread (min Brier) and report its calibration",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    q.add_argument("--data", type=Path, nargs="+", action="extend", required=True, help="training folder(s)")
    q.add_argument("--out", type=Path, required=True, help="the fitted parameters (JSON)")
    q.add_argument("--validate", type=Path, nargs="+", action="extend", default=[], help="evaluation set(s)")
    q.add_argument("--report", type=Path, default=None, help="write report.json and reliability PNGs here")
    q.add_argument("--store", default=None, metavar="NAME/VERSION", help="also add the prior to the model store")
    q.add_argument("--store-root", type=Path, default=None, help="model store folder (default: the repository's)")
    q.add_argument("--limit", type=int, default=None, help="at most N scenes per --data folder")
    q.add_argument("--eval-limit", type=int, default=150, help="at most N scenes per set scored on the grid")
    q.add_argument("--min-count", type=int, default=40, help="fewest samples a bin is fitted on alone")
    q.add_argument("--quiet", action="store_true", help="no progress bars")
    q.set_defaults(func=_fit_prior)


def _bad(field: str, msg: str) -> int:
    print(f"error: {field}: {msg}", file=sys.stderr)
    return 2


def _cases(path: Path, limit: int, split: str | None, quiet: bool) -> list[Any]:
    from tqdm import tqdm

    from service.occupancy.prior_eval import recording_case
    from service.occupancy.prior_fit import _is_validation, recording_views

    out = []
    views = recording_views(path, with_map=True)
    for rec, t0, ego in tqdm(views, desc=f"score {path.name}", disable=quiet, unit="scene"):
        if split is not None and not _is_validation(rec.recording_id.split("@")[0]):
            continue
        try:
            out.append(recording_case(rec, t0, ego))
        except ValueError:
            continue
        if len(out) >= limit:
            break
    return out


def _table(name: str, accs: dict[str, Any]) -> dict[str, Any]:
    res: dict[str, Any] = {}
    print(f"\n{name}")
    print(
        f"  {'predictor':14s} {'metric':10s} "
        + " ".join(f"{t:>7.1f}s" for t in (0.5, 1.0, 1.5, 2.0, 2.5, 3.0))
        + "    mean"
    )
    for pname, acc in accs.items():
        s = acc.summary()
        res[pname] = s
        for m in ("pr_auc", "soft_iou", "brier", "ece"):
            vals = s["per_step"][m]
            fmt = "{:8.3f}" if m in ("pr_auc", "soft_iou") else "{:8.5f}"
            print(f"  {pname:14s} {m:10s} " + " ".join(fmt.format(v) for v in vals) + " " + fmt.format(s["mean"][m]))
    return res


def _fit_prior(args: argparse.Namespace) -> int:
    from service.occupancy.fitted_prior import FittedPriorPredictor
    from service.occupancy.kinematic import KinematicPredictor
    from service.occupancy.predictor import Predictor
    from service.occupancy.prior_eval import ConstantVelocityFootprint, reliability_png, score
    from service.occupancy.prior_fit import collect, fit_prior, source_kind

    for d in args.data:
        if EVALUATION_ONLY & set(Path(d).resolve().parts):
            return _bad("--data", f"{d} is hold-out data: evaluation only, never fitted on")
        try:
            if source_kind(d) == "scenarionet":
                return _bad("--data", f"{d}: ScenarioNet pickles here are the hold-out recordings (use --validate)")
        except ValueError as exc:
            return _bad("--data", str(exc))
    for d in args.validate:
        try:
            source_kind(d)
        except ValueError as exc:
            return _bad("--validate", str(exc))
    if args.store is not None:
        from model_store.store import ModelStore

        if args.store.count("/") != 1 or not all(args.store.split("/")):
            return _bad("--store", f"{args.store!r} is not NAME/VERSION")
        target = ModelStore(args.store_root).path(*args.store.split("/"))
        if target.exists():
            return _bad("--store", f"{args.store} exists in {target.parent.parent} (models are immutable)")
    try:
        ms = collect(args.data, "train", args.limit, progress=not args.quiet)
    except ValueError as exc:
        return _bad("--data", str(exc))
    print(f"fitting on {len(ms)} participant states from {len(ms.sources)} sources", file=sys.stderr)
    params = fit_prior(ms, min_count=args.min_count)
    prov = dict(params.provenance or {})
    prov["data"] = [str(d) for d in args.data]
    params = type(params)(params.times_s, params.sigma_long, params.sigma_lat, params.counts, params.sigma_0_m, prov)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    params.save(args.out)
    print(f"wrote {args.out} (sha256 {params.digest()[:12]})", file=sys.stderr)

    preds: dict[str, Predictor] = {
        "fitted-prior": FittedPriorPredictor(params),
        "kinematic": KinematicPredictor(),
        "cv-footprint": ConstantVelocityFootprint(),
    }
    report: dict[str, Any] = {"prior": str(args.out), "sha256": params.digest(), "sets": {}}
    sets = [(f"validation split of {d.name}", d, "validation") for d in args.data] + [
        (f"evaluation {d.name}", d, None) for d in args.validate
    ]
    for label, d, split in sets:
        cases = _cases(d, args.eval_limit, split, args.quiet)
        if not cases:
            print(f"\n{label}: no scenes", file=sys.stderr)
            continue
        accs = score(cases, preds)
        report["sets"][label] = {"scenes": len(cases), **_table(f"{label} ({len(cases)} scenes)", accs)}
        if args.report:
            args.report.mkdir(parents=True, exist_ok=True)
            png = args.report / ("reliability-" + label.replace(" ", "-").replace("/", "_") + ".png")
            reliability_png(accs, png, title=f"{label}: reliability per horizon")
            report["sets"][label]["reliability_png"] = str(png)
    report["verdict"] = verdict(report)
    report["passes"] = bool(report["verdict"]) and all(v["beats"] for v in report["verdict"].values())
    if args.report:
        (args.report / "report.json").write_text(json.dumps(report, indent=1, default=_jsonable) + "\n")
        print(f"wrote {args.report / 'report.json'}", file=sys.stderr)
    if args.store:
        from service.occupancy.prior_store import store_prior

        spec = store_prior(params, args.store, report, root=args.store_root)
        print(f"stored {spec}", file=sys.stderr)
    return 0


def verdict(report: dict[str, Any]) -> dict[str, Any]:
    """Per evaluation set (the --validate ones, not the validation splits): does the fitted prior beat
    today's kinematic predictor in mean PR-AUC and soft-IoU? `passes` (what `pora models promote`
    checks) is every set's yes."""
    out: dict[str, Any] = {}
    for name, s in report["sets"].items():
        if not name.startswith("evaluation "):
            continue
        f, k = s["fitted-prior"]["mean"], s["kinematic"]["mean"]
        out[name] = {
            "pr_auc": [f["pr_auc"], k["pr_auc"]],
            "soft_iou": [f["soft_iou"], k["soft_iou"]],
            "beats": bool(f["pr_auc"] > k["pr_auc"] and f["soft_iou"] > k["soft_iou"]),
        }
    return out


def _jsonable(o: object) -> object:
    if isinstance(o, np.ndarray | np.generic):
        return o.tolist()
    raise TypeError(type(o))
