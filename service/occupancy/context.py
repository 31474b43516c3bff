"""The decoder's context channels for a scene: the kinematic prior and the drivable area.

Shared by the dataset cache (training) and `LearnedPredictor` (serving), so both feed the model
the same numbers: the prior is quantised exactly as the cache stores it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numba
import numpy as np

from service.contract.schemas import Scene
from service.occupancy.grid import GridSpec
from service.occupancy.kinematic import KinematicConfig, kinematic_heatmaps
from service.occupancy.map_cache import BoundedCache, drivable_key
from service.occupancy.networks.model import PRIOR_LEVELS, quantize_prior
from service.occupancy.raster import rasterize_polygons
from service.occupancy.scene_arrays import SceneArrays, ego_grid, scene_arrays

__all__ = [
    "PriorSource",
    "drivable_channel",
    "kinematic_prior",
    "kinematic_prior_logits",
    "prior_heatmaps",
    "quantised_logits",
]

# Drivable rasters by (map content, grid and its frame): a hit is what a raster would give, and a
# vehicle standing still (or a repeated request) asks for the same one. 32 x 147 KB at 192 x 192.
_DRIVABLE: BoundedCache[tuple[bytes, GridSpec], np.ndarray] = BoundedCache(32)


def _frame_grid(scene: Scene, grid: GridSpec, arrays: SceneArrays | None) -> GridSpec:
    if arrays is None:
        return ego_grid(scene, grid)
    # The ego's fitted state is the frame (what `ego_frame` would fit again).
    return grid.with_frame(float(arrays.ego.x[0]), float(arrays.ego.y[0]), float(arrays.ego.heading[0]))


def drivable_channel(scene: Scene, grid: GridSpec, arrays: SceneArrays | None = None) -> np.ndarray:
    """float32 [rows, cols]: +1 inside a drivable area, -1 outside, 0 everywhere if the map has none.

    Read-only (it may be shared with other requests through the cache); `arrays` when the caller
    has the scene's `scene_arrays` already.
    """
    key = drivable_key(scene.map)
    if not key:
        out = np.zeros((grid.rows, grid.cols), dtype=np.float32)
        out.setflags(write=False)
        return out
    g = _frame_grid(scene, grid, arrays)

    def make() -> np.ndarray:
        assert scene.map is not None
        mask = rasterize_polygons(g, [a.polygon for a in scene.map.drivable_areas])
        out = np.where(mask, 1.0, -1.0).astype(np.float32)
        out.setflags(write=False)
        return out

    return _DRIVABLE.get_or_make((key, g), make)


class PriorSource(Protocol):
    """A prior the decoder can take instead of today's kinematic one (the fitted prior, `FittedPriorPredictor`)."""

    def heatmaps(self, scene: Scene, arrays: SceneArrays, grid: GridSpec, times_s: Sequence[float]) -> np.ndarray: ...


def prior_heatmaps(
    scene: Scene,
    grid: GridSpec,
    times_s: Sequence[float],
    source: PriorSource | None = None,
    arrays: SceneArrays | None = None,
) -> np.ndarray:
    """float32 [K, rows, cols]: the decoder's prior for a scene, from `source` (None: today's kinematic)."""
    arr = arrays if arrays is not None else scene_arrays(scene)
    g = _frame_grid(scene, grid, arr)
    if source is None:
        return kinematic_heatmaps(arr, g, times_s)
    return np.asarray(source.heatmaps(scene, arr, g, times_s), dtype=np.float32)


def kinematic_prior(
    scene: Scene,
    grid: GridSpec,
    times_s: Sequence[float],
    config: KinematicConfig | None = None,
    arrays: SceneArrays | None = None,
    source: PriorSource | None = None,
) -> np.ndarray:
    """uint8 [K, rows, cols]: the prior's heatmaps (kinematic, or `source`), sqrt-quantised (`quantize_prior`)."""
    arr = arrays if arrays is not None else scene_arrays(scene)
    if source is not None:
        return quantize_prior(prior_heatmaps(scene, grid, times_s, source, arr))
    return quantize_prior(kinematic_heatmaps(arr, _frame_grid(scene, grid, arr), times_s, config))


def kinematic_prior_logits(
    scene: Scene,
    grid: GridSpec,
    times_s: Sequence[float],
    table: np.ndarray,
    out: np.ndarray,
    config: KinematicConfig | None = None,
    arrays: SceneArrays | None = None,
    source: PriorSource | None = None,
) -> None:
    """`table[kinematic_prior(...)]` written into `out` (float32 [K, rows, cols]): what the network reads.

    `table` holds the logit of each of the 256 quantised levels. One compiled pass quantises and
    looks up (serving), where `kinematic_prior` stores the levels (the dataset cache); the same numbers.
    """
    arr = arrays if arrays is not None else scene_arrays(scene)
    if source is not None:
        quantised_logits(prior_heatmaps(scene, grid, times_s, source, arr), table, out)
        return
    quantised_logits(kinematic_heatmaps(arr, _frame_grid(scene, grid, arr), times_s, config), table, out)


@numba.njit(cache=True, nogil=True, boundscheck=False)
def quantised_logits(p: np.ndarray, table: np.ndarray, out: np.ndarray) -> None:
    """out = table[quantize_prior(p)] for float32 p, in one pass: float32 arithmetic in numpy's order."""
    src = p.reshape(-1)  # views: both are C-contiguous
    dst = out.reshape(-1)
    levels = np.float32(PRIOR_LEVELS)
    lo, hi = np.float32(0.0), np.float32(1.0)
    for i in range(src.size):
        v = min(max(src[i], lo), hi)
        dst[i] = table[int(np.rint(np.sqrt(v) * levels))]
