"""The fitted kinematic prior in the model store (SPEC section 9), beside the models that use it.

    <root>/<name>/<version>/weights.safetensors   sigma_long, sigma_lat [C, A, K, S] (float64), counts
    <root>/<name>/<version>/manifest.json         architecture.kind = "fitted-prior", its bins,
                                                   the training data and the calibration report

Stored and verified like any model (the manifest's sha256 of the tensors file), so a tampered
prior is refused as a tampered network is.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from model_store.store import ModelRefused, ModelStore
from service.occupancy.fitted_prior import FittedPriorParams

__all__ = ["KIND", "load_prior", "store_prior"]

KIND = "fitted-prior"


def store_prior(
    params: FittedPriorParams, spec: str, report: dict[str, Any] | None = None, root: Path | str | None = None
) -> str:
    """Add the prior as NAME/VERSION; returns the spec."""
    name, version = spec.split("/", 1)
    d = params.to_json()
    config = {k: v for k, v in d.items() if k not in ("sigma_long_m", "sigma_lat_m", "counts", "provenance")}
    tensors = {
        "sigma_long": torch.from_numpy(np.ascontiguousarray(params.sigma_long, dtype=np.float64)),
        "sigma_lat": torch.from_numpy(np.ascontiguousarray(params.sigma_lat, dtype=np.float64)),
        "counts": torch.from_numpy(np.ascontiguousarray(params.counts, dtype=np.int64)),
    }
    manifest = {
        "description": "fitted kinematic prior: min-Brier spread per class, acceleration, horizon and speed "
        "(service/occupancy/fitted_prior.py, docs/model.md)",
        "architecture": {"kind": KIND, "config": config},
        "prior_sha256": params.digest(),
        "training_data": params.provenance or {},
        "evaluation": report or {},
    }
    ModelStore(root).add(name, version, tensors, manifest)
    return f"{name}/{version}"


def load_prior(spec: str, root: Path | str | None = None) -> FittedPriorParams:
    """The verified prior stored as `spec`; ModelRefused when it fails verification or is no prior."""
    tensors, manifest = ModelStore(root).load_weights(spec)
    arch = manifest.get("architecture", {})
    if arch.get("kind") != KIND:
        raise ModelRefused(f"model {spec!r} is a {arch.get('kind')!r}, not a {KIND}")
    d = dict(arch["config"])
    d["sigma_long_m"] = tensors["sigma_long"].numpy().tolist()
    d["sigma_lat_m"] = tensors["sigma_lat"].numpy().tolist()
    d["counts"] = tensors["counts"].numpy().tolist()
    d["provenance"] = manifest.get("training_data", {})
    params = FittedPriorParams.from_json(d)
    if params.digest() != manifest.get("prior_sha256"):
        raise ModelRefused(f"model {spec!r}: tables do not match the manifest's prior_sha256")
    return params
