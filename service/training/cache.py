"""A dataset in the Argoverse 2 layout -> one cached file of model inputs and targets.

Reading parquet + map JSON and rasterising costs far more than a training step; training reads each sample
many times, so `build_cache` does it once and writes `<out>.npz` (plus the large arrays as
`.npy` files beside it, memory-mapped when read):

    features   ego, ego_mask, agents, agent_mask, polylines, polyline_mask (float16 / bool)
    prior      uint8 [S, K, R, C]   the kinematic heatmaps, square-root quantised
    target     uint8 [S, K, R*C/8]  the ground-truth footprints, bit-packed
    drivable   int8  [S, R, C]      +1 / -1 / 0 (see `service.occupancy.context`)
    meta       sample ids, ego types, the dataset's content hash and the config used

A sample folder is anything `load_sample` reads (`pora sim dataset` output, or the real
Argoverse 2 data). The cache is keyed by the dataset's manifest content hash (or the file list).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from service.occupancy.context import drivable_channel, kinematic_prior
from service.occupancy.features import FeatureConfig, scene_features
from service.occupancy.grid import GridSpec
from service.occupancy.ground_truth import load_sample

__all__ = ["CachedDataset", "build_cache", "dataset_info", "sample_dirs"]

FEATURE_NAMES = ("ego", "ego_mask", "agents", "agent_mask", "polylines", "polyline_mask")
ARRAY_NAMES = (*FEATURE_NAMES, "prior", "target", "drivable")


def sample_dirs(root: Path) -> list[Path]:
    """Every sample folder under `root` (sorted), or `root` itself when it is one sample."""
    root = Path(root)
    if any(root.glob("scenario_*.parquet")):
        return [root]
    return sorted(p.parent for p in root.glob("*/scenario_*.parquet"))


def dataset_info(root: Path) -> dict[str, Any]:
    """The dataset's identity: its manifest's content hash, scenarios and counts (or a hash of the file list)."""
    root = Path(root)
    manifest = root / "manifest.json"
    dirs = sample_dirs(root)
    if manifest.exists():
        m = json.loads(manifest.read_text())
        return {
            "path": str(root),
            "content_hash": m.get("content_hash"),
            "samples": len(dirs),
            "scenarios": sorted(m.get("scenarios", {})),
            "counts": m.get("counts", {}),
            "holdout": bool(m.get("holdout", False)),
            "seed": m.get("seed"),
        }
    h = hashlib.sha256()
    for d in dirs:
        for f in sorted(d.glob("*")):
            h.update(f.name.encode())
            h.update(hashlib.sha256(f.read_bytes()).digest())
    return {
        "path": str(root),
        "content_hash": h.hexdigest(),
        "samples": len(dirs),
        "scenarios": [],
        "counts": {},
        "holdout": False,
        "seed": None,
    }


def _times(steps: int, dt_s: float) -> list[float]:
    return [(k + 1) * dt_s for k in range(steps)]


def build_cache(
    root: Path,
    out: Path,
    features: FeatureConfig | None = None,
    grid: GridSpec | None = None,
    steps: int = 6,
    dt_s: float = 0.5,
    limit: int | None = None,
    progress: bool = True,
) -> Path:
    """Cache a dataset (see the module docstring); returns the .npz path. Reuses a cache of the same content."""
    fcfg = features or FeatureConfig()
    g = grid or GridSpec()
    info = dataset_info(root)
    key = hashlib.sha256(
        json.dumps(
            [info["content_hash"], fcfg.to_dict(), g.__dict__, steps, dt_s, limit], sort_keys=True, default=str
        ).encode()
    ).hexdigest()[:16]
    out = Path(out)
    npz = out.with_suffix(".npz")
    if npz.exists():
        with np.load(npz, allow_pickle=False) as z:
            if str(z["key"]) == key:
                return npz
    dirs = sample_dirs(root)[:limit]
    if not dirs:
        raise FileNotFoundError(f"{root}: no samples (folders with scenario_*.parquet)")
    out.parent.mkdir(parents=True, exist_ok=True)
    n = len(dirs)
    bits = (g.rows * g.cols + 7) // 8
    feats: dict[str, list[np.ndarray]] = {k: [] for k in FEATURE_NAMES}
    prior = np.lib.format.open_memmap(out.with_suffix(".prior.npy"), "w+", np.uint8, (n, steps, g.rows, g.cols))
    target = np.zeros((n, steps, bits), dtype=np.uint8)
    drivable = np.zeros((n, g.rows, g.cols), dtype=np.int8)
    ids, ego_types = [], []
    times = _times(steps, dt_s)
    for i, d in enumerate(tqdm(dirs, desc=f"cache {Path(root).name}", unit="sample", disable=not progress)):
        scene, gt, _ = load_sample(d, steps=steps, dt_s=dt_s, grid=g, history_steps=fcfg.history_steps)
        f = scene_features(scene, fcfg)
        for k in FEATURE_NAMES:
            feats[k].append(getattr(f, k))
        prior[i] = kinematic_prior(scene, g, times)
        target[i] = np.packbits(gt.reshape(steps, -1) > 0.5, axis=-1)
        drivable[i] = drivable_channel(scene, g).astype(np.int8)
        ids.append(d.name)
        ego_types.append(scene.ego.type)
    prior.flush()
    del prior
    arrays = {k: np.stack(v).astype(np.float16 if not k.endswith("mask") else bool) for k, v in feats.items()}
    payload: dict[str, np.ndarray] = {
        "key": np.array(key),
        "ids": np.array(ids),
        "ego_types": np.array(ego_types),
        "target": target,
        "drivable": drivable,
        "info": np.array(json.dumps(info)),
        "config": np.array(json.dumps({"features": fcfg.to_dict(), "grid": g.__dict__, "steps": steps, "dt_s": dt_s})),
        **arrays,
    }
    np.savez(npz, **payload)  # type: ignore[arg-type]
    return npz


@dataclass
class CachedDataset:
    """A cache opened for training: `batch(indices)` gives numpy arrays ready for torch."""

    arrays: dict[str, np.ndarray]
    ids: list[str]
    ego_types: list[str]
    info: dict[str, Any]
    rows: int
    cols: int

    @classmethod
    def open(cls, npz: Path) -> CachedDataset:
        z = np.load(npz, allow_pickle=False)
        arrays = {k: z[k] for k in (*FEATURE_NAMES, "target", "drivable")}
        arrays["prior"] = np.load(Path(npz).with_suffix(".prior.npy"), mmap_mode="r")
        cfg = json.loads(str(z["config"]))
        return cls(
            arrays,
            [str(s) for s in z["ids"]],
            [str(s) for s in z["ego_types"]],
            json.loads(str(z["info"])),
            int(cfg["grid"]["rows"]),
            int(cfg["grid"]["cols"]),
        )

    def __len__(self) -> int:
        return len(self.ids)

    def batch(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        idx = np.sort(np.asarray(idx))
        out = {k: np.asarray(self.arrays[k][idx]) for k in FEATURE_NAMES}
        for k in ("ego", "agents", "polylines"):
            out[k] = out[k].astype(np.float32)
        out["prior"] = np.asarray(self.arrays["prior"][idx])
        t = np.unpackbits(self.arrays["target"][idx], axis=-1, count=self.rows * self.cols)
        out["target"] = t.reshape(len(idx), -1, self.rows, self.cols).astype(np.float32)
        out["drivable"] = self.arrays["drivable"][idx].astype(np.float32)
        return out

    def subset(self, keep: np.ndarray) -> np.ndarray:
        """Indices where `keep` (a bool mask over samples) holds."""
        return np.flatnonzero(keep)

    def vehicle_targets(self) -> np.ndarray:
        """Indices of samples whose perspective participant is a vehicle (the paper's D_filtered)."""
        return np.flatnonzero(np.isin(self.ego_types, ["vehicle", "bus", "truck"]))
