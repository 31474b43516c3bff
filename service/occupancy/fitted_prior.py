"""The fitted kinematic prior: the kinematic predictor's propagation and rasterisation with a
position spread fitted to recorded motion (issue 15, item 1), instead of the hand-set growth.

Each participant is propagated with CTRA from its last state exactly as `kinematic.py` does
(speed clamped at 0, yaw rate 0 below 0.5 m/s). Its centre error at horizon tau, along and
across the propagated heading, is Gaussian with

    sigma_long = S_long[c, a, k](v),   sigma_lat = S_lat[c, a, k](v)

a table per participant class c (vehicle: vehicle, bus, truck; two-wheeler: cyclist,
motorcyclist; pedestrian; unknown), acceleration bin a (braking, steady, accelerating),
fitted horizon tau_k, read by linear interpolation in the speed v between speed-bin centres
(clamped at the ends) and in tau between the fitted horizons (through sigma_0 at tau = 0,
extrapolated linearly past the last one for participants last seen before t0). The table is
fitted by minimum Brier score (`service.occupancy.prior_fit`), so a participant class and state
that stays put in the data (a stopped car) keeps a tight spread: the spread grows with the
motion the data shows, not with the horizon alone.

The parameters are a JSON file (`FittedPriorParams.save`), kept in the model store beside the
model that uses them. `pora-occupancy/1` keeps the hand-set `KinematicPredictor` prior.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from service.contract.errors import EncoderUnavailable
from service.contract.schemas import Scene
from service.occupancy.grid import GridSpec
from service.occupancy.kinematic import KinematicConfig, kinematic_heatmaps
from service.occupancy.scene_arrays import SceneArrays, scene_arrays

__all__ = [
    "ACCEL_EDGES",
    "CLASSES",
    "CLASS_OF_TYPE",
    "SPEED_EDGES",
    "FittedPriorParams",
    "FittedPriorPredictor",
    "accel_bin",
    "speed_bin",
]

CLASSES = ("vehicle", "two-wheeler", "pedestrian", "unknown")
CLASS_OF_TYPE = {
    "vehicle": 0,
    "bus": 0,
    "truck": 0,
    "cyclist": 1,
    "motorcyclist": 1,
    "pedestrian": 2,
    "unknown": 3,
}
SPEED_EDGES = (0.0, 0.3, 1.0, 2.0, 4.0, 7.0, 10.0, 14.0, 19.0, 25.0, 40.0)  # m/s; the last bin is open
ACCEL_EDGES = (-1.0, 1.0)  # m/s^2: braking below, accelerating above, steady between
FORMAT = "pora-fitted-prior/1"


def speed_bin(v: np.ndarray) -> np.ndarray:
    return np.clip(np.searchsorted(np.asarray(SPEED_EDGES), v, side="right") - 1, 0, len(SPEED_EDGES) - 2)


def accel_bin(a: np.ndarray) -> np.ndarray:
    return np.searchsorted(np.asarray(ACCEL_EDGES), a, side="right")


@dataclass(frozen=True)
class FittedPriorParams:
    """sigma tables [class, accel bin, horizon, speed bin] in metres, and how they were fitted."""

    times_s: tuple[float, ...]
    sigma_long: np.ndarray  # [C, A, K, S]
    sigma_lat: np.ndarray  # [C, A, K, S]
    counts: np.ndarray  # [C, A, K, S] samples behind each cell (0: filled from a coarser pool)
    sigma_0_m: float = KinematicConfig().sigma_0_m
    provenance: dict[str, Any] | None = None

    @property
    def speed_centres(self) -> np.ndarray:
        e = np.asarray(SPEED_EDGES)
        return 0.5 * (e[:-1] + e[1:])

    def sigmas(
        self, classes: np.ndarray, speed: np.ndarray, accel: np.ndarray, tau: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """(sigma_long, sigma_lat) [M, K'] for M participants at horizons tau [M, K']."""
        c = np.asarray(classes, dtype=np.int64)
        a = accel_bin(np.asarray(accel, dtype=np.float64))
        v = np.asarray(speed, dtype=np.float64)
        tau = np.asarray(tau, dtype=np.float64)
        out = []
        centres = self.speed_centres
        # speed interpolation weights, shared by both tables: [M]
        j = np.clip(np.searchsorted(centres, v) - 1, 0, len(centres) - 2)
        w = np.clip((v - centres[j]) / (centres[j + 1] - centres[j]), 0.0, 1.0)
        knots = np.concatenate([[0.0], np.asarray(self.times_s)])
        for table in (self.sigma_long, self.sigma_lat):
            rows = table[c, a]  # [M, K, S]
            at_v = rows[np.arange(len(c)), :, j] * (1 - w)[:, None] + rows[np.arange(len(c)), :, j + 1] * w[:, None]
            vals = np.concatenate([np.full((len(c), 1), self.sigma_0_m), at_v], axis=1)  # [M, K + 1]
            # piecewise linear in tau through the knots, linear extrapolation past the last
            kk = np.clip(np.searchsorted(knots, tau, side="right") - 1, 0, len(knots) - 2)
            t0, t1 = knots[kk], knots[kk + 1]
            m = np.arange(len(c))[:, None]
            v0, v1 = vals[m, kk], vals[m, kk + 1]
            s = v0 + (v1 - v0) * (tau - t0) / (t1 - t0)
            out.append(np.maximum(s, 0.05))
        return out[0], out[1]

    def to_json(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "classes": list(CLASSES),
            "speed_edges_mps": list(SPEED_EDGES),
            "accel_edges_mps2": list(ACCEL_EDGES),
            "times_s": list(self.times_s),
            "sigma_0_m": self.sigma_0_m,
            "sigma_long_m": np.round(self.sigma_long, 5).tolist(),
            "sigma_lat_m": np.round(self.sigma_lat, 5).tolist(),
            "counts": self.counts.astype(int).tolist(),
            "provenance": self.provenance or {},
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> FittedPriorParams:
        if d.get("format") != FORMAT:
            raise ValueError(f"not a fitted prior ({FORMAT}): format={d.get('format')!r}")
        if tuple(d["classes"]) != CLASSES or tuple(d["speed_edges_mps"]) != SPEED_EDGES:
            raise ValueError("fitted prior bins differ from this version's CLASSES / SPEED_EDGES")
        if tuple(d["accel_edges_mps2"]) != ACCEL_EDGES:
            raise ValueError("fitted prior accel bins differ from this version's ACCEL_EDGES")
        shape = (len(CLASSES), len(ACCEL_EDGES) + 1, len(d["times_s"]), len(SPEED_EDGES) - 1)
        sl, sw = np.asarray(d["sigma_long_m"], np.float64), np.asarray(d["sigma_lat_m"], np.float64)
        if sl.shape != shape or sw.shape != shape or not (np.isfinite(sl).all() and np.isfinite(sw).all()):
            raise ValueError(f"fitted prior tables must be finite and shaped {shape}")
        return cls(
            times_s=tuple(float(t) for t in d["times_s"]),
            sigma_long=sl,
            sigma_lat=sw,
            counts=np.asarray(d["counts"], np.int64),
            sigma_0_m=float(d["sigma_0_m"]),
            provenance=d.get("provenance") or {},
        )

    def save(self, path: Path) -> None:
        Path(path).write_text(json.dumps(self.to_json(), indent=1) + "\n")

    @classmethod
    def load(cls, path: Path) -> FittedPriorParams:
        return cls.from_json(json.loads(Path(path).read_text()))

    def digest(self) -> str:
        """sha256 of the tables (the version the predictor reports)."""
        h = hashlib.sha256()
        for a in (self.sigma_long, self.sigma_lat):
            h.update(np.round(a, 5).astype("<f8").tobytes())
        h.update(json.dumps([self.times_s, self.sigma_0_m]).encode())
        return h.hexdigest()


class FittedPriorPredictor:
    """The kinematic predictor with the fitted spread; the prior the next learned model takes."""

    name = "fitted-prior"

    def __init__(self, params: FittedPriorParams, config: KinematicConfig | None = None):
        self.params = params
        self.config = config or KinematicConfig()
        self.version = params.digest()[:12]

    @property
    def has_encoder(self) -> bool:
        return False

    def heatmaps(self, scene: Scene, arrays: SceneArrays, grid: GridSpec, times_s: Sequence[float]) -> np.ndarray:
        """[K, rows, cols] for one scene on `grid` (already in the scene's frame)."""
        classes = np.array([CLASS_OF_TYPE[p.type] for p in scene.others], dtype=np.int64)

        def spread(arr: SceneArrays, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            return self.params.sigmas(classes, arr.others.speed, arr.others.accel, tau)

        return kinematic_heatmaps(arrays, grid, times_s, self.config, spread=spread)

    def predict(self, scenes: Sequence[Scene], grid: GridSpec, times_s: Sequence[float]) -> np.ndarray:
        out = []
        for sc in scenes:
            arr = scene_arrays(sc)
            frame = grid.with_frame(float(arr.ego.x[0]), float(arr.ego.y[0]), float(arr.ego.heading[0]))
            out.append(self.heatmaps(sc, arr, frame, times_s))
        return np.stack(out) if out else np.zeros((0, len(times_s), grid.rows, grid.cols), np.float32)

    def encode(self, scenes: Sequence[Scene]) -> np.ndarray:
        raise EncoderUnavailable(self.name)
