"""A stored model as a predictor: `load_predictor(spec)` builds the network the manifest describes.

The store (`model_store`) holds tensors and JSON and knows nothing of networks; this is where
they meet. `spec` is an alias ("production") or "NAME/VERSION". A missing model raises
LookupError; one whose weights do not match its manifest, or whose architecture is unknown,
raises `ModelRefused` (never a silent fallback).
"""

from __future__ import annotations

from pathlib import Path

from model_store.store import ModelRefused, ModelStore
from service.occupancy.fitted_prior import FittedPriorPredictor
from service.occupancy.learned import LearnedPredictor
from service.occupancy.networks import ModelConfig, OccupancyNet
from service.occupancy.prior_store import load_prior

__all__ = ["load_predictor", "model_prior"]


def load_predictor(spec: str, root: Path | str | None = None, device: str = "cpu") -> LearnedPredictor:
    """A verified stored model as a `LearnedPredictor` (name and version from the store)."""
    store = ModelStore(root)
    tensors, manifest = store.load_weights(spec)
    arch = manifest["architecture"]
    if arch.get("kind") != "occupancy-net":
        raise ModelRefused(f"model {spec!r}: unknown architecture kind {arch.get('kind')!r}")
    cfg = ModelConfig.from_dict(arch["config"])
    net = OccupancyNet(cfg)
    net.load_state_dict(tensors)
    prior = model_prior(cfg, root)
    return LearnedPredictor(
        net, manifest["name"], manifest["version"], device=device, manifest=manifest, prior_source=prior
    )


def model_prior(cfg: ModelConfig, root: Path | str | None = None) -> FittedPriorPredictor | None:
    """The fitted prior a model's decoder reads (None for the kinematic prior or none); verified.

    The prior comes from the store (`cfg.prior_spec`) and must have the sha256 the model was
    trained with (`cfg.prior_sha256`): a model is never served on another prior.
    """
    if cfg.prior != "fitted":
        return None
    params = load_prior(cfg.prior_spec, root)
    if params.digest() != cfg.prior_sha256:
        raise ModelRefused(
            f"prior {cfg.prior_spec!r} has sha256 {params.digest()[:12]}, "
            f"the model was trained on {cfg.prior_sha256[:12]}"
        )
    return FittedPriorPredictor(params)
