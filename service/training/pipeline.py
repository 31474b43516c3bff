"""`pora train pipeline`: decoder GAN -> encoder -> decoder fine-tuning -> end-to-end fine-tuning.

Each phase starts from the previous phase's weights and runs in `OUT/<n>-<phase>/`, so a rerun
resumes where it stopped. `baseline` is the paper's end-to-end comparison: the same
architecture trained from scratch, BCE only, for as many steps as the pipeline's phases together.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from service.occupancy.networks import ModelConfig
from service.training.cache import build_cache, dataset_info
from service.training.config import BASELINE_DEFAULTS, PHASE_DEFAULTS, PhaseConfig
from service.training.phases import run_phase

__all__ = ["cache_paths", "default_cache_dir", "phase_config", "run_baseline", "run_pipeline"]

ORDER = ("decoder-gan", "encoder", "finetune-decoder", "end-to-end")


def default_cache_dir() -> Path:
    return Path(os.environ.get("PORA_CACHE_DIR", Path.home() / ".cache" / "pora"))


def cache_paths(
    datasets: Sequence[Path], mcfg: ModelConfig, cache_dir: Path | None = None, progress: bool = True
) -> list[Path]:
    """Build (or reuse) the cache of every dataset; returns their .npz paths."""
    from service.occupancy.grid import GridSpec

    grid = GridSpec(mcfg.resolution_m, mcfg.rows, mcfg.cols, mcfg.x_min, mcfg.y_min)
    out = []
    for d in datasets:
        info = dataset_info(Path(d))
        tag = hashlib.sha256(f"{Path(d).resolve()} {info['content_hash']}".encode()).hexdigest()[:12]
        base = (cache_dir or default_cache_dir()) / f"{Path(d).name}-{tag}"
        out.append(build_cache(Path(d), base, mcfg.features, grid, mcfg.steps, mcfg.dt_s, progress=progress))
    return out


def phase_config(
    phase: str, overrides: dict[str, Any] | None = None, scale: float = 1.0, baseline: bool = False
) -> PhaseConfig:
    base = dict(BASELINE_DEFAULTS if baseline else PHASE_DEFAULTS[phase])
    base.update(overrides or {})
    cfg = PhaseConfig(**base)
    if scale != 1.0:
        cfg = dataclasses.replace(
            cfg, steps=max(1, round(cfg.steps * scale)), warmup_steps=max(1, round(cfg.warmup_steps * min(scale, 1.0)))
        )
    return cfg


def run_pipeline(
    caches: Sequence[Path],
    out: Path,
    mcfg: ModelConfig,
    overrides: dict[str, Any] | None = None,
    scale: float = 1.0,
    skip_end_to_end: bool = False,
    progress: bool = True,
) -> dict[str, Any]:
    """Run every phase in order; returns {"phases": [summaries], "weights": final weights path}."""
    init: Path | None = None
    summaries = []
    for n, phase in enumerate(ORDER, start=1):
        if phase == "end-to-end" and skip_end_to_end:
            break
        cfg = phase_config(phase, overrides, scale)
        s = run_phase(phase, cfg, mcfg, caches, Path(out) / f"{n}-{phase}", init=init, progress=progress)
        summaries.append(s)
        init = Path(s["weights"])
    assert init is not None
    return {"phases": summaries, "weights": str(init)}


def run_baseline(
    caches: Sequence[Path],
    out: Path,
    mcfg: ModelConfig,
    overrides: dict[str, Any] | None = None,
    scale: float = 1.0,
    progress: bool = True,
) -> dict[str, Any]:
    cfg = phase_config("end-to-end", overrides, scale, baseline=True)
    s = run_phase("end-to-end", cfg, mcfg, caches, Path(out), init=None, baseline=True, progress=progress)
    return {"phases": [s], "weights": s["weights"]}
