"""Monte Carlo ground truth: occupancy frequencies over rollouts of one saved simulation state.

From a saved SUMO state at t0, N rollouts with different seeds (the drivers' imperfection,
Krauss `sigma`, and lane-change choices then differ) give, per grid cell and step
`t_k = t0 + k * dt`, the share of rollouts in which a non-ego footprint covers the cell: a
probabilistic ground truth to measure predictors' calibration against (SPEC section 10).

`monte_carlo_for_samples` reproduces dataset samples' simulations up to their t0 (everything is
seeded, so each state is the one its sample was cut from; one run per job serves all of that
job's samples), saves the state beside each sample and writes `mc_heatmaps.npz` there.
"""

from __future__ import annotations

import json
import zlib
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from service.occupancy.grid import GridSpec
from service.occupancy.ground_truth import load_sample
from service.occupancy.raster import rasterize_rectangles
from service.occupancy.scene_arrays import ego_grid
from sim_client.runner import SessionConfig, SumoSession
from sim_client.scenarios import load_scenarios

__all__ = [
    "monte_carlo_for_sample",
    "monte_carlo_for_samples",
    "monte_carlo_heatmaps",
    "run_until",
    "save_states",
]


def run_until(config: SessionConfig, t0_s: float, state_file: Path) -> None:
    """Simulate from the start to `t0_s` and save the state there."""
    with SumoSession(config) as sess:
        while sess.time < t0_s - 1e-6:
            sess.step()
        sess.save_state(state_file)


def monte_carlo_heatmaps(
    config: SessionConfig,
    state_file: Path,
    ego_vehicle: str,
    grid: GridSpec,
    rollouts: int = 16,
    seed: int = 0,
    steps: int = 6,
    dt_s: float = 0.5,
    speed_factor_sd: float = 0.1,
) -> tuple[np.ndarray, dict[str, Any]]:
    """[K, rows, cols] float32 frequencies in [0, 1] over `rollouts` runs from `state_file`.

    `grid` is already placed in the ego frame at t0. Every participant but `ego_vehicle` counts
    (persons too, when the config reports them, as a dataset job's does).
    Rollouts differ by SUMO's seed (Krauss `sigma` dawdling, lane-change draws, the types and
    speed factors of vehicles inserted later) and, for the vehicles present at t0, by speed
    factors redrawn per rollout (times N(1, `speed_factor_sd`); 0 turns this off).
    Returns the frequencies and facts per rollout: its seed, and per step the non-ego vehicles
    and the sum of their footprint areas in cells (the exact mass when all lie on the grid).
    """
    stride = round(dt_s / config.step_length)
    counts = np.zeros((steps, grid.rows, grid.cols), dtype=np.float32)
    info: list[dict[str, Any]] = []
    for r in range(rollouts):
        rseed = (zlib.crc32(f"{seed}:{r}".encode()) & 0x7FFFFFFF) or 1
        cfg = replace(config, seed=rseed, load_state=state_file, begin=0.0)
        vehicles: list[int] = []
        area_cells: list[float] = []
        with SumoSession(cfg) as sess:
            if speed_factor_sd > 0:
                sess.perturb_speed_factors(np.random.default_rng(rseed), speed_factor_sd, exclude=(ego_vehicle,))
            for k in range(1, steps + 1):
                for _ in range(stride):
                    st = sess.step()
                keep = [i for i, v in enumerate(st.ids) if v != ego_vehicle]
                if keep:
                    idx = np.array(keep)
                    counts[k - 1] += rasterize_rectangles(
                        grid, st.xy[idx], st.heading[idx], st.length[idx], st.width[idx]
                    )
                vehicles.append(len(keep))
                area_cells.append(float(sum(st.length[i] * st.width[i] for i in keep)) / grid.resolution_m**2)
        info.append({"seed": rseed, "vehicles": vehicles, "footprint_cells": area_cells})
    return counts / float(rollouts), {"rollouts": info}


def _job_config(manifest: dict[str, Any], rec: dict[str, Any]) -> SessionConfig:
    """The session a dataset job ran (same network, routes and seed), so its states can be rebuilt."""
    scen_path = Path(manifest["scenarios"][rec["scenario"]]["path"])
    scen = load_scenarios(scen_path.parent, [rec["scenario"]])[0]
    # Datasets before chunking name no job: theirs was the unchunked one, from time 0.
    job_key = rec.get("job") or f"{rec['scenario']}__{rec['level']}__s{manifest['seed']}"
    return SessionConfig(
        scen.net_file,
        [scen.route_file(rec["level"])],
        seed=zlib.crc32(job_key.encode()) & 0x7FFFFFFF,
        begin=float(rec.get("begin_s", 0.0)),
        collision_action="warn",
        persons=True,
    )


def save_states(config: SessionConfig, times_s: list[float], state_files: list[Path]) -> None:
    """One run from the start, saving the state at each of the (sorted) times."""
    with SumoSession(config) as sess:
        for t, f in sorted(zip(times_s, state_files, strict=True)):
            while sess.time < t - 1e-6:
                sess.step()
            sess.save_state(f)


def _write(
    dataset: Path,
    rec: dict[str, Any],
    config: SessionConfig,
    rollouts: int,
    seed: int,
    steps: int,
    dt_s: float,
    grid: GridSpec | None,
) -> Path:
    folder = dataset / rec["id"]
    scene, gt, _mask = load_sample(folder, steps=steps, dt_s=dt_s, grid=grid)
    g = ego_grid(scene, grid or GridSpec())
    state = folder / "sim_state_t0.xml.gz"
    freq, info = monte_carlo_heatmaps(config, state, rec["focal_vehicle"], g, rollouts, seed, steps, dt_s)
    out = folder / "mc_heatmaps.npz"
    np.savez_compressed(
        out,
        heatmaps=freq,
        times_s=np.array([scene.t0 + k * dt_s for k in range(1, steps + 1)]),
        frame=np.array([g.origin_x, g.origin_y, g.yaw]),
        grid=np.array([g.resolution_m, g.rows, g.cols, g.x_min, g.y_min]),
        rollouts=rollouts,
        seeds=np.array([i["seed"] for i in info["rollouts"]]),
        recorded_future=gt,
    )
    return out


def monte_carlo_for_samples(
    dataset: Path,
    sample_ids: list[str],
    rollouts: int = 16,
    seed: int = 0,
    steps: int = 6,
    dt_s: float = 0.5,
    grid: GridSpec | None = None,
    progress: Callable[[Path], None] | None = None,
) -> list[Path]:
    """Write `mc_heatmaps.npz` (and the state at t0) beside each sample of a built dataset.

    Samples of the same job share one re-simulation that saves every state it needs; then each
    sample's rollouts run from its state.
    """
    manifest: dict[str, Any] = json.loads((dataset / "manifest.json").read_text())
    by_id = {s["id"]: s for s in manifest["samples"]}
    missing = [i for i in sample_ids if i not in by_id]
    if missing:
        raise KeyError(f"{dataset}: no sample {missing[0]!r} in manifest.json")
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for sid in sample_ids:
        rec = by_id[sid]
        groups.setdefault((rec["scenario"], rec["level"]), []).append(rec)
    outs: list[Path] = []
    for recs in groups.values():
        config = _job_config(manifest, recs[0])
        save_states(
            config, [float(r["t0_sim_s"]) for r in recs], [dataset / r["id"] / "sim_state_t0.xml.gz" for r in recs]
        )
        for rec in recs:
            out = _write(dataset, rec, config, rollouts, seed, steps, dt_s, grid)
            outs.append(out)
            if progress:
                progress(out)
    return outs


def monte_carlo_for_sample(
    dataset: Path,
    sample_id: str,
    rollouts: int = 16,
    seed: int = 0,
    steps: int = 6,
    dt_s: float = 0.5,
    grid: GridSpec | None = None,
) -> Path:
    """Write `mc_heatmaps.npz` (and the saved state) beside one sample of a built dataset."""
    return monte_carlo_for_samples(dataset, [sample_id], rollouts, seed, steps, dt_s, grid)[0]
