"""Pictures for docs/sim_platform.md: a scenario network, and one sample's ground truth.

python -m sim_client.figures --net NET.net.xml --sample SAMPLE_DIR --out docs/img
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Polygon

from service.occupancy.grid import GridSpec
from service.occupancy.ground_truth import load_sample
from service.occupancy.scene_arrays import ego_grid
from sim_client.sumo_map import NetMap

__all__ = ["plot_network", "plot_sample"]


def plot_network(
    net_files: list[Path], out: Path, titles: list[str] | None = None, zoom_m: list[float | None] | None = None
) -> Path:
    """Draw networks side by side; `zoom_m` (per network): half-width of a view on the centre."""
    fig, axes = plt.subplots(1, len(net_files), figsize=(6.0 * len(net_files), 6.0))
    axes = np.atleast_1d(axes)
    zooms = zoom_m or [None] * len(net_files)
    for ax, net, title, zoom in zip(axes, net_files, titles or [p.stem for p in net_files], zooms, strict=True):
        nm = NetMap(net)
        archive = nm.archive()
        for a in archive["drivable_areas"].values():
            pts = [(p["x"], p["y"]) for p in a["area_boundary"]]
            ax.add_patch(Polygon(pts, closed=True, fc="0.88", ec="0.7", lw=0.4))
        for seg in archive["lane_segments"].values():
            c = np.array([(p["x"], p["y"]) for p in seg["centerline"]])
            colour = "tab:orange" if seg["is_intersection"] else "tab:blue"
            ax.plot(c[:, 0], c[:, 1], color=colour, lw=0.7)
            for side in ("left_lane_boundary", "right_lane_boundary"):
                b = np.array([(p["x"], p["y"]) for p in seg[side]])
                ax.plot(b[:, 0], b[:, 1], color="0.45", lw=0.3)
        for pc in archive["pedestrian_crossings"].values():
            pts = [(p["x"], p["y"]) for p in pc["edge1"]] + [(p["x"], p["y"]) for p in pc["edge2"]][::-1]
            ax.add_patch(Polygon(pts, closed=True, fc="tab:green", alpha=0.6))
        ax.set_aspect("equal")
        ax.autoscale_view()
        if zoom is not None:
            cx, cy = 0.5 * (nm.bounds[0] + nm.bounds[2]), 0.5 * (nm.bounds[1] + nm.bounds[3])
            ax.set_xlim(cx - zoom, cx + zoom)
            ax.set_ylim(cy - zoom, cy + zoom)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    fig.suptitle(
        "lane centrelines (blue), junction lanes (orange), lane boundaries (grey), drivable areas "
        "(light grey), pedestrian crossings (green); metres",
        fontsize=10,
    )
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def plot_sample(sample: Path, out: Path) -> Path:
    scene, heat, mask = load_sample(sample)
    grid = ego_grid(scene, GridSpec())
    extent = (grid.x_min, grid.x_max, grid.y_min, grid.y_max)
    fig, axes = plt.subplots(2, 3, figsize=(13, 8.6))
    for k, ax in enumerate(axes.ravel()):
        ax.imshow(np.where(mask, 0.85, 1.0), origin="lower", extent=extent, cmap="gray", vmin=0, vmax=1)
        ax.imshow(
            np.ma.masked_where(heat[k] == 0, heat[k]),
            origin="lower",
            extent=extent,
            cmap="Reds",
            vmin=0,
            vmax=1,
            alpha=0.9,
        )
        for p in scene.participants:  # the observed history, in the ego frame
            xy = grid.world_to_frame(np.array([[s["x"], s["y"]] for s in p.track_states]))
            ax.plot(xy[:, 0], xy[:, 1], lw=0.8, color="tab:blue" if p.id != scene.ego_id else "black")
        ax.plot([0], [0], marker=">", color="black", ms=8)
        ax.set_title(f"t0 + {0.5 * (k + 1):.1f} s", fontsize=9)
        ax.set_xlim(grid.x_min, grid.x_max)
        ax.set_ylim(grid.y_min, grid.y_max)
    fig.suptitle(
        f"{scene.scene_id}: ground-truth occupancy (red) over the drivable area (grey), "
        "observed tracks (blue), AV at the origin (black), ego frame in metres",
        fontsize=10,
    )
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--net", nargs="+", required=True, help="networks to draw side by side")
    ap.add_argument("--zoom", nargs="+", help="per network: half-width in m of a centred view, or 'all'")
    ap.add_argument("--sample", required=True, help="a sample folder")
    ap.add_argument("--out", default="docs/img")
    args = ap.parse_args()
    out = Path(args.out)
    print(
        plot_network(
            [Path(n) for n in args.net],
            out / "sim_network.png",
            [Path(n).name.removesuffix(".net.xml") for n in args.net],
            [None if z == "all" else float(z) for z in args.zoom] if args.zoom else None,
        )
    )
    print(plot_sample(Path(args.sample), out / "sim_sample_ground_truth.png"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
