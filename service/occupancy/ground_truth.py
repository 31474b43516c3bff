"""Ground-truth occupancy from an Argoverse 2 scenario: the rasterised future footprints.

`H_k(r, c) = 1` where a cell centre lies inside the oriented footprint of any non-ego track at
`t_k = t0 + k * dt` (SPEC section 5), in the ego frame at t0 (`ego_grid`). Footprints are the
file's `length_m`/`width_m`, or the type default (`DEFAULT_FOOTPRINTS`) where it has none.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from service.contract.schemas import DEFAULT_FOOTPRINTS, Scene
from service.occupancy.av2_format import (
    AV_TRACK_ID,
    OBSERVED_STEPS,
    STEP_S,
    ScenarioTracks,
    read_map,
    read_scenario,
    spec_type,
    to_scene,
)
from service.occupancy.grid import GridSpec
from service.occupancy.raster import rasterize_polygons, rasterize_rectangles
from service.occupancy.scene_arrays import ego_grid

__all__ = ["drivable_mask", "find_sample_files", "footprints_at", "ground_truth_heatmaps", "load_sample"]


def footprints_at(
    s: ScenarioTracks, step: int, exclude: str = AV_TRACK_ID
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(centres [M,2], headings, lengths, widths) of every track but `exclude` at `step`."""
    xy, hd, ln, wd = [], [], [], []
    for t in s.tracks:
        if t.track_id == exclude:
            continue
        i = t.at(step)
        if i is None:
            continue
        d_len, d_wid = DEFAULT_FOOTPRINTS[spec_type(t.object_type, t.length_m)]
        xy.append((t.x[i], t.y[i]))
        hd.append(t.heading[i])
        ln.append(t.length_m or d_len)
        wd.append(t.width_m or d_wid)
    return (
        np.asarray(xy, dtype=np.float64).reshape(-1, 2),
        np.asarray(hd, dtype=np.float64),
        np.asarray(ln, dtype=np.float64),
        np.asarray(wd, dtype=np.float64),
    )


def ground_truth_heatmaps(
    s: ScenarioTracks,
    grid: GridSpec,
    t0_index: int = OBSERVED_STEPS - 1,
    steps: int = 6,
    dt_s: float = 0.5,
    ego_id: str = AV_TRACK_ID,
) -> np.ndarray:
    """[K, rows, cols] float32 in {0, 1}: non-ego footprints at t0 + k*dt on `grid` (already framed)."""
    stride = round(dt_s / STEP_S)
    if abs(stride * STEP_S - dt_s) > 1e-9 or stride <= 0:
        raise ValueError(f"dt_s={dt_s} is not a positive multiple of the 0.1 s timestep")
    out = np.zeros((steps, grid.rows, grid.cols), dtype=np.float32)
    for k in range(1, steps + 1):
        xy, hd, ln, wd = footprints_at(s, t0_index + k * stride, exclude=ego_id)
        if len(xy):
            out[k - 1] = rasterize_rectangles(grid, xy, hd, ln, wd)
    return out


def drivable_mask(archive: Mapping[str, Any], grid: GridSpec) -> np.ndarray:
    """[rows, cols] bool: cell centres inside any drivable area of the map archive."""
    polys = [[(p["x"], p["y"]) for p in a["area_boundary"]] for a in archive["drivable_areas"].values()]
    return rasterize_polygons(grid, polys)


def find_sample_files(path: Path) -> tuple[Path, Path]:
    """(scenario parquet, log map archive) of a sample folder, or beside a given parquet."""
    path = Path(path)
    if path.is_dir():
        parquets = sorted(path.glob("scenario_*.parquet"))
        if len(parquets) != 1:
            raise FileNotFoundError(f"{path}: expected one scenario_*.parquet, found {len(parquets)}")
        parquet = parquets[0]
    else:
        parquet = path
    sid = parquet.stem.removeprefix("scenario_")
    maps = sorted(parquet.parent.glob(f"log_map_archive_{sid}*.json")) or sorted(
        parquet.parent.glob("log_map_archive_*.json")
    )
    if not maps:
        raise FileNotFoundError(f"{parquet.parent}: no log_map_archive_*.json beside {parquet.name}")
    return parquet, maps[0]


def load_sample(
    path: Path | str,
    t0_index: int = OBSERVED_STEPS - 1,
    steps: int = 6,
    dt_s: float = 0.5,
    grid: GridSpec | None = None,
    history_steps: int | None = None,
) -> tuple[Scene, np.ndarray, np.ndarray]:
    """Load one Argoverse 2 sample for training or evaluation.

    `path` is a sample folder (holding `scenario_<id>.parquet` and `log_map_archive_<id>.json`,
    as the real dataset and `pora sim dataset` write them) or the parquet itself. Returns

    * the SPEC `Scene` at `t0_index` (default 49, the last observed step): ego "AV", every track
      seen in the history window (all of it up to t0 by default, or the last `history_steps`
      steps), timestamps `timestep * 0.1` s, footprints where the file has them, and the map;
    * the ground-truth heatmaps, float32 [steps, rows, cols] in {0, 1}: the rasterised
      footprints of every non-ego track at `t0 + k * dt_s`, k = 1..steps (defaults K = 6,
      dt = 0.5 s), on `grid` (default `GridSpec()`, 192 x 192 at 0.5 m) in the ego frame at t0;
    * the drivable mask, bool [rows, cols], on the same grid.
    """
    parquet, map_file = find_sample_files(Path(path))
    s = read_scenario(parquet)
    archive = read_map(map_file)
    scene = to_scene(s, archive, t0_index=t0_index, history_steps=history_steps)
    g = ego_grid(scene, grid or GridSpec())
    return scene, ground_truth_heatmaps(s, g, t0_index, steps, dt_s), drivable_mask(archive, g)
