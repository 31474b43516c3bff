"""Real recordings (Argoverse 1, CommonRoad, ETH/UCY) -> the training cache (`cache.write_cache`).

Each scene the readers give (`prior_fit.recording_views`: Argoverse 1 at timestep 19 from its
AV, CommonRoad every 1 s, ETH/UCY every 2 s) becomes one sample: the SPEC scene at t0 and the
recorded footprints of every other participant at t0 + k dt as ground truth
(`prior_eval.recording_case`, the same truth `pora train evaluate` scores). `split` keeps the
recordings of one side of the fitted prior's split (`prior_fit._is_validation`: 1 in 20
recordings by a hash of the id), so the model trains on the prior's training recordings and
stops early on its validation ones.

Hold-out data (`data/holdout/`, the Argoverse 2 Austin scenario, ScenarioNet pickles) is
refused here: it is evaluation only.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from service.occupancy.context import PriorSource
from service.occupancy.features import FeatureConfig
from service.occupancy.grid import GridSpec
from service.training.cache import CacheItem, write_cache

__all__ = ["EVALUATION_ONLY", "SPLITS", "build_recording_cache", "recording_info"]

SPLITS = ("train", "validation")
EVALUATION_ONLY = {"holdout", "austin-0a1e6f0a"}


def _check(path: Path) -> str:
    from service.occupancy.prior_fit import source_kind

    if EVALUATION_ONLY & set(Path(path).resolve().parts):
        raise ValueError(f"{path} is hold-out data: evaluation only, never trained or stopped on")
    kind = source_kind(Path(path))
    if kind in ("scenarionet", "av2"):
        raise ValueError(f"{path}: a {kind} set; recordings caches take Argoverse 1, CommonRoad or ETH/UCY")
    return kind


def recording_info(path: Path, split: str) -> dict[str, Any]:
    """The identity of a recordings folder: a hash of its files' names, sizes and contents, and the split."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    kind = _check(path)
    p = Path(path)
    files = [p] if p.is_file() else sorted(f for f in p.rglob("*") if f.is_file())
    h = hashlib.sha256()
    for f in files:
        h.update(str(f.relative_to(p) if f != p else f.name).encode())
        with f.open("rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    return {
        "path": str(p),
        "content_hash": h.hexdigest(),
        "kind": kind,
        "split": split,
        "samples": None,
        "scenarios": [],
        "counts": {},
        "holdout": False,
        "seed": None,
    }


def _items(path: Path, split: str, grid: GridSpec, limit: int | None, stride: int) -> Iterator[CacheItem]:
    from service.occupancy.prior_eval import recording_case
    from service.occupancy.prior_fit import _is_validation, recording_views

    n = seen = 0
    for rec, t0, ego in recording_views(Path(path), with_map=True):
        if _is_validation(rec.recording_id.split("@")[0]) != (split == "validation"):
            continue
        seen += 1
        if (seen - 1) % stride:
            continue
        try:
            case = recording_case(rec, t0, ego, grid)
        except ValueError:  # a perspective without a state at t0
            continue
        yield CacheItem(f"{rec.source}:{rec.recording_id}@{t0:.2f}", case.scene, case.truth)
        n += 1
        if limit is not None and n >= limit:
            return


def build_recording_cache(
    path: Path,
    out: Path,
    split: str,
    features: FeatureConfig | None = None,
    grid: GridSpec | None = None,
    steps: int = 6,
    dt_s: float = 0.5,
    limit: int | None = None,
    progress: bool = True,
    prior: PriorSource | None = None,
    prior_digest: str | None = None,
    stride: int = 1,
) -> Path:
    """Cache one split of a recordings folder; returns the .npz (reused when its key matches).

    `stride`: every stride-th scene of the split (in the readers' order), a thinner set over all of it."""
    if (steps, dt_s) != (6, 0.5):
        raise ValueError("recordings are cut at the six 0.5 s waypoints of prior_eval.TIMES_S")
    info = recording_info(path, split)
    g = grid or GridSpec()
    return write_cache(
        _items(path, split, g, limit, stride),
        info,
        out,
        features,
        g,
        steps,
        dt_s,
        key_extra=[limit, split, "recordings/1"] + ([stride] if stride != 1 else []),
        progress=progress,
        label=f"{Path(path).name}:{split}",
        prior=prior,
        prior_digest=prior_digest,
    )
