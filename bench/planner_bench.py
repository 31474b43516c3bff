"""Sampling planner: decision time (p50, p99) and missed 100 ms cycles per metric, server in the loop.

Starts its own `pora serve` on free loopback ports (the model given by --model) and one
scenario in a temporary folder, then drives one wall-timed planner episode per metric at 10 Hz
(`pora plan run --timing wall`): every decision builds the lattice (61 candidates on a
two-lane road), sends it (PORA over StreamScores with latest_only, the others over
ScoreSurrogates) and waits at most one cycle. A decision's time runs from the lattice's first
state to the choice (or the deadline, so a wall-timed p50 at the budget means most cycles
missed); each metric also runs the same episode in lockstep (SUMO waits for every answer), whose
decision times are the uncensored ones. The reference measured in the same run is the request
built the straightforward way (generated message objects, one per state) against the wire bytes
the planner writes, and the 100 ms budget itself.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import machine, print_table, start_server, time_call, write_results

BUDGET_MS = 100.0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", default="production", help="what the server loads (production, NAME/VERSION, kinematic)")
    p.add_argument("--scenario", default="gen-signalised-4way")
    p.add_argument("--level", default="congested")
    p.add_argument(
        "--seconds", type=float, default=10.0, help="simulated s per metric and timing (10 decisions a second)"
    )
    p.add_argument("--seed", type=int, default=1)


def _request_build(lat: Any) -> dict[str, float]:
    """Candidates as generated message objects (the obvious way: packed columns per candidate) against the
    planner's `wire` bytes (one block)."""
    from service.contract.grpc_stubs import pora_pb2 as pb
    from sim_client.planner import wire
    from sim_client.planner.transport import candidates_pb

    def obvious() -> bytes:
        return bytes(pb.PoraRequest(candidates=candidates_pb(lat.ids, lat.states)).SerializeToString())

    def fast() -> bytes:
        return wire.candidates_block_field(12, lat.ids, lat.states)

    # The same candidates: the block's ids, and its values are the packed columns' states, row by row.
    block = pb.PoraRequest.FromString(fast()).candidates_block
    cands = pb.PoraRequest.FromString(obvious()).candidates
    assert list(block.ids) == [c.id for c in cands]
    cols = ("t_s", "x", "y", "vx", "vy", "heading")
    rows = np.stack([np.column_stack([list(getattr(c.states_columns, n)) for n in cols]) for c in cands])
    assert np.array_equal(np.frombuffer(block.raw_data, "<f8").reshape(rows.shape), rows)
    return {"obvious_ms": time_call(obvious, 20, 3)["median_ms"], "wire_ms": time_call(fast, 20, 3)["median_ms"]}


def main(args: argparse.Namespace) -> int:
    from sim_client.planner.lattice import FrenetState, LatticeConfig, build_lattice, reference_line
    from sim_client.planner.loop import PlannerConfig, as_driver, run_episode
    from sim_client.scenarios import build_catalogue

    proc, _, grpc_port = start_server(args.model)
    started = machine()
    rows: list[dict[str, Any]] = []
    results: dict[str, Any] = {}
    try:
        with tempfile.TemporaryDirectory() as tmp:
            scen = build_catalogue(Path(tmp), seed=7, only=[args.scenario], duration_s=600.0)[0].path
            for metric in ("pora", "ttc1", "ttc2", "density"):
                cfg = PlannerConfig(
                    scen,
                    level=args.level,
                    driver=as_driver(metric),
                    grpc_target=f"127.0.0.1:{grpc_port}",
                    seed=args.seed,
                    warmup_s=30.0,
                    max_episode_s=args.seconds,
                    timing="wall",
                    ssm=False,
                )
                r = run_episode(cfg).result
                lock = run_episode(dataclasses.replace(cfg, timing="lockstep")).result
                share = r.decision_misses / max(r.decisions - 1, 1)  # the first decision is untimed
                results[metric] = {
                    "decisions": r.decisions,
                    "wall_decision_ms_p50": r.decision_ms_p50,
                    "wall_decision_ms_p99": r.decision_ms_p99,
                    "misses": r.decision_misses,
                    "miss_share": share,
                    "lockstep_decision_ms_p50": lock.decision_ms_p50,
                    "lockstep_decision_ms_p99": lock.decision_ms_p99,
                    "lockstep_overruns": lock.decision_overruns,
                    "p99_over_budget": lock.decision_ms_p99 / BUDGET_MS,
                    "load_avg_1_at_end": os.getloadavg()[0],
                }
                rows.append(
                    {
                        "metric": metric,
                        "decisions": r.decisions,
                        "p50_ms": lock.decision_ms_p50,
                        "p99_ms": lock.decision_ms_p99,
                        "wall_misses": r.decision_misses,
                        "miss_share": share,
                        "p99/budget": lock.decision_ms_p99 / BUDGET_MS,
                        "meets": lock.decision_ms_p99 <= BUDGET_MS,
                    }
                )
        road = reference_line(np.array([[0.0, 0.0], [300.0, 0.0]]), np.array([[1.6, 4.8], [1.6, 4.8]]))
        lat = build_lattice(LatticeConfig(), road, FrenetState(10.0, 10.0, 0.0, 0.0, 0.0, 0.0), 0.0, 13.89)
        build = _request_build(lat)
        build["lattice_ms"] = time_call(
            lambda: build_lattice(LatticeConfig(), road, FrenetState(10.0, 10.0, 0.0, 0.0, 0.0, 0.0), 0.0, 13.89), 20, 3
        )["median_ms"]
        build["candidates"] = len(lat)
        results["request_build"] = build
    finally:
        proc.kill()
    payload = {
        "benchmark": "planner",
        "machine": started,
        "load_avg_1_5_15_at_end": list(os.getloadavg()),
        "model": args.model,
        "scenario": args.scenario,
        "level": args.level,
        "budget_ms": BUDGET_MS,
        "results": results,
    }
    path = write_results("planner", payload)
    print("decision time (lockstep, uncensored) and the misses of the same episode under wall timing:")
    cols = ["metric", "decisions", "p50_ms", "p99_ms", "wall_misses", "miss_share", "p99/budget", "meets"]
    print_table(rows, cols)
    b = results["request_build"]
    print(
        f"\n{b['candidates']} candidates: lattice {b['lattice_ms']:.2f} ms; request candidates as message objects "
        f"{b['obvious_ms']:.2f} ms vs wire bytes {b['wire_ms']:.2f} ms ({b['obvious_ms'] / b['wire_ms']:.0f}x)"
    )
    print(f"load average at the start {started['load_avg_1_5_15']}, at the end {payload['load_avg_1_5_15_at_end']}")
    print(f"wrote {path}")
    return 0
