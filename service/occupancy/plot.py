"""Pictures of heatmaps: the K frames over the map with the participants (and candidates)."""

from __future__ import annotations

import io
from collections.abc import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Polygon

from service.contract.schemas import Candidate, Scene
from service.occupancy.grid import GridSpec
from service.occupancy.rectangles import corners
from service.occupancy.scene_arrays import participant_state

__all__ = ["heatmaps_png"]


def heatmaps_png(
    heatmaps: np.ndarray,
    grid: GridSpec,
    times_s: Sequence[float],
    scene: Scene | None = None,
    candidates: Sequence[Candidate] = (),
    title: str = "",
    dpi: int = 110,
) -> bytes:
    """A PNG with one panel per step, drawn in the grid's frame (the ego frame at t0)."""
    k = heatmaps.shape[0]
    ncols = min(k, 3)
    nrows = int(np.ceil(k / ncols))
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.2 * ncols, 4.2 * nrows), squeeze=False)
    extent = (grid.x_min, grid.x_max, grid.y_min, grid.y_max)
    t0 = scene.t0 if scene is not None else None
    for i, ax in enumerate(axes.ravel()):
        if i >= k:
            ax.axis("off")
            continue
        im = ax.imshow(heatmaps[i], origin="lower", extent=extent, cmap="magma", vmin=0.0, vmax=1.0, zorder=1)
        if scene is not None:
            _draw_scene(ax, scene, grid)
        for cand in candidates:
            xy = grid.world_to_frame(np.array([[s["x"], s["y"]] for s in cand.states]))
            ax.plot(xy[:, 0], xy[:, 1], lw=1.2, zorder=4, label=cand.id)
        label = f"t0 + {times_s[i] - t0:.1f} s" if t0 is not None else f"t = {times_s[i]:.2f} s"
        ax.set_title(label, fontsize=9)
        ax.set_xlim(grid.x_min, grid.x_max)
        ax.set_ylim(grid.y_min, grid.y_max)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
    if candidates:
        axes.ravel()[0].legend(fontsize=7, loc="upper left")
    fig.colorbar(im, ax=axes.ravel().tolist(), shrink=0.6, label="occupancy probability")
    fig.suptitle(title or "occupancy heatmaps (ego frame at t0, m)", fontsize=10)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    return buf.getvalue()


def _draw_scene(ax: plt.Axes, scene: Scene, grid: GridSpec) -> None:
    if scene.map is not None:
        for area in scene.map.drivable_areas:
            pts = grid.world_to_frame(np.asarray(area.polygon))
            ax.add_patch(Polygon(pts, closed=True, fill=False, ec="#5aa0ff", lw=0.6, alpha=0.7, zorder=2))
        for lane in scene.map.lanes:
            for line, style in ((lane.left_boundary, "-"), (lane.right_boundary, "-"), (lane.centerline, ":")):
                if line:
                    pts = grid.world_to_frame(np.asarray(line))
                    ax.plot(pts[:, 0], pts[:, 1], style, color="#9fc5ff", lw=0.5, alpha=0.8, zorder=2)
    for p in scene.participants:
        x, y, heading, *_ = participant_state(p)
        length, width = p.footprint
        c = corners(np.array(x), np.array(y), np.array(heading), np.array(length), np.array(width))
        pts = grid.world_to_frame(c)
        ego = p.id == scene.ego_id
        ax.add_patch(
            Polygon(
                pts, closed=True, fill=ego, fc="red" if ego else "none", ec="red" if ego else "cyan", lw=0.9, zorder=3
            )
        )
