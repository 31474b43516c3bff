"""Write a finished pipeline run into the model store, with its provenance and evaluation.

The manifest (SPEC section 9) records the architecture, grid and horizon, the training data
(every dataset's scenarios, sample counts and content hash), the phases run (steps, wall time,
final validation loss), the evaluation on held-out data beside the kinematic baseline (and the
real Argoverse 2 sample), the check-set figures the tests reproduce, the calibrated PORA
parameters, and the weights' sha256. `promote` points `production` at it only if it beats the
kinematic baseline on every held-out dataset (mean PR-AUC and Soft-IoU) with a non-drivable
share of at most 0.5 %.
"""

from __future__ import annotations

import json
import platform
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file

from model_store.store import ModelStore
from service.occupancy.kinematic import KinematicPredictor
from service.occupancy.learned import LearnedPredictor, model_grid
from service.occupancy.networks import ModelConfig, OccupancyNet
from service.occupancy.predictor import Predictor
from service.training.cache import dataset_info
from service.training.evaluate import beats_baseline, evaluate_predictors

__all__ = ["export_run", "load_run_predictor"]


def load_run_predictor(run: Path) -> tuple[LearnedPredictor, dict[str, Any]]:
    info = json.loads((Path(run) / "pipeline.json").read_text())
    cfg = ModelConfig.from_dict(info["model"])
    net = OccupancyNet(cfg)
    net.load_state_dict(load_file(info["weights"]))
    return LearnedPredictor(net, "learned", "run"), info


def _strip(result: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in result.items() if not k.startswith("_")}


def export_run(
    run: Path,
    name: str,
    version: str,
    heldout: Sequence[Path],
    real: Sequence[Path] = (),
    check_set: Path | None = None,
    cache_dir: Path | None = None,
    calibrate_on: Sequence[Path] = (),
    progress: bool = True,
    promote: bool = False,
    store: ModelStore | None = None,
    beta: dict[str, Any] | None = None,
) -> dict[str, Any]:
    store = store or ModelStore()
    predictor, info = load_run_predictor(run)
    cfg = predictor.cfg
    preds: dict[str, Predictor] = {"learned": predictor, "kinematic": KinematicPredictor()}

    def ev(which: dict[str, Predictor], datasets: Sequence[Path]) -> dict[str, Any]:
        return _strip(
            evaluate_predictors(
                which, datasets, cfg.steps, cfg.dt_s, model_grid(cfg), cfg.features.history_steps, progress=progress
            )
        )

    held = ev(preds, heldout) if heldout else {"datasets": {}}
    real_res = ev(preds, real) if real else {"datasets": {}}
    verdict = beats_baseline(held, "learned") if heldout else {}
    passes = bool(verdict) and all(v["beats"] and v["non_drivable_ok"] for v in verdict.values())
    check = ev({"learned": predictor}, [check_set]) if check_set else None
    if beta is None and calibrate_on:
        from service.training.collisions import calibrate_beta

        beta = calibrate_beta(calibrate_on, predictor, progress=progress)
    phases = []
    for p in info["phases"]:
        phases.append({k: p[k] for k in ("phase", "baseline", "steps", "wall_s", "train_samples", "final", "device")})
    manifest: dict[str, Any] = {
        "description": "PORA occupancy predictor: attention encoder + GAN-pretrained decoder conditioned on the "
        "kinematic prior and the drivable area (docs/model.md)",
        "architecture": {
            "kind": "occupancy-net",
            "config": cfg.to_dict(),
            "parameters": sum(p.numel() for p in predictor.net.parameters()),
        },
        "grid": model_grid(cfg).__dict__ | {"frame": "ego at t0"},
        "horizon": {"steps": cfg.steps, "dt_s": cfg.dt_s, "history_s": cfg.features.history_steps * 0.1},
        "training_data": [dataset_info(Path(d)) for d in info["datasets"]],
        "phases": phases,
        "evaluation": {
            "heldout": held,
            "real": real_res,
            "verdict": verdict,
            "passes": passes,
            "summary": {
                ds: {p: r["mean"] for p, r in d["predictors"].items()}
                for ds, d in {**held["datasets"], **real_res["datasets"]}.items()
            },
        },
        "check_set": None
        if check is None
        else {
            "path": str(check_set),
            "samples": next(iter(check["datasets"].values()))["samples"],
            "mean": next(iter(check["datasets"].values()))["predictors"]["learned"]["mean"],
        },
        "calibrated_params": beta
        or {"beta": 1.0, "calibrated": False, "note": "SPEC default; no collision episodes were calibrated on"},
        "trained_on": {"torch": torch.__version__, "python": platform.python_version(), "machine": platform.machine()},
    }
    stored = store.add(name, version, predictor.net.state_dict(), manifest)
    if promote and passes:
        store.promote(f"{name}/{version}")
    return stored
