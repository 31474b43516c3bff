"""A predictor's heatmaps for a batch of scenes, each with its geometry and absolute times.

Below the engine so that everything that predicts (the served use cases, beta calibration on
a trained model) places heatmaps the same way: in each scene's ego frame at t0.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from service.contract.schemas import Frame, HeatmapsResponse, Scene
from service.occupancy.grid import GridSpec
from service.occupancy.predictor import Predictor
from service.occupancy.scene_arrays import ego_frame

__all__ = ["DEFAULT_DT_S", "DEFAULT_STEPS", "Prediction", "default_offsets", "predict_scenes"]

DEFAULT_STEPS = 6  # K (SPEC section 5)
DEFAULT_DT_S = 0.5  # s between heatmaps


@dataclass(frozen=True)
class Prediction:
    """Heatmaps for one scene with their geometry (world frame) and absolute times."""

    array: np.ndarray  # [K, rows, cols]
    grid: GridSpec  # in the scene's ego frame at t0
    times_s: list[float]  # absolute, on the scene's clock

    def to_set(self, encoding: str = "base64-f32", **extra: object) -> HeatmapsResponse:
        return HeatmapsResponse.from_array(
            self.array,
            times_s=self.times_s,
            resolution_m=self.grid.resolution_m,
            x_min=self.grid.x_min,
            y_min=self.grid.y_min,
            frame=Frame(origin_x=self.grid.origin_x, origin_y=self.grid.origin_y, yaw=self.grid.yaw),
            encoding=encoding,  # type: ignore[arg-type]
            **extra,
        )


def predict_scenes(
    model: Predictor, scenes: Sequence[Scene], grid: GridSpec, offsets_s: Sequence[float]
) -> list[Prediction]:
    """Heatmaps at `offsets_s` after each scene's t0, one model call for the batch."""
    arrays = model.predict(scenes, grid, offsets_s)
    return [
        Prediction(np.asarray(arr, dtype=np.float32), grid.with_frame(*ego_frame(sc)), [sc.t0 + r for r in offsets_s])
        for sc, arr in zip(scenes, arrays, strict=True)
    ]


def default_offsets() -> list[float]:
    """The SPEC's horizon: K = 6 heatmaps 0.5 s apart, as offsets after t0."""
    return [(i + 1) * DEFAULT_DT_S for i in range(DEFAULT_STEPS)]
