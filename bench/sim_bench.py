"""Simulation platform: SUMO steps/s per scenario and level, dataset samples/s with 1 and 2 workers.

Measures, on this machine:

* simulation steps per second (libsumo, 0.1 s steps, all vehicle states read each step) per
  scenario and demand level: per-chunk rates of 100 steps after a warm-up that fills the
  network; median and p95 over the chunks;
* dataset samples per second on the generated signalised intersection with 1 and 2 worker
  processes (median and p95 over repeats), per core, against the straightforward reference
  (one simulation per sample: start, simulate to the end of the window, cut one sample);
* samples per second over the whole catalogue (every scenario and level) with the given
  workers, and the time a default dataset (20,000 samples) would take at that rate.

Results go to bench/results/sim.json.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["add_arguments", "main", "run"]

INTERSECTION = "gen-signalised-4way"


def _p95(xs: list[float]) -> float:
    return float(np.percentile(np.asarray(xs), 95)) if xs else float("nan")


def _p05(xs: list[float]) -> float:
    return float(np.percentile(np.asarray(xs), 5)) if xs else float("nan")


def sim_machine() -> dict[str, Any]:
    """The shared machine facts (bench.common.machine) plus what the simulation benchmark adds."""
    import sumolib

    from bench.common import machine

    try:
        affinity = len(os.sched_getaffinity(0))
    except AttributeError:
        affinity = os.cpu_count() or 1
    return {**machine(), "cores_usable": affinity, "sumo": getattr(sumolib, "__version__", "1.28.0")}


def sim_steps(scenarios: list[Any], levels: tuple[str, ...], warmup_steps: int, steps: int) -> list[dict[str, Any]]:
    from tqdm import tqdm

    from sim_client.runner import SessionConfig, SumoSession

    rows = []
    for sc in tqdm(scenarios, desc="sim steps/s", unit="scenario", dynamic_ncols=True):
        for lv in levels:
            cfg = SessionConfig(sc.net_file, [sc.route_file(lv)], seed=1)
            rates: list[float] = []
            vehicles: list[int] = []
            with SumoSession(cfg) as sess:
                for _ in range(warmup_steps):
                    sess.step()
                for _chunk in range(max(1, steps // 100)):
                    t = time.perf_counter()
                    for _ in range(100):
                        st = sess.step()
                    rates.append(100 / (time.perf_counter() - t))
                    vehicles.append(len(st.ids))
            rows.append(
                {
                    "scenario": sc.name,
                    "level": lv,
                    "steps_per_s_median": statistics.median(rates),
                    "steps_per_s_p95_slow": _p05(rates),
                    "vehicles_median": statistics.median(vehicles),
                    "realtime_factor": statistics.median(rates) * 0.1,
                }
            )
    return rows


def _dataset_rate(scenarios: list[Any], samples: int, workers: int, levels: tuple[str, ...]) -> float:
    from sim_client.dataset import DatasetConfig, build_dataset

    out = Path(tempfile.mkdtemp(prefix="pora-bench-ds-"))
    try:
        t = time.perf_counter()
        m = build_dataset(
            scenarios, out, DatasetConfig(samples=samples, levels=levels, workers=workers), progress_bar=False
        )
        return float(m["samples_total"]) / (time.perf_counter() - t)
    finally:
        shutil.rmtree(out, ignore_errors=True)


def _reference_rate(scenario: Any, samples: int, level: str = "free") -> float:
    """One simulation per sample: the straightforward way, for the ratio."""
    from sim_client.dataset import SampleCutter
    from sim_client.runner import SessionConfig, SumoSession
    from sim_client.sumo_map import NetMap
    from sim_client.windows import WindowBuffer

    out = Path(tempfile.mkdtemp(prefix="pora-bench-ref-"))
    netmap = NetMap(scenario.net_file)
    try:
        t = time.perf_counter()
        made = 0
        for i in range(samples):
            end = 60.0 + 11.0 + i  # a different window each time
            cutter = SampleCutter(
                out,
                scenario.net_file,
                scenario.name,
                level,
                i,
                np.random.default_rng(i),
                1,
                1,
                0,
                0.0,
                100.0,
                netmap=netmap,
            )
            buf = WindowBuffer()
            with SumoSession(SessionConfig(scenario.net_file, [scenario.route_file(level)], seed=i)) as sess:
                while sess.time < end - 1e-6:
                    st = sess.step()
                    buf.push(st.ids, st.xy, st.heading, st.speed, st.lane, st.lane_pos, st.length, st.width, st.types)
                made += len(cutter.cut(buf, st.time_s, limit=1))
        return made / (time.perf_counter() - t)
    finally:
        shutil.rmtree(out, ignore_errors=True)


def run(args: argparse.Namespace) -> dict[str, Any]:
    from sim_client.scenarios import build_catalogue, load_scenarios

    levels = ("low", "free", "congested")
    tmp: Path | None = None
    if args.scenarios:
        scenarios = load_scenarios(Path(args.scenarios))
    else:
        tmp = Path(tempfile.mkdtemp(prefix="pora-bench-cat-"))
        scenarios = build_catalogue(tmp, seed=0)
    try:
        inter = next((s for s in scenarios if s.name == INTERSECTION), None)
        if inter is None:
            raise ValueError(f"the catalogue has no {INTERSECTION}")
        result: dict[str, Any] = {
            "benchmark": "sim",
            "machine": sim_machine(),
            "params": {k: v for k, v in vars(args).items() if k != "func"},
        }
        result["sim_steps"] = sim_steps(scenarios, levels, args.warmup_steps, args.steps)
        ds: dict[str, Any] = {"scenario": INTERSECTION, "levels": list(levels), "samples": args.samples}
        _dataset_rate([inter], max(30, args.samples // 5), 1, levels)  # warm-up (imports, caches)
        for workers in (1, 2):
            rates = [_dataset_rate([inter], args.samples, workers, levels) for _ in range(args.repeats)]
            ds[f"workers_{workers}"] = {
                "samples_per_s_median": statistics.median(rates),
                "samples_per_s_p95_slow": _p05(rates),
                "per_core_median": statistics.median(rates) / workers,
                "runs": rates,
            }
        ref = _reference_rate(inter, args.reference_samples)
        ds["reference_one_sim_per_sample_samples_per_s"] = ref
        ds["speedup_vs_reference_1_worker"] = ds["workers_1"]["samples_per_s_median"] / ref if ref else None
        result["dataset_intersection"] = ds
        if args.catalogue_samples:
            rate = _dataset_rate(scenarios, args.catalogue_samples, args.workers, levels)
            result["dataset_catalogue"] = {
                "scenarios": len(scenarios),
                "levels": list(levels),
                "samples": args.catalogue_samples,
                "workers": args.workers,
                "samples_per_s": rate,
                "estimated_minutes_for_20000": 20000 / rate / 60.0 if rate else None,
            }
        result["loadavg_at_end"] = list(os.getloadavg())
        return result
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)


def print_table(r: dict[str, Any]) -> None:
    m = r["machine"]
    print(f"machine: {m['cpu']}, {m['cores']} cores ({m['cores_usable']} usable), load {m['load_avg_1_5_15']}")
    print(f"{'scenario':34} {'level':10} {'steps/s med':>12} {'p95 (slow)':>11} {'vehicles':>9} {'x realtime':>10}")
    for row in r["sim_steps"]:
        print(
            f"{row['scenario']:34} {row['level']:10} {row['steps_per_s_median']:12.0f} "
            f"{row['steps_per_s_p95_slow']:11.0f} {row['vehicles_median']:9.0f} {row['realtime_factor']:10.1f}"
        )
    ds = r["dataset_intersection"]
    print(f"\ndataset on {ds['scenario']} ({ds['samples']} samples, all levels):")
    for w in (1, 2):
        d = ds[f"workers_{w}"]
        print(
            f"  {w} worker(s): {d['samples_per_s_median']:8.1f} samples/s median "
            f"(p95 slow {d['samples_per_s_p95_slow']:.1f}), {d['per_core_median']:.1f} per core"
        )
    print(
        f"  reference, one simulation per sample: {ds['reference_one_sim_per_sample_samples_per_s']:.1f} samples/s"
        f" -> speed-up {ds['speedup_vs_reference_1_worker']:.1f}x"
    )
    if "dataset_catalogue" in r:
        c = r["dataset_catalogue"]
        print(
            f"\ncatalogue ({c['scenarios']} scenarios x 3 levels, {c['workers']} workers): "
            f"{c['samples_per_s']:.1f} samples/s -> 20,000 samples in {c['estimated_minutes_for_20000']:.1f} min"
        )


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenarios", help="a catalogue folder (default: build the default catalogue in a temp dir)")
    p.add_argument("--warmup-steps", type=int, default=1200, help="steps before timing each simulation")
    p.add_argument("--steps", type=int, default=600, help="timed steps per scenario and level")
    p.add_argument("--samples", type=int, default=600, help="samples per dataset timing run")
    p.add_argument("--repeats", type=int, default=3, help="dataset timing repeats")
    p.add_argument("--reference-samples", type=int, default=5, help="samples for the one-sim-per-sample reference")
    p.add_argument("--catalogue-samples", type=int, default=1500, help="samples over the whole catalogue (0: skip)")
    p.add_argument("--workers", type=int, default=2, help="workers for the catalogue run")
    p.add_argument("--out", default=None, help="results JSON (default bench/results/<machine>/sim.json)")


def main(args: argparse.Namespace) -> int:
    from bench.common import write_results

    r = run(args)
    if args.out is None:
        out = write_results("sim", r)
    else:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(r, indent=2) + "\n")
    print_table(r)
    print(f"\nwritten {out}")
    return 0
