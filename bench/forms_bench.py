"""Payload forms: the serve bench's 32 x 64 request parsed as JSON objects, JSON columns, gRPC objects, gRPC packed.

What each form costs to turn from bytes into the validated body the engine scores, alternating
the four call by call in one process (so a drift in the machine's speed shows in all alike), and
the wire size. The reference is the JSON object form, the one the server has always taken; the
engine's work is the same for all four (the forms give identical results: tests/api/test_columns.py),
so it is left out.
"""

from __future__ import annotations

import argparse
import gc
import os
import time
from typing import Any

import numpy as np

from bench.common import machine, print_table, write_results


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seconds", type=float, default=20.0, help="measured seconds (after a warm-up)")
    p.add_argument("--seed", type=int, default=0)


def main(args: argparse.Namespace) -> int:
    from bench.serve_bench import _columnar, _request
    from service.contract.grpc_stubs import pora_pb2 as pb
    from service.contract.proto_convert import request_from_proto, to_proto
    from service.contract.schemas import PoraRequest

    body = _request(args.seed)
    objects = PoraRequest.model_validate(body)
    columns = PoraRequest.model_validate(_columnar(body))
    wire = {
        "json objects": objects.model_dump_json(exclude_none=True).encode(),
        "json columns": columns.model_dump_json(exclude_none=True).encode(),
        "grpc objects": to_proto(objects, pb.PoraRequest).SerializeToString(),
        "grpc packed": to_proto(columns, pb.PoraRequest).SerializeToString(),
    }

    def parse(form: str) -> PoraRequest:
        raw = wire[form]
        if form.startswith("json"):
            return PoraRequest.model_validate_json(raw)
        return request_from_proto(pb.PoraRequest.FromString(raw), PoraRequest)

    # Each form must parse to the same request: compare what the engine reads (the states as arrays).
    from service.engine import _candidate_arrays
    from service.occupancy.scene_arrays import scene_tracks

    ref = parse("json objects")
    for form in wire:
        got = parse(form)
        assert got.scene is not None and ref.scene is not None
        ta, tb = scene_tracks(got.scene), scene_tracks(ref.scene)
        assert np.array_equal(ta.x, tb.x, equal_nan=True) and np.array_equal(ta.heading, tb.heading, equal_nan=True)
        ca, cb = _candidate_arrays(got)[0], _candidate_arrays(ref)[0]
        assert np.array_equal(ca.states, cb.states, equal_nan=True), form

    samples: dict[str, list[float]] = {f: [] for f in wire}
    load_before = os.getloadavg()
    for _ in range(5):
        for form in wire:
            parse(form)
    gc.collect()
    rng = np.random.default_rng(args.seed)
    stop_at = time.perf_counter() + args.seconds
    while time.perf_counter() < stop_at:
        for form in rng.permutation(list(wire)):
            t0 = time.perf_counter()
            parse(str(form))
            samples[str(form)].append((time.perf_counter() - t0) * 1e3)
    ref_p50 = float(np.median(samples["json objects"]))
    rows: list[dict[str, Any]] = []
    for form, xs in samples.items():
        a = np.asarray(xs)
        rows.append(
            {
                "form": form,
                "p50_ms": float(np.median(a)),
                "p95_ms": float(np.percentile(a, 95)),
                "calls": len(xs),
                "bytes": len(wire[form]),
                "ratio_to_json_objects_p50": float(np.median(a)) / ref_p50,
            }
        )
    info = {**machine(), "load_average_1m_before_after": [round(load_before[0], 2), round(os.getloadavg()[0], 2)]}
    payload = {"benchmark": "forms", "machine": info, "config": {"seconds": args.seconds}, "rows": rows}
    path = write_results("forms", payload)
    print_table(rows, ["form", "p50_ms", "p95_ms", "calls", "bytes", "ratio_to_json_objects_p50"])
    print(f"load average (1 min) before/after {info['load_average_1m_before_after']}; wrote {path}")
    return 0
