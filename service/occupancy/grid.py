"""Grid geometry and frame transforms.

A grid lives in a frame (origin, yaw) that maps to the world by rotation `yaw` then
translation `origin`. Cell (row r, col c) has its centre at frame coordinates
`(x_min + (c + 0.5) * res, y_min + (r + 0.5) * res)` (SPEC section 5).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from service.contract.schemas import HeatmapSet

__all__ = ["GridSpec", "frame_to_world", "world_to_frame"]


def world_to_frame(xy: np.ndarray, origin: tuple[float, float], yaw: float) -> np.ndarray:
    """World points [..., 2] into a frame at `origin` rotated by `yaw`."""
    c, s = np.cos(yaw), np.sin(yaw)
    d = np.asarray(xy, dtype=np.float64) - np.asarray(origin, dtype=np.float64)
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def frame_to_world(xy: np.ndarray, origin: tuple[float, float], yaw: float) -> np.ndarray:
    """Frame points [..., 2] back to the world."""
    c, s = np.cos(yaw), np.sin(yaw)
    p = np.asarray(xy, dtype=np.float64)
    return np.stack([c * p[..., 0] - s * p[..., 1] + origin[0], s * p[..., 0] + c * p[..., 1] + origin[1]], axis=-1)


@dataclass(frozen=True)
class GridSpec:
    """A regular grid in a frame: the one geometry type of heatmaps, predictors and the risk core.

    Defaults: SPEC section 5 (192 x 192 at 0.5 m, 72 m ahead)."""

    resolution_m: float = 0.5
    rows: int = 192
    cols: int = 192
    x_min: float = -24.0  # m, behind the ego: more of the grid lies ahead
    y_min: float = -48.0  # m
    origin_x: float = 0.0
    origin_y: float = 0.0
    yaw: float = 0.0

    @classmethod
    def of_set(cls, hm: HeatmapSet) -> GridSpec:
        """Where a heatmap set (SPEC section 5: its frame and extent) lies."""
        f = hm.frame
        return cls(hm.resolution_m, hm.rows, hm.cols, hm.x_min, hm.y_min, f.origin_x, f.origin_y, f.yaw)

    @property
    def x_max(self) -> float:
        return self.x_min + self.cols * self.resolution_m

    @property
    def y_max(self) -> float:
        return self.y_min + self.rows * self.resolution_m

    @property
    def origin(self) -> tuple[float, float]:
        return (self.origin_x, self.origin_y)

    def with_frame(self, origin_x: float, origin_y: float, yaw: float) -> GridSpec:
        return GridSpec(self.resolution_m, self.rows, self.cols, self.x_min, self.y_min, origin_x, origin_y, yaw)

    def cell_centres_frame(self) -> tuple[np.ndarray, np.ndarray]:
        """1-D x (per column) and y (per row) cell-centre coordinates in the grid frame."""
        xs = self.x_min + (np.arange(self.cols) + 0.5) * self.resolution_m
        ys = self.y_min + (np.arange(self.rows) + 0.5) * self.resolution_m
        return xs, ys

    def cell_centres_world(self) -> np.ndarray:
        """World coordinates of every cell centre, [rows, cols, 2]."""
        xs, ys = self.cell_centres_frame()
        gx, gy = np.meshgrid(xs, ys)
        return frame_to_world(np.stack([gx, gy], axis=-1), self.origin, self.yaw)

    def world_to_frame(self, xy: np.ndarray) -> np.ndarray:
        return world_to_frame(xy, self.origin, self.yaw)

    def frame_to_world(self, xy: np.ndarray) -> np.ndarray:
        return frame_to_world(xy, self.origin, self.yaw)

    def cell_of(self, xy_frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(row, col) of the cells that contain frame points; may lie outside the grid."""
        p = np.asarray(xy_frame)
        col = np.floor((p[..., 0] - self.x_min) / self.resolution_m).astype(np.int64)
        row = np.floor((p[..., 1] - self.y_min) / self.resolution_m).astype(np.int64)
        return row, col
