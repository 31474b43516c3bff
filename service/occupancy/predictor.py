"""The predictor interface every occupancy model serves through."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import numpy as np

from service.contract.schemas import Scene
from service.occupancy.grid import GridSpec

__all__ = ["Predictor"]


@runtime_checkable
class Predictor(Protocol):
    """Predicts K occupancy heatmaps per scene, in each scene's ego frame at t0."""

    name: str
    version: str

    @property
    def has_encoder(self) -> bool:
        """Whether `encode` gives a latent (the learned model) or is unsupported (the baseline)."""
        ...

    def predict(self, scenes: Sequence[Scene], grid: GridSpec, times_s: Sequence[float]) -> np.ndarray:
        """Heatmaps [B, K, rows, cols] for B scenes at offsets `times_s` after each scene's t0.

        `grid` gives the resolution and extent; its frame is ignored (each scene's own ego
        frame at t0 is used, see `ego_frame`).
        """
        ...

    def encode(self, scenes: Sequence[Scene]) -> np.ndarray:
        """The encoder's latent per scene, [B, D]."""
        ...
