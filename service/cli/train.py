"""`pora train`: the learned occupancy predictor's phases, the pipeline, evaluation and export.

    pora train decoder-gan | encoder | finetune-decoder | end-to-end  --data DIR --out RUN [--init W]
    pora train pipeline --data DIR --out RUN [--export NAME/VERSION --heldout DIR ...]
    pora train evaluate [--model NAME/VERSION | --weights W] [--prior P] --data DIR ... --recordings DIR ...
    pora train export --run RUN --name NAME --version VERSION --heldout DIR [--real DIR]
    pora train compare --data DIR --out RUN [--seeds 3 --scale 0.3]
    pora train calibrate-beta --model NAME/VERSION --data DIR [--labels sumo|overlap] [--write]
    pora train fit-prior --data DIR [DIR ...] --out FILE [--validate DIR ...] [--report DIR] [--store NAME/VERSION]

Datasets are folders in the Argoverse 2 layout (`pora sim dataset`, or the real data); each is
cached once (features, kinematic prior, targets) under --cache-dir. Every PhaseConfig and
ModelConfig field is a flag (`--batch-size 8`, `--d-model 64`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import Any

from service.contract.errors import BadInput

__all__ = ["register"]

PHASE_NAMES = ("decoder-gan", "encoder", "finetune-decoder", "end-to-end")
MODEL_FLAGS = (
    "d_model",
    "heads",
    "track_layers",
    "scene_layers",
    "latent_hw",
    "latent_channels",
    "head_channels",
    "prior",
    "prior_logit_clip",
    "prior_spec",
    "prior_sha256",
    "gate",
)


def _bool(v: str) -> bool:
    if v.lower() in ("1", "true", "yes", "on"):
        return True
    if v.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true/false, got {v!r}")


def _add_dataclass_flags(
    p: argparse.ArgumentParser, cls: Any, only: tuple[str, ...] | None = None, prefix: str = ""
) -> None:
    for f in dataclasses.fields(cls):
        if only is not None and f.name not in only:
            continue
        if f.type not in ("int", "float", "str", "bool", int, float, str, bool):
            continue
        kind: Any = {"int": int, "float": float, "str": str, "bool": _bool}.get(str(f.type), f.type)
        p.add_argument(
            f"--{prefix}{f.name.replace('_', '-')}",
            dest=f"{prefix}{f.name}",
            type=kind,
            default=None,
            help=f"{cls.__name__}.{f.name} (default: the phase's default, {f.default!r})",
        )


def _overrides(args: argparse.Namespace, cls: Any, only: tuple[str, ...] | None = None) -> dict[str, Any]:
    out = {}
    for f in dataclasses.fields(cls):
        if only is not None and f.name not in only:
            continue
        v = getattr(args, f.name, None)
        if v is not None:
            out[f.name] = v
    return out


def _common(p: argparse.ArgumentParser) -> None:
    from service.occupancy.networks import ModelConfig
    from service.training.config import PhaseConfig

    p.add_argument(
        "--data",
        type=Path,
        action="append",
        required=True,
        help="dataset folder in the Argoverse 2 layout (repeatable: datasets are pooled)",
    )
    p.add_argument("--out", type=Path, required=True, help="run folder (resumed when it exists)")
    p.add_argument(
        "--cache-dir", type=Path, default=None, help="feature cache (default $PORA_CACHE_DIR or ~/.cache/pora)"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument(
        "--recordings",
        type=Path,
        action="append",
        default=[],
        help="real recordings folder (Argoverse 1, CommonRoad, ETH/UCY) trained on: its training split "
        "(the fitted prior's: 19 in 20 recordings by id hash); repeatable",
    )
    p.add_argument(
        "--stop-data",
        type=Path,
        action="append",
        default=[],
        help="early stopping on this Argoverse 2 layout set (a held-out network; never holdout/); repeatable",
    )
    p.add_argument(
        "--stop-recordings",
        type=Path,
        action="append",
        default=[],
        help="early stopping on this recordings folder's validation split (1 in 20 recordings); repeatable",
    )
    _add_dataclass_flags(p, PhaseConfig)
    _add_dataclass_flags(p, ModelConfig, MODEL_FLAGS)


def _model_config(args: argparse.Namespace) -> Any:
    from service.occupancy.networks import ModelConfig

    ov = _overrides(args, ModelConfig, MODEL_FLAGS)
    if ov.get("prior") == "fitted":
        ov.setdefault("prior_spec", "pora-prior/1")
        if "prior_sha256" not in ov:  # the stored prior's own digest (checked again when the model loads)
            from service.occupancy.prior_store import load_prior

            ov["prior_sha256"] = load_prior(ov["prior_spec"]).digest()
    return ModelConfig(**ov)


def _all_caches(args: argparse.Namespace, mcfg: Any) -> tuple[list[Path], dict[str, list[Path]]]:
    """(training caches: --data and --recordings' training splits, stopping caches by set name)."""
    from service.training.pipeline import cache_paths, recording_cache_paths

    _guard_holdout([*args.data, *args.stop_data, *args.recordings, *args.stop_recordings])
    caches = cache_paths(args.data, mcfg, args.cache_dir, progress=not args.quiet)
    caches += recording_cache_paths(args.recordings, "train", mcfg, args.cache_dir, progress=not args.quiet)
    stop: dict[str, list[Path]] = {}
    for d in args.stop_data:
        stop[Path(d).name] = cache_paths([d], mcfg, args.cache_dir, progress=not args.quiet)
    for d in args.stop_recordings:
        stop[f"{Path(d).name}-validation"] = recording_cache_paths(
            [d], "validation", mcfg, args.cache_dir, progress=not args.quiet
        )
    return caches, stop


def _guard_holdout(paths: list[Path]) -> None:
    from service.training.cache import dataset_info
    from service.training.recording_cache import EVALUATION_ONLY

    for d in paths:
        if EVALUATION_ONLY & set(Path(d).resolve().parts) or (Path(d).is_dir() and dataset_info(d).get("holdout")):
            raise BadInput(f"--data {d} is holdout data: evaluation only, never training (SPEC section 10)")


def _phase(args: argparse.Namespace) -> int:
    from service.training.config import PhaseConfig
    from service.training.phases import run_phase
    from service.training.pipeline import phase_config

    mcfg = _model_config(args)
    caches, stop = _all_caches(args, mcfg)
    cfg = phase_config(args.phase, _overrides(args, PhaseConfig), baseline=args.baseline, recipe=args.recipe)
    summary = run_phase(
        args.phase,
        cfg,
        mcfg,
        caches,
        args.out,
        init=args.init,
        baseline=args.baseline,
        progress=not args.quiet,
        stop_caches=stop or None,
    )
    print(json.dumps(summary, indent=1))
    return 0


def _pipeline(args: argparse.Namespace) -> int:
    from service.training.config import PhaseConfig
    from service.training.pipeline import run_baseline, run_pipeline

    mcfg = _model_config(args)
    if args.stop_data or args.stop_recordings:
        raise BadInput("--stop-data/--stop-recordings: early stopping is for single phases (pora train end-to-end)")
    caches, _ = _all_caches(args, mcfg)
    ov = _overrides(args, PhaseConfig)
    if args.baseline:
        result = run_baseline(caches, args.out, mcfg, ov, args.scale, progress=not args.quiet)
    else:
        result = run_pipeline(caches, args.out, mcfg, ov, args.scale, args.skip_end_to_end, progress=not args.quiet)
    (Path(args.out) / "pipeline.json").write_text(
        json.dumps({**result, "model": mcfg.to_dict(), "datasets": [str(d) for d in args.data]}, indent=1)
    )
    print(json.dumps(result, indent=1))
    if args.export:
        from service.training.export import export_run

        name, version = args.export.split("/", 1)
        manifest = export_run(
            Path(args.out),
            name,
            version,
            args.heldout or [],
            args.real or [],
            check_set=args.check_set,
            cache_dir=args.cache_dir,
            progress=not args.quiet,
            promote=args.promote,
            calibrate_on=args.data,
        )
        print(json.dumps(manifest["evaluation"]["summary"], indent=1))
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from service.occupancy.kinematic import KinematicPredictor
    from service.occupancy.predictor import Predictor
    from service.occupancy.prior_eval import ConstantVelocityFootprint
    from service.training.evaluation_report import evaluate_sets, format_markdown, format_tables

    if not args.data and not args.recordings and not args.validation_recordings:
        raise BadInput("--data: give at least one --data or --recordings set")
    if args.bootstrap != 0 and args.bootstrap < 2:
        raise BadInput(f"--bootstrap: 0 (none) or at least 2 resamples, got {args.bootstrap}")
    predictors: dict[str, Predictor] = {}
    if args.weights is not None or args.model is not None:
        predictors["learned"] = _learned(args.weights, args.model)
    if args.prior != "none":
        try:
            predictors["fitted-prior"] = _fitted_prior(args.prior)
        except (LookupError, OSError, ValueError) as exc:
            raise BadInput(f"--prior: {exc}") from None
    predictors["kinematic"] = KinematicPredictor()
    predictors["cv-footprint"] = ConstantVelocityFootprint()
    res = evaluate_sets(
        predictors,
        args.data,
        args.recordings,
        args.limit,
        not args.quiet,
        plots=args.plots,
        validation_recordings=args.validation_recordings,
        n_boot=args.bootstrap,
        seed=args.seed,
    )
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1) + "\n")
    if args.markdown:
        Path(args.markdown).write_text(format_markdown(res))
    print(format_tables(res))
    return 0


def _learned(weights: Path | None, model: str | None) -> Any:
    """A run's weights (its config.json beside them) or a stored model, as a LearnedPredictor."""
    if model is not None:
        from service.occupancy.stored import load_predictor

        return load_predictor(model)
    from safetensors.torch import load_file

    from service.occupancy.learned import LearnedPredictor
    from service.occupancy.networks import ModelConfig, OccupancyNet

    assert weights is not None
    cfg = ModelConfig.from_dict(json.loads((Path(weights).parent / "config.json").read_text())["model"])
    net = OccupancyNet(cfg)
    net.load_state_dict(load_file(str(weights)))
    from service.occupancy.stored import model_prior

    return LearnedPredictor(net, "learned", Path(weights).parent.name, prior_source=model_prior(cfg))


def _fitted_prior(spec: str) -> Any:
    """A fit-prior JSON file, or a prior stored in the model store as NAME/VERSION."""
    from service.occupancy.fitted_prior import FittedPriorParams, FittedPriorPredictor

    if Path(spec).is_file():
        return FittedPriorPredictor(FittedPriorParams.load(Path(spec)))
    from service.occupancy.prior_store import load_prior

    return FittedPriorPredictor(load_prior(spec))


def _export(args: argparse.Namespace) -> int:
    from service.training.export import export_run

    manifest = export_run(
        args.run,
        args.name,
        args.version,
        args.heldout,
        args.real or [],
        check_set=args.check_set,
        cache_dir=args.cache_dir,
        calibrate_on=args.calibrate_on or [],
        progress=not args.quiet,
        promote=args.promote,
    )
    print(json.dumps({k: manifest[k] for k in ("name", "version", "evaluation")}, indent=1))
    return 0


def _export_candidate(args: argparse.Namespace) -> int:
    from service.training.export_candidate import export_candidate

    evaluation = json.loads(Path(args.evaluation).read_text())
    missing = [s for s in args.real_set if s not in evaluation["sets"]]
    if missing:
        raise BadInput(f"--real-set: {missing} not in the evaluation's sets {sorted(evaluation['sets'])}")
    bench = None
    if args.bench is not None:
        res = json.loads(Path(args.bench).read_text())["results"]
        if "encoder+decoder_against_b1" not in res:
            raise BadInput("--bench: no 'encoder+decoder_against_b1' result (run pora bench model --against ...)")
        bench = res["encoder+decoder_against_b1"]
    manifest = export_candidate(
        args.run,
        args.name,
        args.version,
        evaluation,
        args.real_set,
        bench=bench,
        promote=args.promote,
        notes={"evaluation_json": str(args.evaluation), "bench_json": str(args.bench) if args.bench else None},
        overwrite=args.overwrite,
    )
    t = manifest["targets"]
    print(json.dumps({"name": manifest["name"], "version": manifest["version"], "targets_met": t["met"]}, indent=1))
    for c in t["checks"]:
        print(f"  {'ok  ' if c['ok'] else 'FAIL'} {c['check']}")
    print("promoted to production" if args.promote and t["met"] else "stays a candidate (production unchanged)")
    return 0


def _calibrate(args: argparse.Namespace) -> int:
    from model_store.store import ModelStore
    from service.occupancy.stored import load_predictor
    from service.training.collisions import calibrate_beta

    _guard_holdout(args.data)
    store = ModelStore()
    name, version = store.resolve(args.model)
    params = calibrate_beta(
        args.data,
        load_predictor(f"{name}/{version}"),
        progress=not args.quiet,
        labels=args.labels,
        exclude_scenarios=args.exclude_scenario or [],
    )
    if args.write:
        store.update_manifest(f"{name}/{version}", calibrated_params=params)
    print(json.dumps(params, indent=1))
    return 0


def _compare(args: argparse.Namespace) -> int:
    from service.training.compare import compare

    mcfg = _model_config(args)
    if args.stop_data or args.stop_recordings:
        raise BadInput("--stop-data/--stop-recordings: early stopping is for single phases (pora train end-to-end)")
    caches, _ = _all_caches(args, mcfg)
    from service.training.config import PhaseConfig

    ov = {k: v for k, v in _overrides(args, PhaseConfig).items() if k != "seed"}
    res = compare(caches, args.out, mcfg, list(range(args.seeds)), args.scale, progress=not args.quiet, overrides=ov)
    print(json.dumps({k: res[k] for k in ("target_val_bce", "recipes", "welch")}, indent=1))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "train",
        help="train and evaluate the learned occupancy predictor",
        description=sys.modules[__name__].__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(dest="train_command", metavar="PHASE")
    for name in PHASE_NAMES:
        q = sub.add_parser(name, help=f"run the {name} phase")
        _common(q)
        q.add_argument("--init", type=Path, default=None, help="start from these weights (a phase's model.safetensors)")
        q.add_argument(
            "--baseline", action="store_true", help="(end-to-end) the paper's baseline defaults: from scratch, BCE only"
        )
        q.add_argument(
            "--recipe",
            choices=["v1", "v2"],
            default="v1",
            help="phase defaults: v1 (pora-occupancy/1's), v2 (end-to-end on the fitted prior with the gate, "
            "augmentation, residual penalty and early stopping: pora-occupancy/2, docs/model.md)",
        )
        q.set_defaults(func=_phase, phase=name)
    q = sub.add_parser("pipeline", help="all phases in order (the shipped model's recipe)")
    _common(q)
    q.add_argument("--scale", type=float, default=1.0, help="multiply every phase's steps (0.1 = smoke run)")
    q.add_argument("--skip-end-to-end", action="store_true", help="stop after decoder fine-tuning")
    q.add_argument("--baseline", action="store_true", help="instead: the end-to-end baseline (no pretraining)")
    q.add_argument("--export", default=None, help="NAME/VERSION: evaluate and write the model into the store")
    q.add_argument("--heldout", type=Path, action="append", help="held-out dataset(s) for the export's evaluation")
    q.add_argument("--real", type=Path, action="append", help="real Argoverse 2 sample(s) for the export's evaluation")
    q.add_argument("--check-set", type=Path, default=None, help="small held-out set whose figures the tests reproduce")
    q.add_argument("--promote", action="store_true", help="make it production if it beats the kinematic baseline")
    q.set_defaults(func=_pipeline)
    q = sub.add_parser(
        "evaluate",
        help="per set and waypoint: learned, fitted prior, kinematic and constant-velocity side by side",
        description="Score each predictor through its serving path on each set and print, per set and per "
        "waypoint (0.5 ... 3 s) and averaged, PR-AUC, soft-IoU, Brier, ECE (15 bins) and the non-drivable "
        "share: the learned model (--weights or --model; left out without either), the fitted prior "
        "(--prior), today's kinematic predictor and the constant-velocity footprint. --data takes Argoverse 2 "
        "layout datasets, --recordings any recordings folder the readers know (ScenarioNet pickles, "
        "CommonRoad, ETH/UCY, Argoverse 1).",
    )
    q.add_argument("--weights", type=Path, default=None, help="a run's model.safetensors (with its config.json)")
    q.add_argument("--model", default=None, help="or a stored model: production or NAME/VERSION")
    q.add_argument(
        "--prior",
        default="pora-prior/1",
        help="the fitted prior: a stored NAME/VERSION or a fit-prior JSON file; 'none' to leave it out "
        "(default pora-prior/1)",
    )
    q.add_argument("--data", type=Path, action="append", default=[], help="Argoverse 2 layout dataset(s)")
    q.add_argument("--recordings", type=Path, action="append", default=[], help="recordings folder(s) or files")
    q.add_argument(
        "--validation-recordings",
        type=Path,
        action="append",
        default=[],
        help="recordings folder(s) scored on their validation split only (1 in 20 recordings by id hash: "
        "the ones the fitted prior and a model trained with --recordings never saw)",
    )
    q.add_argument("--cache-dir", type=Path, default=None)
    q.add_argument("--limit", type=int, default=None, help="score only the first N samples of each set")
    q.add_argument("--plots", type=Path, default=None, help="write reliability diagrams and example heatmaps here")
    q.add_argument(
        "--bootstrap",
        type=int,
        default=1000,
        help="resamples of each set's scenes for the 95 %% intervals and the paired differences (learned - "
        "fitted prior, learned - constant velocity, fitted prior - kinematic); 0 for none (default 1000)",
    )
    q.add_argument("--seed", type=int, default=0, help="the bootstrap's seed (default 0)")
    q.add_argument(
        "--markdown", type=Path, default=None, help="also write the intervals and paired differences as markdown tables"
    )
    q.add_argument("--json", type=Path, default=None, help="also write the result here")
    q.add_argument("--quiet", action="store_true")
    q.set_defaults(func=_evaluate)
    q = sub.add_parser("export", help="evaluate a finished run and write it into the model store")
    q.add_argument("--run", type=Path, required=True, help="a pipeline run folder (pipeline.json)")
    q.add_argument("--name", required=True)
    q.add_argument("--version", required=True)
    q.add_argument("--heldout", type=Path, action="append", required=True, help="held-out dataset(s)")
    q.add_argument("--real", type=Path, action="append", help="real Argoverse 2 sample folder(s)")
    q.add_argument(
        "--calibrate-on",
        type=Path,
        action="append",
        help="training dataset(s) whose collision episodes calibrate beta (never holdout data)",
    )
    q.add_argument("--promote", action="store_true", help="make it production if it beats the kinematic baseline")
    q.add_argument("--check-set", type=Path, default=None, help="small held-out set whose figures the tests reproduce")
    q.add_argument("--cache-dir", type=Path, default=None)
    q.add_argument("--quiet", action="store_true")
    q.set_defaults(func=_export)
    q = sub.add_parser(
        "export-candidate",
        help="store a finished single-phase run (recipe v2) with its evaluation; promote only if item 7 is met",
    )
    q.add_argument("--run", type=Path, required=True, help="the phase's run folder (config.json, done.json)")
    q.add_argument("--name", required=True)
    q.add_argument("--version", required=True)
    q.add_argument("--evaluation", type=Path, required=True, help="`pora train evaluate --json` of this run")
    q.add_argument(
        "--real-set", action="append", default=[], help="a set of the evaluation that is real recordings (3 s targets)"
    )
    q.add_argument("--bench", type=Path, default=None, help="`pora bench model --against pora-occupancy/1` JSON")
    q.add_argument("--promote", action="store_true", help="make it production if every item-7 target is met")
    q.add_argument(
        "--overwrite",
        action="store_true",
        help="replace NAME/VERSION (the same run stored again, e.g. with the bench figures measured on it)",
    )
    q.set_defaults(func=_export_candidate)
    q = sub.add_parser("compare", help="modular pipeline vs end-to-end baseline over seeds (Welch's t-test)")
    _common(q)
    q.add_argument("--seeds", type=int, default=3, help="seeds 0..N-1 for each recipe")
    q.add_argument("--scale", type=float, default=0.3, help="multiply every phase's steps")
    q.set_defaults(func=_compare)
    q = sub.add_parser("calibrate-beta", help="calibrate the Cox beta on collision episodes of training datasets")
    q.add_argument("--model", required=True, help="stored model (production or NAME/VERSION)")
    q.add_argument("--data", type=Path, action="append", required=True, help="training dataset(s) to search")
    q.add_argument(
        "--labels",
        choices=["sumo", "overlap"],
        default="sumo",
        help="collision episodes from SUMO's collision list, labelled with SUMO's times (default), "
        "or from footprint overlaps in the recorded futures",
    )
    q.add_argument(
        "--exclude-scenario",
        action="append",
        metavar="NAME",
        help="skip this scenario's samples (e.g. the model's held-out networks); repeatable",
    )
    q.add_argument("--write", action="store_true", help="record the result in the model's manifest")
    q.add_argument("--quiet", action="store_true")
    q.set_defaults(func=_calibrate)
    from service.cli.prior import register_fit_prior

    register_fit_prior(sub)
    p.set_defaults(func=lambda a: (p.print_help(), 0)[1] if a.train_command is None else 2)
