"""Risk core: PORA (1 and 64 candidates), TTC-2 (64 x 32), the kinematic predictor (32 participants).

Single-threaded torch, K = 6 heatmaps on a 192 x 192 grid at 0.5 m, the AV at 14 m/s. The loop
reference PORA from the tests is timed in the same run as the ratio's denominator; the
paper's figure (5.6 ms median for one trajectory, single-threaded CPU) is printed beside it.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bench.common import machine, print_table, time_call, write_results

PAPER_PORA_MS = 5.6
TARGETS_MS = {"pora_1": 0.2, "pora_64": 2.0, "ttc2_64x32": 10.0, "kinematic_32": 10.0}
# The targets were set on the 2-core Intel Xeon VM, where the loop reference took this long
# (13 Dec 2026, bench/results/intel-xeon-2c/risk.json). On any other machine a target is checked
# as a ratio to the reference measured in the same run: target / TARGET_REFERENCE_MS.
TARGET_MACHINE = "intel-xeon-2c"
TARGET_REFERENCE_MS = 57.9


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--repeats", type=int, default=100, help="timed calls per case (after 10 warm-up calls)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (the targets are single-threaded)")
    p.add_argument("--seed", type=int, default=0)


def _scene(rng: np.random.Generator, m: int = 32) -> dict:
    from tests.scenes import participant, scene  # the test builders make consistent tracks

    others = []
    for i in range(m):
        ang = rng.uniform(-math.pi, math.pi)
        dist = rng.uniform(8.0, 60.0)
        others.append(
            participant(
                f"p{i}",
                dist * math.cos(ang),
                dist * math.sin(ang),
                rng.uniform(-math.pi, math.pi),
                rng.uniform(0.0, 15.0),
                accel=rng.uniform(-1, 1),
                yaw_rate=rng.uniform(-0.1, 0.1),
            )
        )
    return scene(participant("av", 0.0, 0.0, 0.0, 14.0, length=4.8, width=1.9), *others)


def _candidates(n: int, speed: float = 14.0, horizon_s: float = 6.0) -> list[dict]:
    from tests.scenes import constant_candidate

    out = []
    for i in range(n):
        heading = -0.4 + 0.8 * (i % 8) / 7
        accel = -4.0 + 6.0 * (i // 8) / 7
        out.append(constant_candidate(f"c{i}", 0.0, 0.0, heading, speed, accel=accel, horizon_s=horizon_s))
    return out


def main(args: argparse.Namespace) -> int:
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # the tests' reference and scene builders
    from service.contract.schemas import Scene, SurrogatesRequest
    from service.engine import Engine
    from service.occupancy.grid import GridSpec
    from service.occupancy.kinematic import kinematic_heatmaps
    from service.occupancy.motion import propagate_ctra_each
    from service.occupancy.scene_arrays import scene_arrays
    from service.risk.pora import pora
    from service.risk.safety_box import BoxGeometry
    from service.risk.trajectory import CandidateStates, av_path_at, resolve_headings
    from service.risk.ttc2 import ttc2
    from tests.risk.reference_pora import reference_pora

    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(args.seed)
    sc = Scene.model_validate(_scene(rng))
    arr = scene_arrays(sc)
    grid = GridSpec()
    times = [0.5 * (k + 1) for k in range(6)]
    heat = kinematic_heatmaps(arr, grid, times)
    h_t = torch.as_tensor(heat)
    box = BoxGeometry(4.8, 1.9, 4.6, 1.9)
    rows = []

    def pora_inputs(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = np.asarray(times)
        heading = rng.uniform(-0.3, 0.3, n)[:, None] * np.ones(6)
        pos = np.stack([14.0 * t * np.cos(heading), 14.0 * t * np.sin(heading)], -1)
        vel = np.stack([14.0 * np.cos(heading), 14.0 * np.sin(heading)], -1)
        return pos, vel, resolve_headings(vel, np.zeros(n))

    results: dict[str, dict[str, float]] = {}
    for n in (1, 64):
        pos, vel, hd = pora_inputs(n)

        def run_pora(pos: np.ndarray = pos, vel: np.ndarray = vel, hd: np.ndarray = hd) -> object:
            return pora(h_t, grid, pos, vel, hd, box)

        results[f"pora_{n}"] = time_call(run_pora, args.repeats, 10)
        if n == 64:  # the device-generic batched torch form (what runs on CUDA), on this CPU for scale

            def run_torch(pos: np.ndarray = pos, vel: np.ndarray = vel, hd: np.ndarray = hd) -> object:
                return pora(h_t, grid, pos, vel, hd, box, backend="torch")

            results["pora_64_torch"] = time_call(run_torch, args.repeats, 10)
    pos, vel, _ = pora_inputs(1)
    ref = time_call(
        lambda: reference_pora(heat, (0, 0, 0), grid.x_min, grid.y_min, 0.5, pos, vel, 0.0, (4.8, 1.9), (4.6, 1.9)),
        repeats=3,
        warmup=1,
    )
    results["pora_1_reference"] = ref

    # TTC-2: 64 candidates against 32 participants over 5 s (coarse 50 ms clock, refined to 1 ms).
    cands = _candidates(64)
    tau = np.linspace(0.0, 5.0, 101)
    c_times = [np.array([s["t_s"] for s in c["states"]]) for c in cands]
    c_states = [np.array([[s["x"], s["y"], s["vx"], s["vy"], np.nan] for s in c["states"]]) for c in cands]
    start = np.array([0.0, 0.0, 14.0, 0.0])
    cands_padded = CandidateStates.from_rows(c_times, c_states)

    def run_ttc2() -> np.ndarray:
        path = av_path_at(arr.t0, start, cands_padded, arr.t0 + tau, 0.0)
        prop = propagate_ctra_each(arr.others, arr.other_last_seen[:, None] + tau[None, :])
        return ttc2(
            tau,
            path.position,
            path.heading,
            (4.8, 1.9),
            np.stack([prop.x, prop.y], -1),
            prop.heading,
            arr.other_lengths,
            arr.other_widths,
        )

    results["ttc2_64x32"] = time_call(run_ttc2, args.repeats, 5)
    results["kinematic_32"] = time_call(lambda: kinematic_heatmaps(scene_arrays(sc), grid, times), args.repeats, 5)
    engine = Engine()
    req = SurrogatesRequest.model_validate({"scene": sc.model_dump(), "candidates": cands, "metrics": ["ttc1"]})
    results["ttc1_64x32_engine"] = time_call(lambda: engine.surrogates(req), max(args.repeats // 5, 5), 2)

    facts = machine()
    ref_ms = results["pora_1_reference"]["median_ms"]
    # The targets in this machine's time: scaled by how fast the reference ran here.
    scale = 1.0 if facts["machine_key"] == TARGET_MACHINE else ref_ms / TARGET_REFERENCE_MS
    for name, st in results.items():
        target = TARGETS_MS.get(name)
        scaled = None if target is None else target * scale
        row = {
            "case": name,
            **{k: st[k] for k in ("median_ms", "p95_ms")},
            "target_ms": target,
            "target_here_ms": scaled,
            "meets": None if scaled is None else st["median_ms"] <= scaled,
        }
        if scaled is not None:
            st["target_here_ms"] = scaled
        if name.startswith("pora_1") and name != "pora_1_reference":
            row["vs_reference"] = results["pora_1_reference"]["median_ms"] / st["median_ms"]
            row["vs_paper"] = PAPER_PORA_MS / st["median_ms"]
        rows.append(row)
    payload: dict[str, Any] = {
        "benchmark": "risk",
        "machine": facts,
        "results": results,
        "targets_ms": TARGETS_MS,
        "targets_set_on": {"machine": TARGET_MACHINE, "reference_ms": TARGET_REFERENCE_MS},
        "target_scale_here": scale,
        "paper_pora_1_ms": PAPER_PORA_MS,
        "notes": "pora_1_reference: the loop reference implementation from tests/risk/reference_pora.py; "
        "ratios are speed-ups (reference or paper time / this time); off the target machine, a target "
        "is scaled by this run's reference / the target machine's reference.",
    }
    path = write_results("risk", payload)
    print_table(
        rows, ["case", "median_ms", "p95_ms", "target_ms", "target_here_ms", "meets", "vs_reference", "vs_paper"]
    )
    if scale != 1.0:
        print(
            f"targets set on {TARGET_MACHINE} (reference {TARGET_REFERENCE_MS} ms); here the reference took "
            f"{ref_ms:.1f} ms, so each target is checked at x{scale:.2f}"
        )
    print(
        f"machine: {payload['machine']['cpu']}, {payload['machine']['cores']} cores, "
        f"torch threads {payload['machine']['torch_threads']}; results: {path}"
    )
    return 0
