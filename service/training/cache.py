"""A dataset in the Argoverse 2 layout -> one cached file of model inputs and targets.

Reading parquet + map JSON and rasterising costs far more than a training step; training reads each sample
many times, so `build_cache` does it once and writes `<out>.npz` (plus the large arrays as
`.npy` files beside it, memory-mapped when read):

    features   ego, ego_mask, agents, agent_mask, polylines, polyline_mask (float16 / bool)
    prior      uint8 [S, K, R, C]   the prior's heatmaps (kinematic, or the fitted prior), square-root quantised
    target     uint8 [S, K, R*C/8]  the ground-truth footprints, bit-packed
    drivable   int8  [S, R, C]      +1 / -1 / 0 (see `service.occupancy.context`)
    meta       sample ids, ego types, the dataset's content hash and the config used

A sample folder is anything `load_sample` reads (`pora sim dataset` output, or the real
Argoverse 2 data). The cache is keyed by the dataset's manifest content hash (or the file list) and, for the fitted
prior, the prior's sha256. `write_cache` takes any samples (`CacheItem`s): the real recordings'
come from `service.training.recording_cache`.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from service.contract.schemas import Scene
from service.occupancy.context import PriorSource, drivable_channel, kinematic_prior
from service.occupancy.features import FeatureConfig, scene_features
from service.occupancy.grid import GridSpec
from service.occupancy.ground_truth import load_sample

__all__ = [
    "CacheItem",
    "CachedDataset",
    "build_cache",
    "cache_key",
    "dataset_info",
    "sample_dirs",
    "sample_scenarios",
    "write_cache",
]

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


def sample_scenarios(info: dict[str, Any]) -> dict[str, str]:
    """Sample id -> its scenario (network), from the manifest of the dataset `info` describes; {} without one
    (the real recordings' caches, a folder of samples with no manifest)."""
    if not info.get("path"):
        return {}
    manifest = Path(str(info["path"])) / "manifest.json"
    if not manifest.is_file():
        return {}
    samples = json.loads(manifest.read_text()).get("samples", [])
    return {str(s["id"]): str(s["scenario"]) for s in samples if "id" in s and "scenario" in s}


def _times(steps: int, dt_s: float) -> list[float]:
    return [(k + 1) * dt_s for k in range(steps)]


@dataclass
class CacheItem:
    """One sample to cache: its id, the scene, the ground truth [K, R, C] and where it came from."""

    sample_id: str
    scene: Scene
    target: np.ndarray


def _av2_items(
    root: Path, steps: int, dt_s: float, g: GridSpec, fcfg: FeatureConfig, limit: int | None
) -> Iterator[CacheItem]:
    dirs = sample_dirs(root)[:limit]
    if not dirs:
        raise FileNotFoundError(f"{root}: no samples (folders with scenario_*.parquet)")
    for d in dirs:
        scene, gt, _ = load_sample(d, steps=steps, dt_s=dt_s, grid=g, history_steps=fcfg.history_steps)
        yield CacheItem(d.name, scene, gt)


def build_cache(
    root: Path,
    out: Path,
    features: FeatureConfig | None = None,
    grid: GridSpec | None = None,
    steps: int = 6,
    dt_s: float = 0.5,
    limit: int | None = None,
    progress: bool = True,
    prior: PriorSource | None = None,
    prior_digest: str | None = None,
) -> Path:
    """Cache a dataset (see the module docstring); returns the .npz path. Reuses a cache of the same content.

    `prior` (with its `prior_digest`, the sha256 of its parameters): the prior channel comes from it
    (the fitted prior) instead of today's kinematic predictor; the digest is part of the key, so a
    cache is reused by every retrain on the same prior and never by one on another.
    """
    info = dataset_info(root)
    return write_cache(
        _av2_items(Path(root), steps, dt_s, grid or GridSpec(), features or FeatureConfig(), limit),
        info,
        out,
        features,
        grid,
        steps,
        dt_s,
        key_extra=[limit],
        progress=progress,
        label=Path(root).name,
        prior=prior,
        prior_digest=prior_digest,
    )


def cache_key(
    info: dict[str, Any],
    fcfg: FeatureConfig,
    g: GridSpec,
    steps: int,
    dt_s: float,
    key_extra: list[Any],
    prior_digest: str | None,
) -> str:
    parts: list[Any] = [info["content_hash"], fcfg.to_dict(), g.__dict__, steps, dt_s, *key_extra]
    if prior_digest is not None:  # absent for the kinematic prior, so older caches keep their keys
        parts.append({"prior_sha256": prior_digest})
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:16]


def write_cache(
    items: Iterable[CacheItem],
    info: dict[str, Any],
    out: Path,
    features: FeatureConfig | None = None,
    grid: GridSpec | None = None,
    steps: int = 6,
    dt_s: float = 0.5,
    key_extra: list[Any] | None = None,
    progress: bool = True,
    label: str = "",
    prior: PriorSource | None = None,
    prior_digest: str | None = None,
) -> Path:
    """The cache of `items` at `out` (.npz + .prior.npy), unless one with the same key is there."""
    if (prior is None) != (prior_digest is None):
        raise ValueError("a prior source needs its digest (and a digest its source)")
    fcfg = features or FeatureConfig()
    g = grid or GridSpec()
    key = cache_key(info, fcfg, g, steps, dt_s, list(key_extra or []), prior_digest)
    out = Path(out)
    npz = out.with_suffix(".npz")
    if npz.exists():
        with np.load(npz, allow_pickle=False) as z:
            if str(z["key"]) == key:
                return npz
    out.parent.mkdir(parents=True, exist_ok=True)
    bits = (g.rows * g.cols + 7) // 8
    ids, ego_types = [], []
    times = _times(steps, dt_s)
    # Every array goes to disk as it comes, in the dtype it is stored in, and is read back memory-mapped:
    # a 50,000-sample set holds ~200 KB a sample in float32 features before stacking, 10 GB and twice
    # that with the stack's copy, where this keeps one sample in memory.
    spools = {k: _Spool(out.with_suffix(f".{k}.raw")) for k in ARRAY_NAMES}
    try:
        for item in tqdm(items, desc=f"cache {label}", unit="sample", disable=not progress):
            scene = item.scene
            f = scene_features(scene, fcfg)
            for k in FEATURE_NAMES:
                spools[k].add(np.asarray(getattr(f, k), dtype=bool if k.endswith("mask") else np.float16))
            spools["prior"].add(np.asarray(kinematic_prior(scene, g, times, source=prior), dtype=np.uint8))
            spools["target"].add(np.packbits(item.target.reshape(steps, -1) > 0.5, axis=-1))
            spools["drivable"].add(drivable_channel(scene, g).astype(np.int8))
            ids.append(item.sample_id)
            ego_types.append(scene.ego.type)
        n = len(ids)
        if not n:
            raise FileNotFoundError(f"{label}: no samples to cache")
        prior_src = spools["prior"].array(n)
        dst = np.lib.format.open_memmap(out.with_suffix(".prior.npy"), "w+", np.uint8, prior_src.shape)
        for i in range(0, n, 256):
            dst[i : i + 256] = prior_src[i : i + 256]
        dst.flush()
        del dst, prior_src
        cfg_json = {"features": fcfg.to_dict(), "grid": g.__dict__, "steps": steps, "dt_s": dt_s}
        cfg_json["prior_sha256"] = prior_digest or "kinematic"
        payload: dict[str, np.ndarray] = {
            "key": np.array(key),
            "ids": np.array(ids),
            "ego_types": np.array(ego_types),
            "target": spools["target"].array(n),
            "drivable": spools["drivable"].array(n),
            "info": np.array(json.dumps(info)),
            "config": np.array(json.dumps(cfg_json)),
            **{k: spools[k].array(n) for k in FEATURE_NAMES},
        }
        # The memory-mapped arrays are written in chunks (numpy's format writer), never whole in memory.
        np.savez(npz, **payload)  # type: ignore[arg-type]
        assert payload["target"].shape[1:] == (steps, bits)
    finally:
        for sp in spools.values():
            sp.close()
    return npz


class _Spool:
    """Equal-shaped arrays appended to a raw file, read back as one memory-mapped [n, ...] array; removed on close."""

    def __init__(self, path: Path):
        self.path = path
        self.fh = path.open("wb")
        self.shape: tuple[int, ...] | None = None
        self.dtype: np.dtype[Any] | None = None

    def add(self, a: np.ndarray) -> None:
        if self.shape is None:
            self.shape, self.dtype = a.shape, a.dtype
        elif a.shape != self.shape or a.dtype != self.dtype:
            raise ValueError(f"{self.path.name}: a sample of shape {a.shape} {a.dtype} after {self.shape} {self.dtype}")
        self.fh.write(np.ascontiguousarray(a).tobytes())

    def array(self, n: int) -> np.ndarray:
        self.fh.flush()
        assert self.shape is not None and self.dtype is not None
        return np.memmap(self.path, self.dtype, "r", shape=(n, *self.shape))

    def close(self) -> None:
        self.fh.close()
        self.path.unlink(missing_ok=True)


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

    def non_finite(self, chunk: int = 2048) -> np.ndarray:
        """Indices of samples with a non-finite encoder input: a value past float16's range once scaled (SUMO's
        invalid-position marker, 2^30 m, in a track: see docs/model.md, "Non-finite samples") or a NaN. One such
        sample turns a training batch's loss into NaN for good."""
        bad = np.zeros(len(self), dtype=bool)
        for k in ("ego", "agents", "polylines"):
            a = self.arrays[k]
            for i in range(0, len(self), chunk):  # in chunks: the agents alone are 2 GB at 50,000 samples
                part = np.asarray(a[i : i + chunk])
                bad[i : i + chunk] |= ~np.isfinite(part).reshape(len(part), -1).all(axis=1)
        return np.flatnonzero(bad)

    def vehicle_targets(self) -> np.ndarray:
        """Indices of samples whose perspective participant is a vehicle (the paper's D_filtered)."""
        return np.flatnonzero(np.isin(self.ego_types, ["vehicle", "bus", "truck"]))
