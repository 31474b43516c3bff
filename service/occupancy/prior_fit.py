"""Fitting the kinematic prior's spread to recorded motion, and scoring it (issue 15, item 1).

**Samples.** For every participant present at a scene's t0 (`to_scene` + `scene_arrays`, the
serving code's own state estimate), propagate its last state with CTRA to each horizon tau_k
and take the recorded position there; the residual e = (e_long, e_lat) is the recorded minus
the propagated centre in the propagated heading's frame.

**Objective.** For one participant, predicted occupancy is the separable closed form of
`kinematic.py`, p(u, s) = P_L(u - e_long; sigma_long) * P_W(s - e_lat; sigma_lat) with
P_L(x; sigma) = Phi((x + L/2)/sigma) - Phi((x - L/2)/sigma), and the truth is its recorded
footprint (taken aligned with the predicted heading). Summed over cells of side r, its Brier
score sum (p - y)^2 = sum p^2 - 2 sum p y + sum y separates per axis, and each factor has a
closed form through R_s(x) = E[max(x - D, 0)] = x Phi(x/s) + s phi(x/s), D ~ N(0, s^2):

    sum_u P_L^2     = [R_{sqrt2 sigma}(L) - 2 R_{sqrt2 sigma}(0) + R_{sqrt2 sigma}(-L)] / r
    sum_u P_L * y_L = [R_sigma(e + L) - 2 R_sigma(e) + R_sigma(e - L)] / r
    sum_u y_L       = L / r

(the lattice sums replaced by their integrals, exact up to aliasing at the cell size). For a
grid G of candidate sigmas the pooled score of a bin is then a G x G matrix
A_long^T A_lat - 2 C_long^T C_lat + const, and the fit is its argmin: the minimum-Brier spread
per (class, acceleration bin, horizon, speed bin). A bin with fewer than `min_count` samples
takes the pooled fit of its (class, speed, horizon) over accelerations, then the vehicle
class's, then all speeds'.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.special import ndtr

from service.occupancy.fitted_prior import (
    ACCEL_EDGES,
    CLASS_OF_TYPE,
    CLASSES,
    SPEED_EDGES,
    FittedPriorParams,
    accel_bin,
    speed_bin,
)
from service.occupancy.motion import propagate_ctra_each
from service.occupancy.readers.recording import Recording, future_positions, present_ids, to_scene
from service.occupancy.scene_arrays import scene_arrays

__all__ = [
    "SIGMA_GRID",
    "MotionSamples",
    "brier_terms",
    "fit_prior",
    "motion_samples",
    "recording_views",
    "source_kind",
]

TIMES_S = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0)
SIGMA_GRID = np.geomspace(0.05, 25.0, 56)  # candidate sigmas, m (ratio 1.12 between neighbours)
RES_M = 0.5  # the cell size the Brier sums are taken at (the heatmaps')
_PHI0 = 1.0 / math.sqrt(2.0 * math.pi)


@dataclass
class MotionSamples:
    """One row per participant present at some t0: its state, footprint and residuals [N, K]."""

    cls: np.ndarray  # [N] class index (CLASSES)
    speed: np.ndarray  # [N] m/s, the service's estimate at t0
    accel: np.ndarray  # [N] m/s^2
    length: np.ndarray  # [N] m
    width: np.ndarray  # [N] m
    e_long: np.ndarray  # [N, K] recorded minus propagated centre, along the propagated heading
    e_lat: np.ndarray  # [N, K] across it (left positive)
    valid: np.ndarray  # [N, K] a recorded position exists at t0 + tau_k
    source: np.ndarray  # [N] index into `sources`
    sources: list[str]

    @staticmethod
    def concat(parts: Sequence[MotionSamples]) -> MotionSamples:
        names = sorted({s for p in parts for s in p.sources})
        idx = {n: i for i, n in enumerate(names)}
        remap = [np.array([idx[s] for s in p.sources], dtype=np.int64) for p in parts]
        cat = lambda f: np.concatenate([getattr(p, f) for p in parts])  # noqa: E731
        return MotionSamples(
            cat("cls"),
            cat("speed"),
            cat("accel"),
            cat("length"),
            cat("width"),
            cat("e_long"),
            cat("e_lat"),
            cat("valid"),
            np.concatenate([r[p.source] for r, p in zip(remap, parts, strict=True)]),
            names,
        )

    def __len__(self) -> int:
        return len(self.cls)


def motion_samples(
    rec: Recording, t0: float, ego_id: str, times_s: Sequence[float] = TIMES_S, source: str = ""
) -> MotionSamples:
    """Residuals of every participant present at t0 (the ego included) in the scene seen from `ego_id`."""
    scene = to_scene(rec, t0, ego_id)
    arr = scene_arrays(scene)
    parts = [scene.ego, *scene.others]
    present = np.concatenate([[True], arr.other_last_seen <= 1e-6])
    # the state of every participant, the ego first: MotionState fields stacked
    fields = ("x", "y", "heading", "speed", "accel", "yaw_rate")
    from service.occupancy.motion import MotionState

    both = MotionState(*(np.concatenate([getattr(arr.ego, f), getattr(arr.others, f)])[present] for f in fields))
    ids = [p.id for p, keep in zip(parts, present, strict=True) if keep]
    types = [p.type for p, keep in zip(parts, present, strict=True) if keep]
    feet = np.array([p.footprint for p, keep in zip(parts, present, strict=True) if keep], dtype=np.float64).reshape(
        -1, 2
    )
    times = np.asarray(times_s, dtype=np.float64)
    prop = propagate_ctra_each(both, np.broadcast_to(times, (len(ids), times.size)).copy())
    fut = future_positions(rec, t0, times_s, ids)
    dx, dy = fut[..., 0] - prop.x, fut[..., 1] - prop.y
    c, s = np.cos(prop.heading), np.sin(prop.heading)
    valid = np.isfinite(dx) & np.isfinite(dy)
    return MotionSamples(
        cls=np.array([CLASS_OF_TYPE[t] for t in types], dtype=np.int64),
        speed=np.asarray(both.speed, dtype=np.float64),
        accel=np.asarray(both.accel, dtype=np.float64),
        length=feet[:, 0],
        width=feet[:, 1],
        e_long=np.where(valid, c * dx + s * dy, 0.0),
        e_lat=np.where(valid, -s * dx + c * dy, 0.0),
        valid=valid,
        source=np.zeros(len(ids), dtype=np.int64),
        sources=[source or rec.source],
    )


# ----------------------------------------------------------------------------- data sources


def source_kind(path: Path) -> str:
    """What a --data folder holds: 'av2' (Argoverse 2 layout samples), 'argoverse1', 'commonroad',
    'ethucy' or 'scenarionet' (pickles)."""
    p = Path(path)
    if not p.exists():
        raise ValueError(f"{path}: no such file or folder")
    if p.suffix == ".pkl" or (p.is_dir() and any(p.glob("*.pkl"))):
        return "scenarionet"
    if (p.is_file() and p.suffix == ".parquet") or (p / "forecasting.parquet").is_file():
        return "argoverse1"
    if any(p.rglob("*.xml")) and any("commonRoad" in f.read_text(errors="ignore")[:400] for f in p.rglob("*.xml")):
        return "commonroad"
    if any(p.glob("*.txt")) and not any(p.glob("*/scenario_*.parquet")):
        return "ethucy"
    if any(p.glob("*/scenario_*.parquet")) or any(p.glob("scenario_*.parquet")):
        return "av2"
    raise ValueError(f"{path}: no Argoverse 1 / 2, CommonRoad or ETH/UCY data found")


def _is_validation(recording_id: str, share: int = 20) -> bool:
    """1 in `share` recordings by a hash of the id, the same in every run: held back from the fit."""
    return int(hashlib.sha256(recording_id.encode()).hexdigest()[:8], 16) % share == 0


def recording_views(
    path: Path, limit: int | None = None, with_map: bool = False
) -> Iterator[tuple[Recording, float, str]]:
    """(recording, t0, perspective id) for every scene a --data folder gives.

    av2: each sample at timestep 49 from "AV"; argoverse1: each scenario at timestep 19 from
    its AV; commonroad: t0 every 1 s from 1 s, seen from the first obstacle present; ethucy:
    t0 every 2 s from 2 s, seen from the first pedestrian present; scenarionet: t0 every 2 s
    from 2 s while 3 s of the recording vehicle's future remain. `with_map`: read av2 maps
    too (the fit needs none).
    """
    kind = source_kind(path)
    n = 0

    def stop() -> bool:
        return limit is not None and n >= limit

    if kind == "av2":
        from service.occupancy.readers.av2 import read_av2_sample

        folders = [Path(path)] if any(Path(path).glob("scenario_*.parquet")) else sorted(Path(path).iterdir())
        for d in (q for q in folders if q.is_dir()):
            if not any(d.glob("scenario_*.parquet")):
                continue
            yield read_av2_sample(d, with_map=with_map), 4.9, "AV"
            n += 1
            if stop():
                return
    elif kind == "argoverse1":
        from service.occupancy.readers.argoverse1 import iter_argoverse1, t0_of

        f = Path(path) if Path(path).is_file() else Path(path) / "forecasting.parquet"
        for rec in iter_argoverse1(f, limit=limit):
            yield rec, t0_of(rec), rec.ego_id or ""
    elif kind == "scenarionet":
        from service.occupancy.readers.scenarionet import read_scenarionet

        files = [Path(path)] if Path(path).is_file() else sorted(Path(path).glob("*.pkl"))
        for f in files:
            rec = read_scenarionet(f)
            ego = rec.track(rec.ego_id or "")
            for i in range(20, len(ego.t_s) - 30, 20):
                yield rec, float(ego.t_s[i]), ego.track_id
                n += 1
                if stop():
                    return
    elif kind in ("commonroad", "ethucy"):
        from service.occupancy.readers.commonroad import read_commonroad
        from service.occupancy.readers.ethucy import read_ethucy

        files = sorted(Path(path).rglob("*.xml")) if kind == "commonroad" else sorted(Path(path).glob("*.txt"))
        every = 1.0 if kind == "commonroad" else 2.0
        for f in files:
            rec = read_commonroad(f) if kind == "commonroad" else read_ethucy(f)
            t_all = np.unique(np.concatenate([t.t_s for t in rec.tracks]))
            t = t_all[0] + every
            while t <= t_all[-1] - 0.5 + 1e-9:
                t0 = float(t_all[np.argmin(np.abs(t_all - t))])
                ids = present_ids(rec, t0)
                if ids:
                    yield Recording(f"{rec.recording_id}@{t0:.1f}", rec.source, rec.tracks, rec.map, None), t0, ids[0]
                    n += 1
                    if stop():
                        return
                t += every


def collect(
    paths: Iterable[Path], split: str = "train", limit: int | None = None, progress: bool = True
) -> MotionSamples:
    """Motion samples from every scene of the folders; `split` 'train' or 'validation' (1 in 20 recordings)."""
    from tqdm import tqdm

    parts = []
    for path in paths:
        label = f"{source_kind(path)}:{Path(path).name}"
        for rec, t0, ego in tqdm(recording_views(path, limit), desc=label, disable=not progress, unit="scene"):
            base = rec.recording_id.split("@")[0]
            if _is_validation(base) != (split == "validation"):
                continue
            try:
                ms = motion_samples(rec, t0, ego, source=label)
            except ValueError:
                continue  # a perspective without a state at t0 (a gap in a partial track)
            if len(ms):
                parts.append(ms)
    if not parts:
        raise ValueError(f"no {split} samples in {[str(p) for p in paths]}")
    return MotionSamples.concat(parts)


# ----------------------------------------------------------------------------- the fit


def _relu_smooth(x: np.ndarray, s: np.ndarray) -> np.ndarray:
    """R_s(x) = E[max(x - D, 0)], D ~ N(0, s^2)."""
    z = x / s
    return x * ndtr(z) + s * _PHI0 * np.exp(-0.5 * z * z)


def brier_terms(
    size: np.ndarray, err: np.ndarray, sigma: np.ndarray, res: float = RES_M
) -> tuple[np.ndarray, np.ndarray]:
    """Per axis: (sum_u P^2, sum_u P y) [N, G] for footprint sizes [N], errors [N], sigmas [G]."""
    L = size[:, None]
    e = np.abs(err)[:, None]
    s = sigma[None, :]
    s2 = math.sqrt(2.0) * s
    a = (_relu_smooth(L, s2) - 2.0 * _relu_smooth(np.zeros_like(L), s2) + _relu_smooth(-L, s2)) / res
    c = (_relu_smooth(e + L, s) - 2.0 * _relu_smooth(e, s) + _relu_smooth(e - L, s)) / res
    return a, c


def fit_prior(ms: MotionSamples, times_s: Sequence[float] = TIMES_S, min_count: int = 40) -> FittedPriorParams:
    """The minimum-Brier sigma tables (see the module docstring) from training samples."""
    n_c, n_a, n_k, n_s = len(CLASSES), len(ACCEL_EDGES) + 1, len(times_s), len(SPEED_EDGES) - 1
    sl = np.full((n_c, n_a, n_k, n_s), np.nan)
    sw = np.full((n_c, n_a, n_k, n_s), np.nan)
    counts = np.zeros((n_c, n_a, n_k, n_s), dtype=np.int64)
    sb, ab = speed_bin(ms.speed), accel_bin(ms.accel)
    g = SIGMA_GRID
    for k in range(n_k):
        ok = ms.valid[:, k]
        a_l, c_l = brier_terms(ms.length[ok], ms.e_long[ok, k], g)
        a_w, c_w = brier_terms(ms.width[ok], ms.e_lat[ok, k], g)
        cell = (ms.cls[ok] * n_s + sb[ok]) * n_a + ab[ok]  # flat (class, speed, accel) index
        # the pooled score of any union of cells is the sum of its cells' matrices: one product per cell
        score = np.zeros((n_c, n_s, n_a, g.size, g.size))
        count = np.bincount(cell, minlength=n_c * n_s * n_a).reshape(n_c, n_s, n_a)
        for flat in np.flatnonzero(count.ravel()):
            sel = cell == flat
            score.reshape(-1, g.size, g.size)[flat] = a_l[sel].T @ a_w[sel] - 2.0 * (c_l[sel].T @ c_w[sel])

        def fit(mat: np.ndarray, n: int) -> tuple[float, float] | None:
            if n < min_count:
                return None
            i, j = np.unravel_index(int(np.argmin(mat)), mat.shape)
            return float(g[i]), float(g[j])

        for c in range(n_c):
            for s in range(n_s):
                pooled = fit(score[c, s].sum(axis=0), int(count[c, s].sum()))
                veh = fit(score[0, s].sum(axis=0), int(count[0, s].sum()))
                for a in range(n_a):
                    own = fit(score[c, s, a], int(count[c, s, a]))
                    if own is not None:
                        counts[c, a, k, s] = int(count[c, s, a])
                    got = own or pooled or fit(score[0, s, a], int(count[0, s, a])) or veh
                    if got is not None:
                        sl[c, a, k, s], sw[c, a, k, s] = got
        # speeds nobody was seen at: the nearest fitted speed bin of the same class and acceleration
        for c in range(n_c):
            for a in range(n_a):
                row_l, row_w = sl[c, a, k], sw[c, a, k]
                have = np.flatnonzero(np.isfinite(row_l))
                if have.size == 0:
                    src_l, src_w = sl[0, a, k], sw[0, a, k]
                    have = np.flatnonzero(np.isfinite(src_l))
                    if have.size == 0:
                        raise ValueError(f"no vehicle samples at horizon {times_s[k]} s to fit a prior from")
                else:
                    src_l, src_w = row_l, row_w
                idx = have[np.argmin(np.abs(np.arange(n_s)[:, None] - have[None, :]), axis=1)]
                sl[c, a, k] = np.where(np.isfinite(row_l), row_l, src_l[idx])
                sw[c, a, k] = np.where(np.isfinite(row_w), row_w, src_w[idx])
    # the spread of one state cannot shrink with the horizon: a running maximum over k
    sl = np.maximum.accumulate(sl, axis=2)
    sw = np.maximum.accumulate(sw, axis=2)
    prov = {
        "objective": "minimum Brier, closed form per axis (service/occupancy/prior_fit.py)",
        "samples": len(ms),
        "samples_per_source": {src: int((ms.source == i).sum()) for i, src in enumerate(ms.sources)},
        "sigma_grid_m": [float(g[0]), float(g[-1]), int(g.size)],
        "min_count": min_count,
    }
    return FittedPriorParams(tuple(float(t) for t in times_s), sl, sw, counts, provenance=prov)
