"""Payload forms: the serve bench's 32 x 64 request from its bytes to the arrays the engine reads, in every form.

JSON objects, JSON columns, JSON with base64 blocks, REST's binary form with raw blocks, gRPC objects,
gRPC packed columns and gRPC raw blocks: each is parsed and validated, and its tracks and candidates
are turned into the blocks `Engine.pora` reads (`Scene.track_block`, `PoraRequest.candidate_block`:
for the object and column forms this is the conversion the engine makes; for the block forms there is
nothing left to convert). The forms alternate call by call in one process, so a drift in the
machine's speed shows in all alike; each is timed as wall time and as this thread's CPU time (less
moved by other work on a shared machine). The reference is the JSON object form, the one the server
has always taken; the engine's work after the arrays is the same for every form (identical results:
tests/api/test_columns.py, tests/api/test_blocks.py), so it is left out.
"""

from __future__ import annotations

import argparse
import gc
import os
import time
from typing import Any

import numpy as np
import pydantic_core

from bench.common import machine, print_table, write_results


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seconds", type=float, default=20.0, help="measured seconds (after a warm-up)")
    p.add_argument("--seed", type=int, default=0)


def main(args: argparse.Namespace) -> int:
    from bench.serve_bench import _columnar, _request
    from service.contract import binary
    from service.contract.grpc_stubs import pora_pb2 as pb
    from service.contract.proto_convert import request_from_proto, to_proto
    from service.contract.schemas import PoraRequest, in_block_form

    body = _request(args.seed)
    objects = PoraRequest.model_validate(body)
    columns = PoraRequest.model_validate(_columnar(body))
    blocks = in_block_form(objects)
    raw_blocks, raw_headers = binary.raw_request(blocks)
    assert blocks.scene is not None and blocks.scene.tracks_block is not None and blocks.candidates_block is not None
    # Plain JSON with the blocks' values as base64 text (what `pora score FILE` reads).
    as_base64 = blocks.model_copy(
        update={
            "scene": blocks.scene.model_copy(update={"tracks_block": blocks.scene.tracks_block.as_base64()}),
            "candidates_block": blocks.candidates_block.as_base64(),
        }
    )
    header_length = raw_headers[binary.HEADER_LENGTH]
    wire = {
        "json objects": objects.model_dump_json(exclude_none=True).encode(),
        "json columns": columns.model_dump_json(exclude_none=True).encode(),
        "json blocks (base64)": as_base64.model_dump_json(exclude_none=True).encode(),
        "rest binary blocks": raw_blocks,
        "grpc objects": to_proto(objects, pb.PoraRequest).SerializeToString(),
        "grpc packed": to_proto(columns, pb.PoraRequest).SerializeToString(),
        "grpc blocks": to_proto(blocks, pb.PoraRequest).SerializeToString(),
    }

    def parse(form: str) -> PoraRequest:
        raw = wire[form]
        if form == "rest binary blocks":
            return binary.parse(PoraRequest, raw, header_length)
        if form.startswith("json"):
            return PoraRequest.model_validate_json(raw)
        return request_from_proto(pb.PoraRequest.FromString(raw), PoraRequest)

    # A floor, not a form: the JSON columns' text turned into Python objects (pydantic-core's own parser) with
    # no validation and no arrays. Any JSON form with the states as decimal numbers pays at least this.
    floor = "json columns: text to objects only"

    def to_arrays(form: str) -> tuple[np.ndarray, np.ndarray] | None:
        if form == floor:
            pydantic_core.from_json(wire["json columns"])
            return None
        req = parse(form)
        assert req.scene is not None
        return req.scene.track_block().states(), req.candidate_block().states()

    # Each form must reach the engine as the same arrays, to the bit.
    ref = to_arrays("json objects")
    assert ref is not None
    for form in wire:
        got = to_arrays(form)
        assert got is not None
        assert np.array_equal(got[0], ref[0], equal_nan=True), form
        assert np.array_equal(got[1], ref[1], equal_nan=True), form

    names = [*wire, floor]
    wall: dict[str, list[float]] = {f: [] for f in names}
    cpu: dict[str, list[float]] = {f: [] for f in names}
    load_before = os.getloadavg()
    for _ in range(5):
        for form in names:
            to_arrays(form)
    gc.collect()
    rng = np.random.default_rng(args.seed)
    stop_at = time.perf_counter() + args.seconds
    while time.perf_counter() < stop_at:
        for form in rng.permutation(names):
            name = str(form)
            t0, c0 = time.perf_counter(), time.thread_time()
            to_arrays(name)
            cpu[name].append((time.thread_time() - c0) * 1e3)
            wall[name].append((time.perf_counter() - t0) * 1e3)
    ref_wall, ref_cpu = float(np.median(wall["json objects"])), float(np.median(cpu["json objects"]))
    rows: list[dict[str, Any]] = []
    for form in names:
        w, c = np.asarray(wall[form]), np.asarray(cpu[form])
        rows.append(
            {
                "form": form,
                "p50_ms": float(np.median(w)),
                "p95_ms": float(np.percentile(w, 95)),
                "cpu_p50_ms": float(np.median(c)),
                "calls": len(w),
                "bytes": len(wire.get(form, wire["json columns"])),
                "ratio_to_json_objects_p50": float(np.median(w)) / ref_wall,
                "cpu_ratio_to_json_objects": float(np.median(c)) / ref_cpu,
            }
        )
    info = {**machine(), "load_average_1m_before_after": [round(load_before[0], 2), round(os.getloadavg()[0], 2)]}
    payload = {
        "benchmark": "forms",
        "what": "bytes -> validated request -> the track and candidate blocks the engine reads",
        "machine": info,
        "config": {"seconds": args.seconds, "seed": args.seed},
        "rows": rows,
    }
    path = write_results("forms", payload)
    print_table(
        rows,
        [
            "form",
            "p50_ms",
            "p95_ms",
            "cpu_p50_ms",
            "calls",
            "bytes",
            "ratio_to_json_objects_p50",
            "cpu_ratio_to_json_objects",
        ],
    )
    print(f"load average (1 min) before/after {info['load_average_1m_before_after']}; wrote {path}")
    return 0
