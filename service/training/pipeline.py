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
from service.training.config import BASELINE_DEFAULTS, PHASE_DEFAULTS, V2_DEFAULTS, PhaseConfig
from service.training.phases import run_phase

__all__ = [
    "cache_paths",
    "default_cache_dir",
    "phase_config",
    "recording_cache_paths",
    "run_baseline",
    "run_pipeline",
]

# Training scenes of the real recordings, thinned to fit a CPU budget (pora-occupancy/2): ETH/UCY's t0
# every 2 s gives ~2,000 heavily overlapping pedestrian scenes, Argoverse 1 ~3,700 scenarios.
RECORDING_STRIDES = {"eth-ucy": 3, "argoverse1": 2}

ORDER = ("decoder-gan", "encoder", "finetune-decoder", "end-to-end")


def default_cache_dir() -> Path:
    return Path(os.environ.get("PORA_CACHE_DIR", Path.home() / ".cache" / "pora"))


def _prior_tag(mcfg: ModelConfig) -> tuple[Any, str | None, str]:
    """(the prior source, its digest, a file-name tag): kinematic -> (None, None, "")."""
    from service.occupancy.stored import model_prior

    source = model_prior(mcfg)
    if source is None:
        return None, None, ""
    digest = source.params.digest()
    return source, digest, f"-prior{digest[:12]}"


def cache_paths(
    datasets: Sequence[Path], mcfg: ModelConfig, cache_dir: Path | None = None, progress: bool = True
) -> list[Path]:
    """Build (or reuse) the cache of every dataset; returns their .npz paths.

    On the fitted prior (`mcfg.prior == "fitted"`) the prior channel is cached per prior sha256
    (in the key and the file name): a retrain on the same prior reads it, another prior gets its own.
    """
    from service.occupancy.grid import GridSpec

    grid = GridSpec(mcfg.resolution_m, mcfg.rows, mcfg.cols, mcfg.x_min, mcfg.y_min)
    source, digest, ptag = _prior_tag(mcfg)
    out = []
    for d in datasets:
        info = dataset_info(Path(d))
        tag = hashlib.sha256(f"{Path(d).resolve()} {info['content_hash']}".encode()).hexdigest()[:12]
        base = (cache_dir or default_cache_dir()) / f"{Path(d).name}-{tag}{ptag}"
        out.append(
            build_cache(
                Path(d),
                base,
                mcfg.features,
                grid,
                mcfg.steps,
                mcfg.dt_s,
                progress=progress,
                prior=source,
                prior_digest=digest,
            )
        )
    return out


def recording_cache_paths(
    recordings: Sequence[Path],
    split: str,
    mcfg: ModelConfig,
    cache_dir: Path | None = None,
    progress: bool = True,
    limit: int | None = None,
    strides: dict[str, int] | None = None,
) -> list[Path]:
    """`cache_paths` for real recordings folders (Argoverse 1, CommonRoad, ETH/UCY), one split each.

    `strides`: folder name -> take every n-th scene of it (`RECORDING_STRIDES` by default)."""
    from service.occupancy.grid import GridSpec
    from service.training.recording_cache import build_recording_cache

    grid = GridSpec(mcfg.resolution_m, mcfg.rows, mcfg.cols, mcfg.x_min, mcfg.y_min)
    source, digest, ptag = _prior_tag(mcfg)
    out = []
    for d in recordings:
        stride = (RECORDING_STRIDES if strides is None else strides).get(Path(d).name, 1) if split == "train" else 1
        tag = hashlib.sha256(f"{Path(d).resolve()} {split} {limit}".encode()).hexdigest()[:12]
        if stride != 1:
            tag += f"-every{stride}"
        base = (cache_dir or default_cache_dir()) / f"rec-{Path(d).name}-{split}-{tag}{ptag}"
        out.append(
            build_recording_cache(
                Path(d),
                base,
                split,
                mcfg.features,
                grid,
                mcfg.steps,
                mcfg.dt_s,
                limit=limit,
                progress=progress,
                prior=source,
                prior_digest=digest,
                stride=stride,
            )
        )
    return out


def phase_config(
    phase: str,
    overrides: dict[str, Any] | None = None,
    scale: float = 1.0,
    baseline: bool = False,
    recipe: str = "v1",
) -> PhaseConfig:
    if recipe == "v2" and (phase != "end-to-end" or baseline):
        raise ValueError("recipe v2 is one end-to-end phase (not the baseline)")
    base = dict(V2_DEFAULTS if recipe == "v2" else BASELINE_DEFAULTS if baseline else PHASE_DEFAULTS[phase])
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
