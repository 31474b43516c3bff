"""Scoring occupancy predictors on recordings, on the heatmap grid (SPEC section 5 metrics).

Ground truth is the recorded footprint of every non-ego participant at t0 + tau_k (interpolated
between recorded states, `future_positions`), rasterised on the ego grid at t0 (cell centre
inside). Predictors are scored through their `predict` (the serving path). Besides the
kinematic predictor and the fitted prior, `ConstantVelocityFootprint` is the field's simplest
baseline: each participant's footprint drawn, with probability 1, where its current velocity
takes it.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from service.contract.errors import EncoderUnavailable
from service.contract.schemas import Scene
from service.occupancy.grid import GridSpec
from service.occupancy.metrics import ECE_BINS, MetricAccumulator
from service.occupancy.predictor import Predictor
from service.occupancy.raster import rasterize_polygons, rasterize_rectangles
from service.occupancy.readers.recording import Recording, future_positions, to_scene
from service.occupancy.scene_arrays import ego_grid, scene_arrays

__all__ = ["ConstantVelocityFootprint", "EvalCase", "reliability_png", "score", "truth_heatmaps"]

TIMES_S = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0)


@dataclass
class EvalCase:
    scene: Scene
    truth: np.ndarray  # [K, rows, cols] float32 in {0, 1}
    drivable: np.ndarray | None  # [rows, cols] bool, None without drivable areas


def truth_heatmaps(rec: Recording, t0: float, scene: Scene, grid: GridSpec, times_s: Sequence[float]) -> np.ndarray:
    """[K, rows, cols]: every non-ego participant's recorded footprint at t0 + tau_k on `grid` (framed)."""
    others = [t for t in rec.tracks if t.track_id != scene.ego_id]
    out = np.zeros((len(times_s), grid.rows, grid.cols), dtype=np.float32)
    if not others:
        return out
    from service.contract.schemas import DEFAULT_FOOTPRINTS

    ids = [t.track_id for t in others]
    fut = future_positions(rec, t0, times_s, ids)  # [M, K, 3]
    ln = np.array([t.length_m or DEFAULT_FOOTPRINTS[t.type][0] for t in others])
    wd = np.array([t.width_m or DEFAULT_FOOTPRINTS[t.type][1] for t in others])
    for k in range(len(times_s)):
        xy, hd = fut[:, k, :2], fut[:, k, 2]
        # a participant that does not move keeps the heading of its last motion (0 if it never moved)
        prev = fut[:, k - 1, 2] if k else np.full(len(ids), np.nan)
        hd = np.where(np.isfinite(hd), hd, np.where(np.isfinite(prev), prev, 0.0))
        fut[:, k, 2] = hd
        ok = np.isfinite(xy).all(axis=1)
        if ok.any():
            out[k] = rasterize_rectangles(grid, xy[ok], hd[ok], ln[ok], wd[ok])
    return out


def recording_case(rec: Recording, t0: float, ego_id: str, grid: GridSpec | None = None) -> EvalCase:
    scene = to_scene(rec, t0, ego_id)
    g = ego_grid(scene, grid or GridSpec())
    drivable = None
    if scene.map is not None and scene.map.drivable_areas:
        drivable = rasterize_polygons(g, [a.polygon for a in scene.map.drivable_areas])
    return EvalCase(scene, truth_heatmaps(rec, t0, scene, g, TIMES_S), drivable)


class ConstantVelocityFootprint:
    """Each participant's footprint (p = 1) at its position + velocity * tau, heading kept."""

    name = "cv-footprint"
    version = "1"

    @property
    def has_encoder(self) -> bool:
        return False

    def predict(self, scenes: Sequence[Scene], grid: GridSpec, times_s: Sequence[float]) -> np.ndarray:
        out = np.zeros((len(scenes), len(times_s), grid.rows, grid.cols), dtype=np.float32)
        for b, sc in enumerate(scenes):
            arr = scene_arrays(sc)
            g = grid.with_frame(float(arr.ego.x[0]), float(arr.ego.y[0]), float(arr.ego.heading[0]))
            o = arr.others
            if not len(o.x):
                continue
            vx, vy = o.speed * np.cos(o.heading), o.speed * np.sin(o.heading)
            for k, t in enumerate(times_s):
                tau = arr.other_last_seen + t
                xy = np.stack([o.x + vx * tau, o.y + vy * tau], axis=1)
                out[b, k] = rasterize_rectangles(g, xy, o.heading, arr.other_lengths, arr.other_widths)
        return out

    def encode(self, scenes: Sequence[Scene]) -> np.ndarray:
        raise EncoderUnavailable(self.name)


def score(
    cases: Iterable[EvalCase],
    predictors: Mapping[str, Predictor],
    grid: GridSpec | None = None,
    keep_samples: bool = False,
) -> dict[str, MetricAccumulator]:
    """Pooled metric accumulators per predictor over the cases (each predicted one scene at a time;
    `keep_samples`: each scene's sums kept, for `bootstrap.bootstrap_metrics`)."""
    g = grid or GridSpec()
    acc = {name: MetricAccumulator(len(TIMES_S), keep_samples=keep_samples) for name in predictors}
    for case in cases:
        for name, p in predictors.items():
            pred = p.predict([case.scene], g, TIMES_S)[0]
            acc[name].add(pred, case.truth, case.drivable)
    return acc


def reliability_png(accs: Mapping[str, MetricAccumulator], path: Path, title: str = "") -> None:
    """Reliability diagrams, one panel per horizon: observed frequency vs mean predicted p per ECE bin."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k_len = len(TIMES_S)
    fig, axes = plt.subplots(1, k_len, figsize=(3.0 * k_len, 3.2), sharey=True)
    for k, ax in enumerate(np.atleast_1d(axes)):
        ax.plot([0, 1], [0, 1], color="0.7", lw=0.8)
        for name, acc in accs.items():
            st = acc.steps[k]
            nz = st.ece_n > 0
            mp = st.ece_p[nz] / st.ece_n[nz]
            my = st.ece_y[nz] / st.ece_n[nz]
            ax.plot(mp, my, marker="o", ms=3, lw=1, label=name)
        ax.set_title(f"{TIMES_S[k]:.1f} s")
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)
        ax.set_xlabel("predicted p")
    np.atleast_1d(axes)[0].set_ylabel(f"observed frequency ({ECE_BINS} bins)")
    np.atleast_1d(axes)[0].legend(fontsize=7, loc="upper left")
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
