"""A finished single-phase run (`pora train end-to-end --recipe v2`) -> the model store, with its manifest.

The manifest (SPEC section 9) records the architecture (with the fitted prior it reads: store
spec and sha256), grid and horizon, the training and stopping data (content hashes), the phase
(steps, wall time, early stopping curve, where it started from), the evaluation of
`pora train evaluate` per set (the learned model beside the fitted prior, today's kinematic
predictor and the constant-velocity footprint), the stopped-car figures, the encoder + decoder
time against pora-occupancy/1 from `pora bench model --against`, the item-7 verdict
(`training.targets`), and the weights' sha256. `promote` makes it production only when every
item-7 target is met; otherwise it stays a candidate and production is left as it is.
"""

from __future__ import annotations

import hashlib
import json
import platform
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file

from model_store.store import ModelStore
from service.occupancy.learned import LearnedPredictor, model_grid
from service.occupancy.networks import ModelConfig, OccupancyNet
from service.occupancy.stored import model_prior
from service.training.targets import check_targets, stopped_car_centre

__all__ = ["export_candidate", "load_phase_predictor"]


def load_phase_predictor(run: Path, weights: Path | None = None) -> tuple[LearnedPredictor, dict[str, Any]]:
    """A phase run's final weights (or `weights`) with its config.json, as a served predictor."""
    config = json.loads((Path(run) / "config.json").read_text())
    cfg = ModelConfig.from_dict(config["model"])
    net = OccupancyNet(cfg)
    net.load_state_dict(load_file(str(weights or Path(run) / "model.safetensors")))
    return LearnedPredictor(net, "learned", Path(run).name, prior_source=model_prior(cfg)), config


def _sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def export_candidate(
    run: Path,
    name: str,
    version: str,
    evaluation: dict[str, Any],
    real_sets: Sequence[str],
    bench: dict[str, Any] | None = None,
    promote: bool = False,
    store: ModelStore | None = None,
    notes: dict[str, Any] | None = None,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Store the run as NAME/VERSION; returns the stored manifest (with `targets`: item 7's verdict)."""
    store = store or ModelStore()
    predictor, config = load_phase_predictor(run)
    done = json.loads((Path(run) / "done.json").read_text())
    cfg = predictor.cfg
    stopped = stopped_car_centre(predictor)
    ratio = None if bench is None else float(bench["ratio"])
    targets = check_targets(evaluation, real_sets, stopped, ratio)
    init = config.get("init")
    manifest: dict[str, Any] = {
        "description": f"PORA occupancy predictor {name}/{version}: attention encoder + gated decoder on the fitted "
        "kinematic prior (logit = prior + g * correction, starting at the prior; docs/model.md, issue 15)",
        "architecture": {
            "kind": "occupancy-net",
            "config": cfg.to_dict(),
            "parameters": sum(p.numel() for p in predictor.net.parameters()),
        },
        "prior": {"spec": cfg.prior_spec, "sha256": cfg.prior_sha256},
        "grid": model_grid(cfg).__dict__ | {"frame": "ego at t0"},
        "horizon": {"steps": cfg.steps, "dt_s": cfg.dt_s, "history_s": cfg.features.history_steps * 0.1},
        "training_data": config["data"],
        "stopping_data": config.get("stop_data", {}),
        "phases": [
            {
                **{k: done[k] for k in ("phase", "steps", "wall_s", "train_samples", "final", "device")},
                "phase_config": config["phase_config"],
                "init": None if not init else {"path": init, "sha256": _sha256(Path(init))},
                "init_transferred": done.get("init_transferred"),
                "early_stopping": done.get("early_stopping"),
            }
        ],
        "evaluation": {
            "sets": {
                n: {"kind": s["kind"], "scenes": s["scenes"], "predictors": s["predictors"]}
                | ({"bootstrap": s["bootstrap"]} if "bootstrap" in s else {})
                for n, s in evaluation["sets"].items()
            },
            "times_s": evaluation.get("times_s"),
            "summary": {n: {p: r["mean"] for p, r in s["predictors"].items()} for n, s in evaluation["sets"].items()},
            "stopped_car_centre": stopped,
            "speed": bench,
            # `pora models promote` reads these: this model is judged on item 7, not on /1's verdict
            "verdict": {c["check"]: c for c in targets["checks"]},
            "passes": targets["met"],
        },
        "targets": targets,
        "notes": notes or {},
        "calibrated_params": {"beta": 1.0, "calibrated": False, "note": f"SPEC default; not calibrated for /{version}"},
        "trained_on": {"torch": torch.__version__, "python": platform.python_version(), "machine": platform.machine()},
    }
    stored = store.add(name, version, predictor.net.state_dict(), manifest, overwrite=overwrite)
    if promote and targets["met"]:
        store.promote(f"{name}/{version}")
    return stored
