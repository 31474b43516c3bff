"""A stored model as a predictor: `load_predictor(spec)` builds the network the manifest describes.

The store (`model_store`) holds tensors and JSON and knows nothing of networks; this is where
they meet. `spec` is an alias ("production") or "NAME/VERSION". A missing model raises
LookupError; one whose weights do not match its manifest, or whose architecture is unknown,
raises `ModelRefused` (never a silent fallback).
"""

from __future__ import annotations

from pathlib import Path

from model_store.store import ModelRefused, ModelStore
from service.occupancy.learned import LearnedPredictor
from service.occupancy.networks import ModelConfig, OccupancyNet

__all__ = ["load_predictor"]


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
