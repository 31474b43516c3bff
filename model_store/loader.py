"""Load a stored model as the served Engine: `load_engine(spec)`, `manifest_for(spec)`.

`spec` is an alias ("production") or "NAME/VERSION". The learned predictor becomes the default
and the kinematic baseline stays available by name; the Engine's default beta is the manifest's
calibrated one. When the store holds no model at all, "production" falls back to the kinematic
predictor and logs that; a named model that is missing raises LookupError, and one whose
weights do not match its manifest raises `ModelRefused` (never a silent fallback).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from model_store.store import ModelRefused, ModelStore
from service.engine import Engine
from service.occupancy.kinematic import KinematicPredictor
from service.occupancy.learned import LearnedPredictor
from service.occupancy.networks import ModelConfig, OccupancyNet
from service.occupancy.predictor import Predictor

__all__ = ["ModelRefused", "load_engine", "load_predictor", "manifest_for"]

log = logging.getLogger("pora.models")


def load_predictor(spec: str, root: Path | str | None = None, device: str = "cpu") -> LearnedPredictor:
    """A verified stored model as a `LearnedPredictor` (name and version from the store)."""
    store = ModelStore(root)
    tensors, manifest = store.load_weights(spec)
    arch = manifest["architecture"]
    if arch.get("kind") != "occupancy-net":
        raise ModelRefused(f"model {spec!r}: unknown architecture kind {arch.get('kind')!r}")
    net = OccupancyNet(ModelConfig.from_dict(arch["config"]))
    net.load_state_dict(tensors)
    return LearnedPredictor(net, manifest["name"], manifest["version"], device=device, manifest=manifest)


def manifest_for(spec: str, root: Path | str | None = None) -> dict[str, Any]:
    store = ModelStore(root)
    if not store.models():
        return {}
    return store.manifest(spec)


def load_engine(spec: str = "production", root: Path | str | None = None, device: str = "cpu") -> Engine:
    store = ModelStore(root)
    if spec == "kinematic":
        return Engine()
    if not store.models() and "/" not in spec:
        log.warning("the model store %s is empty: serving the kinematic predictor for %r", store.root, spec)
        return Engine()
    predictor = load_predictor(spec, root, device)
    beta = float(predictor.manifest.get("calibrated_params", {}).get("beta", 1.0))
    log.info("serving %s/%s from %s (beta %.3g)", predictor.name, predictor.version, store.root, beta)
    # Reachable as "learned" (SPEC section 5's name) and under its own name; the kinematic baseline by name.
    predictors: dict[str, Predictor] = {
        "learned": predictor,
        predictor.name: predictor,
        "kinematic": KinematicPredictor(),
    }
    if "prior" in store.aliases():  # the fitted kinematic prior (docs/model.md), by name
        from service.occupancy.fitted_prior import FittedPriorPredictor
        from service.occupancy.prior_store import load_prior

        predictors["fitted-prior"] = FittedPriorPredictor(load_prior("prior", store.root))
    return Engine(predictors=predictors, default="learned", default_beta=beta, device=device)
