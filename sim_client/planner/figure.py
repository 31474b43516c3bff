"""The picture of one planner episode: a decision close up (the predicted heatmaps, the other
vehicles, every candidate coloured by its risk, the chosen one), the K heatmap frames, and the
AV's whole path coloured by speed."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.patches import Polygon
from matplotlib.transforms import Affine2D

from sim_client.env import AV_ID
from sim_client.planner.loop import Decision, EpisodeRun

__all__ = ["pick_decision", "plot_episode"]

VIEW_M = 32.0  # half-width of the close-up, m
FRAME_VIEW_M = 24.0  # half-width of the K frames, m


def pick_decision(run: EpisodeRun) -> int:
    """The most telling decision: the answered one whose feasible candidates' risks spread most
    (where the metric had a choice to make); the first answered one when all are alike."""
    best, spread = 0, -1.0
    for i, d in enumerate(run.decisions):
        if d.risk is None or d.cost is None:
            continue
        fin = np.isfinite(d.cost)
        if fin.sum() < 2:
            continue
        s = float(np.ptp(d.risk[fin]))
        if s > spread + 1e-9:
            best, spread = i, s
    return best


def _rect(x: float, y: float, h: float, length: float, width: float) -> np.ndarray:
    c, s = math.cos(h), math.sin(h)
    corners = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]]) * [length, width]
    return np.array([x, y]) + corners @ np.array([[c, s], [-s, c]])


def _draw_map(ax: Any, scene: dict[str, Any]) -> None:
    m = scene.get("map") or {}
    for area in m.get("drivable_areas", []):
        pts = np.asarray(area["polygon"], dtype=float)
        if len(pts) >= 3:
            ax.add_patch(Polygon(pts, closed=True, fc="0.93", ec="none", zorder=0))
    for lane in m.get("lanes", []):
        for side in ("left_boundary", "right_boundary"):
            b = lane.get(side)
            if b:
                b = np.asarray(b, dtype=float)
                ax.plot(b[:, 0], b[:, 1], color="0.55", lw=0.5, zorder=1)


def _draw_vehicles(ax: Any, scene: dict[str, Any]) -> None:
    for p in scene["participants"]:
        last = p["track"][-1]
        ego = p["id"] == AV_ID
        pts = _rect(last["x"], last["y"], last.get("heading", 0.0), p.get("length_m", 4.5), p.get("width_m", 1.8))
        ax.add_patch(Polygon(pts, closed=True, fc="tab:blue" if ego else "0.25", ec="k", lw=0.6, zorder=6, alpha=0.9))
        tr = np.array([[s["x"], s["y"]] for s in p["track"]])
        ax.plot(tr[:, 0], tr[:, 1], color="tab:blue" if ego else "0.4", lw=0.8, zorder=5)


def _draw_heatmap(ax: Any, hm: Any, frame: np.ndarray, vmax: float) -> Any:
    extent = (hm.x_min, hm.x_min + hm.cols * hm.resolution_m, hm.y_min, hm.y_min + hm.rows * hm.resolution_m)
    tr = Affine2D().rotate(hm.frame.yaw).translate(hm.frame.origin_x, hm.frame.origin_y) + ax.transData
    masked = np.ma.masked_less(frame, 0.02)
    im = ax.imshow(masked, extent=extent, origin="lower", cmap="Reds", vmin=0.0, vmax=vmax, alpha=0.8, zorder=2)
    im.set_transform(tr)
    return im


def plot_episode(
    run: EpisodeRun, heatmaps: Any, index: int, out: Path, title: str, route_map: dict[str, Any] | None = None
) -> Path:
    """Write the picture of decision `index` of `run` (with the server's heatmaps for its scene);
    `route_map` (a SPEC map around the AV's whole path) backs the overview."""
    d: Decision = run.decisions[index]
    scene = json.loads(d.scene_json)
    k = len(heatmaps.times_s)
    if heatmaps.raw_data:  # asked for as raw bytes (the fast form); packed floats otherwise
        dtype = "<f2" if heatmaps.encoding == "raw-f16" else "<f4"
        values = np.frombuffer(heatmaps.raw_data, dtype=dtype).astype(np.float32)
    else:
        values = np.asarray(heatmaps.data, dtype=np.float32)
    frames = values.reshape(k, heatmaps.rows, heatmaps.cols)
    ego = next(p for p in scene["participants"] if p["id"] == AV_ID)["track"][-1]
    cx, cy = ego["x"], ego["y"]

    fig = plt.figure(figsize=(16, 11.5))
    grid = fig.add_gridspec(2, k, height_ratios=[3.0, 1.3], hspace=0.42, wspace=0.3)
    ax = fig.add_subplot(grid[0, : k // 2])
    ov = fig.add_subplot(grid[0, k // 2 :])

    # Close-up: heatmaps (max over the K frames), vehicles, candidates.
    _draw_map(ax, scene)
    vmax = max(float(frames.max()), 0.05)
    im = _draw_heatmap(ax, heatmaps, frames.max(axis=0), vmax)
    _draw_vehicles(ax, scene)
    risk = d.risk if d.risk is not None else np.zeros(len(d.ids))
    cost = d.cost if d.cost is not None else np.full(len(d.ids), np.inf)
    ok = np.isfinite(cost)
    segs = [d.states[c, :, 1:3] for c in range(len(d.ids))]
    bad = [segs[c] for c in range(len(d.ids)) if not ok[c]]
    ax.add_collection(LineCollection(bad, colors="0.6", linewidths=0.6, linestyles=":", zorder=3))
    lc = LineCollection([segs[c] for c in np.flatnonzero(ok)], cmap="viridis", linewidths=1.3, zorder=4)
    lc.set_array(risk[ok])
    lc.set_clim(0.0, max(float(risk[ok].max()) if ok.any() else 1.0, 1e-3))
    ax.add_collection(lc)
    if d.chosen is not None:
        ch = segs[d.chosen]
        ax.plot(ch[:, 0], ch[:, 1], color="k", lw=4.0, zorder=7)
        ax.plot(
            ch[:, 0],
            ch[:, 1],
            color="tab:orange",
            lw=2.2,
            zorder=8,
            label=f"chosen: {d.ids[d.chosen]} (risk {risk[d.chosen]:.2f})",
        )
    ax.set_xlim(cx - VIEW_M, cx + VIEW_M)
    ax.set_ylim(cy - VIEW_M, cy + VIEW_M)
    ax.set_aspect("equal")
    ax.set_ylabel("y (m)")
    ax.set_title(
        f"decision at t = {d.time_s:.1f} s: {int(ok.sum())} of {len(d.ids)} candidates feasible and on the road "
        "(dotted: not)",
        fontsize=10,
    )
    ax.legend(loc="upper left", fontsize=8)
    cax1 = ax.inset_axes((0.0, -0.17, 0.46, 0.035))
    cax2 = ax.inset_axes((0.54, -0.17, 0.46, 0.035))
    fig.colorbar(lc, cax=cax1, orientation="horizontal", label=f"candidate risk ({run.result.metric})")
    fig.colorbar(im, cax=cax2, orientation="horizontal", label="predicted occupancy (max over the K frames)")

    # Overview: the AV's path, coloured by speed, over the map around it.
    tr = run.trace
    _draw_map(ov, {"map": route_map} if route_map is not None else scene)
    if len(tr) >= 2:
        pts = tr[:, 1:3]
        path = LineCollection(list(np.stack([pts[:-1], pts[1:]], axis=1)), cmap="plasma", linewidths=2.5, zorder=4)
        path.set_array(tr[1:, 3])
        ov.add_collection(path)
        cax3 = ov.inset_axes((0.0, -0.17, 1.0, 0.035))
        fig.colorbar(path, cax=cax3, orientation="horizontal", label="AV speed along its path (m/s)")
        ov.plot(*pts[0], "o", color="tab:green", ms=8, zorder=6, label="entry")
        ov.plot(*pts[-1], "s", color="k", ms=7, zorder=6, label="end")
        # A square view around the path, so a long straight route does not squash the panel.
        mid = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
        half = 0.5 * float(np.ptp(pts, axis=0).max()) + 20.0
        ov.set_xlim(mid[0] - half, mid[0] + half)
        ov.set_ylim(mid[1] - half, mid[1] + half)
    ov.plot(cx, cy, "*", color="tab:orange", ms=14, mec="k", zorder=7, label="the decision shown")
    ov.set_aspect("equal", adjustable="box")
    ov.legend(loc="best", fontsize=8)
    r = run.result
    ov.set_title(
        f"episode: {r.time_s:.1f} s, route {100 * r.route_completion:.0f} %, mean {r.mean_speed_mps:.1f} m/s, "
        f"collisions {r.collisions}, conflicts {r.conflicts} (SUMO ssm {r.ssm_conflicts}),\n"
        f"decisions {r.decisions}: p50 {r.decision_ms_p50:.0f} ms, p99 {r.decision_ms_p99:.0f} ms, "
        f"misses {r.decision_misses}",
        fontsize=10,
    )

    # The K frames, each on its own scale, cropped like the close-up.
    for i in range(k):
        a = fig.add_subplot(grid[1, i])
        _draw_map(a, scene)
        _draw_heatmap(a, heatmaps, frames[i], vmax)
        _draw_vehicles(a, scene)
        a.set_xlim(cx - FRAME_VIEW_M, cx + FRAME_VIEW_M)
        a.set_ylim(cy - FRAME_VIEW_M, cy + FRAME_VIEW_M)
        a.set_aspect("equal")
        a.set_xticks([])
        a.set_yticks([])
        a.set_title(f"H_{i + 1}: t0 + {heatmaps.times_s[i] - d.time_s:.1f} s", fontsize=9)
    fig.suptitle(title, fontsize=12)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100, bbox_inches="tight")
    plt.close(fig)
    return out
