"""Modular (the pipeline) versus end-to-end (the baseline), over seeds: `pora train compare`.

For each seed both recipes train on the same data with the same architecture; the baseline gets
as many supervised steps as the pipeline's supervised phases together. Every final model is
then scored on the same validation samples (BCE and non-drivable share), and each run's
validation curve gives its wall time to a common target loss (the worst final loss of all
runs, so every run reaches it). Means, standard deviations and Welch's t-test per figure.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file
from scipy import stats

from service.occupancy.networks import ModelConfig, OccupancyNet
from service.training.cache import CachedDataset
from service.training.config import PhaseConfig
from service.training.data import Pool
from service.training.phases import _validate
from service.training.pipeline import run_baseline, run_pipeline

__all__ = ["compare"]


def _curve(run_dirs: Sequence[Path]) -> list[tuple[float, float]]:
    """(wall_s since the recipe started, val_bce) over consecutive phase folders."""
    points: list[tuple[float, float]] = []
    offset = 0.0
    for d in run_dirs:
        with (d / "log.csv").open() as fh:
            for row in csv.DictReader(fh):
                if row.get("val_bce"):
                    points.append((offset + float(row["wall_s"]), float(row["val_bce"])))
        offset += float(json.loads((d / "done.json").read_text())["wall_s"])
    return points


def _time_to(curve: Sequence[tuple[float, float]], target: float) -> float:
    for t, v in curve:
        if v <= target:
            return t
    return float("nan")


def _welch(a: Sequence[float], b: Sequence[float]) -> dict[str, float]:
    r = stats.ttest_ind(np.asarray(a), np.asarray(b), equal_var=False)
    return {"t": float(r.statistic), "p": float(r.pvalue)}


def compare(
    caches: Sequence[Path],
    out: Path,
    mcfg: ModelConfig,
    seeds: Sequence[int] = (0, 1, 2),
    scale: float = 0.3,
    val_samples: int = 48,
    progress: bool = True,
    overrides: dict[str, Any] | None = None,
) -> dict[str, Any]:
    out = Path(out)
    runs: dict[str, list[dict[str, Any]]] = {"modular": [], "end-to-end": []}
    datasets = [CachedDataset.open(p) for p in caches]
    pool = Pool(datasets, PhaseConfig().val_fraction)
    vcfg = PhaseConfig(val_samples=val_samples)
    for seed in seeds:
        ov = {**(overrides or {}), "seed": seed}
        mod = run_pipeline(caches, out / f"modular-s{seed}", mcfg, ov, scale, progress=progress)
        base = run_baseline(caches, out / f"end-to-end-s{seed}", mcfg, ov, scale, progress=progress)
        for label, res, dirs in (
            ("modular", mod, sorted((out / f"modular-s{seed}").glob("[0-9]-*"))),
            ("end-to-end", base, [out / f"end-to-end-s{seed}"]),
        ):
            net = OccupancyNet(mcfg)
            net.load_state_dict(load_file(res["weights"]))
            val = _validate(net, pool, vcfg, mcfg, torch.device("cpu"))
            wall = sum(float(p["wall_s"]) for p in res["phases"])
            runs[label].append(
                {
                    "seed": seed,
                    "wall_s": wall,
                    "val_bce": val["val_bce"],
                    "nd_share": val["val_nd_share"],
                    "curve": _curve(dirs),
                }
            )
    target = max(r["val_bce"] for rs in runs.values() for r in rs)
    for rs in runs.values():
        for r in rs:
            r["time_to_target_s"] = _time_to(r["curve"], target)
    summary: dict[str, Any] = {"seeds": list(seeds), "scale": scale, "target_val_bce": target, "recipes": {}}
    for label, rs in runs.items():
        summary["recipes"][label] = {
            k: {"mean": float(np.nanmean([r[k] for r in rs])), "std": float(np.nanstd([r[k] for r in rs], ddof=1))}
            for k in ("time_to_target_s", "wall_s", "val_bce", "nd_share")
        }
    summary["welch"] = {
        k: _welch([r[k] for r in runs["modular"]], [r[k] for r in runs["end-to-end"]])
        for k in ("time_to_target_s", "val_bce", "nd_share")
    }
    summary["runs"] = runs
    (out / "compare.json").write_text(json.dumps(summary, indent=1))
    return summary
