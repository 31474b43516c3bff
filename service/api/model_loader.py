"""Which engine the server (and every offline command) serves: one function, `load_model(spec)`.

`spec` is `production` (the store's alias), `NAME/VERSION`, or `kinematic`. A stored model is
verified and built by `service.occupancy.stored.load_predictor`; it becomes the default
predictor (as "learned" and under its own name), the kinematic baseline stays available by
name, and the Engine's default beta is the manifest's calibrated one. When the store holds no
model at all, `production` falls back to the kinematic predictor and says so (here, in the log
and in `GET /models`). A model that cannot be loaded (missing: LookupError; refused because its
hash does not match: `ModelRefused`) is an error, never a silent fallback.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from model_store.store import ModelRefused, ModelStore
from service.engine import Engine
from service.occupancy.kinematic import KinematicPredictor
from service.occupancy.predictor import Predictor
from service.occupancy.stored import load_predictor

__all__ = ["LoadedModel", "ModelRefused", "ModelsResponse", "load_model"]

log = logging.getLogger("pora.models")


class ModelsResponse(BaseModel):
    """`GET /models`: what is served, where it came from, and its manifest's metrics and parameters."""

    name: str
    version: str
    requested: str  # the --model value
    source: str  # model_store | kinematic | fallback
    note: str = ""  # why a fallback happened
    predictors: list[str]  # every name a request's `predictor` may pick
    default_beta: float  # the Cox beta used when a request gives none (calibrated with the model)
    metrics: dict[str, Any] = {}  # the manifest's evaluation metrics
    calibrated_params: dict[str, Any] = {}
    manifest: dict[str, Any] = {}


@dataclass
class LoadedModel:
    engine: Engine
    requested: str
    source: str
    note: str = ""
    manifest: dict[str, Any] = field(default_factory=dict)

    def describe(self) -> ModelsResponse:
        info = self.engine.model_info()
        m = self.manifest
        return ModelsResponse(
            name=info.name,
            version=info.version,
            requested=self.requested,
            source=self.source,
            note=self.note,
            predictors=sorted(self.engine.predictors),
            default_beta=self.engine.default_beta,
            metrics=dict(m.get("metrics") or m.get("evaluation") or {}),
            calibrated_params=dict(m.get("calibrated_params") or m.get("pora") or {}),
            manifest=m,
        )


def _fallback(spec: str, reason: str) -> LoadedModel:
    log.warning("model %r not loaded (%s): serving the kinematic predictor", spec, reason)
    return LoadedModel(Engine(), spec, "fallback", f"{reason}; serving the kinematic predictor")


def load_model(spec: str = "production", store: Path | None = None, device: str = "cpu") -> LoadedModel:
    """The engine to serve for `spec`, from the store at `store` (None: $PORA_MODEL_STORE or model_store/models)."""
    if spec == "kinematic":
        log.info("serving the kinematic predictor (asked for by name)")
        return LoadedModel(Engine(), spec, "kinematic")
    models = ModelStore(store)
    if not models.models() and "/" not in spec:
        log.warning("the model store %s holds no model", models.root)
        return _fallback(spec, "the model store is empty")
    try:
        predictor = load_predictor(spec, store, device)
    except (FileNotFoundError, LookupError, KeyError) as exc:
        raise LookupError(f"model {spec!r} cannot be loaded: {exc}") from exc
    beta = float(predictor.manifest.get("calibrated_params", {}).get("beta", 1.0))
    log.info(
        "serving model %s/%s (from %r in %s, beta %.3g)", predictor.name, predictor.version, spec, models.root, beta
    )
    # Reachable as "learned" (SPEC section 5's name) and under its own name; the kinematic baseline by name.
    predictors: dict[str, Predictor] = {
        "learned": predictor,
        predictor.name: predictor,
        "kinematic": KinematicPredictor(),
    }
    if "prior" in models.aliases():  # the fitted kinematic prior (docs/model.md), by name
        from service.occupancy.fitted_prior import FittedPriorPredictor
        from service.occupancy.prior_store import load_prior

        predictors["fitted-prior"] = FittedPriorPredictor(load_prior("prior", models.root))
    engine = Engine(predictors=predictors, default="learned", default_beta=beta, device=device)
    return LoadedModel(engine, spec, "model_store", manifest=dict(predictor.manifest))
