"""Build the Engine the offline commands use: exactly what `pora serve` would load."""

from __future__ import annotations

import argparse

from service.api.model_loader import ModelRefused, load_model
from service.contract.errors import BadInput
from service.engine import Engine

__all__ = ["add_model_argument", "engine_from_args"]


def add_model_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--model",
        default="production",
        help="model to serve as the default predictor: production (the store's alias), NAME/VERSION, or "
        "kinematic (the analytic baseline). Falls back to kinematic when the store is empty.",
    )


def engine_from_args(args: argparse.Namespace) -> Engine:
    spec = getattr(args, "model", "production")
    try:
        return load_model(spec).engine
    except LookupError as exc:
        raise BadInput(str(exc)) from None
    except ModelRefused as exc:  # tampered weights: the same one-line refusal as `pora serve`, no traceback
        raise BadInput(f"cannot load model {spec!r}: {exc}") from None
