"""Server: layouts (processes x threads) compared, closed-loop REST and gRPC load at 1/8/32, overload, a stream, memory.

First, unless `--layouts` is given empty, each layout P x T (default 1x1, 1x2, 2x1) is started in turn
for `--layout-rounds` rounds and measured for the CPU of the server's process tree per request at one
client against the in-process single-thread call, throughput at `--layout-clients` over one client,
the requests each process answered, and RSS and PSS summed over the processes. Then the levels below
run on one server of the default layout (or `--processes` / `--threads`).

The server is `pora serve` in its own process (so its RSS is its own); the load comes from
this process on loopback. The request is a scene of 32 participants with 64 candidates
(K = 6 on the default 192 x 192 grid). The reference is the same `Engine.pora` call made
in-process on the already parsed request, so `overhead_ms` (REST or gRPC p50 at concurrency
1 minus the in-process p50) is everything the transport adds: the client, the wire, parsing
and validating the body, queueing and rendering the answer. Two more references do the
conversions too, from the JSON bytes to the JSON answer (what `pora score` and the REST
route do) and from the proto bytes to the proto answer (what the gRPC route does), so the
overhead can also be told apart from the cost of converting the body.

Concurrency 1 is measured twice. Paired: one call of each case per round, in a shuffled order,
so the reference and the transports see the same machine (its speed drifts by tens of percent
within a minute here when others work on it); the overheads come from these rows. Alone: a
closed loop of one blocking client with nothing else running, as a planner calls; the latency
a client sees (the learned-model issue's /pora target) and the c=1 throughput that the c=32
ratio divides by come from these. The client and the server share this machine's cores: at
high concurrency the client's own CPU is part of what is measured, so the figures are a lower
bound on what the server alone would do.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import CpuClock, machine, print_table, process_tree, tree_cpu_s, tree_memory_mib, write_results

READY = re.compile(r"ready: REST on (http://\S+), gRPC on (\S+) ")
TARGETS = {
    "overhead_p50_ms": 2.0,
    "throughput_c32_over_c1": 2.0,
    "rss_mib": 1024.0,
    "rest_c1_alone_p50_ms": 25.0,
    # Issue 19 item 1, paired over in-process: REST without per-state objects, gRPC packed (columns or block).
    "rest_columnar_overhead_p50_ms": 1.5,
    "grpc_packed_overhead_p50_ms": 1.0,
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seconds", type=float, default=4.0, help="measured seconds per load level (after 0.5 s warm-up)")
    p.add_argument("--concurrency", type=int, nargs="+", default=[1, 8, 32], help="closed-loop clients per level")
    p.add_argument(
        "--overload",
        type=float,
        default=4.0,
        help="the overload level's offered load, open loop, in multiples of the capacity measured on the same "
        "server just before (0 to skip; bench/overload.py)",
    )
    p.add_argument("--refusal-backoff-ms", type=float, default=100.0, help="a refused client's pause before retrying")
    p.add_argument("--threads", type=int, default=None, help="server torch threads per process (default: the server's)")
    p.add_argument("--processes", type=int, default=None, help="server processes (default: the server's)")
    p.add_argument("--workers", type=int, default=1, help="server inference threads")
    p.add_argument(
        "--layouts",
        nargs="*",
        default=["1x1", "1x2", "2x1"],
        metavar="PxT",
        help="server layouts (P processes x T torch threads) compared for CPU per request, throughput at "
        "--layout-clients over one client, and memory (none: skip)",
    )
    p.add_argument("--layout-rounds", type=int, default=3, help="rounds over the layouts (each starts each server)")
    p.add_argument("--layout-clients", type=int, default=32)
    p.add_argument("--only-layouts", action="store_true", help="run the layout comparison only")
    p.add_argument("--max-batch", type=int, default=8)
    p.add_argument("--max-wait-ms", type=float, default=2.0)
    p.add_argument("--queue-size", type=int, default=32)
    p.add_argument(
        "--queue-wait-factor", type=float, default=None, help="as pora serve (default: the server's, 0.5; 0: off)"
    )
    p.add_argument("--model", default="production", help="as pora serve --model")
    p.add_argument("--stream-seconds", type=float, default=10.0, help="length of the 20 Hz planner stream")
    p.add_argument("--stream-hz", type=float, default=20.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--paired-cases",
        nargs="+",
        default=None,
        metavar="CASE",
        help="run only these cases in the paired c=1 rounds, beside 'in-process' (more rounds in the same time on "
        "a loaded machine; e.g. rest-block grpc-block 'in-process (block)'); default: every case",
    )


# ----------------------------------------------------------------------------- the work


def _request(seed: int) -> dict[str, Any]:
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from bench.risk_bench import _scene
    from tests.scenes import constant_candidate

    scene = _scene(np.random.default_rng(seed), m=31)  # the AV and 31 others: 32 participants
    cands = []
    for i in range(64):
        heading = -0.3 + 0.6 * (i % 8) / 7
        accel = -3.0 + 4.0 * (i // 8) / 7
        cands.append(constant_candidate(f"c{i}", 0.0, 0.0, heading, 14.0, accel=accel, horizon_s=3.5))
    return {"request_id": "bench", "scene": scene, "candidates": cands}


def _columnar(body: dict[str, Any]) -> dict[str, Any]:
    """The same request with every track and candidate as columns (SPEC section 4): the same numbers."""
    out = dict(body)

    def columns(states: list[dict[str, Any]], names: tuple[str, ...]) -> dict[str, list[Any]]:
        cols = {n: [st.get(n) for st in states] for n in names}
        return {n: v for n, v in cols.items() if any(x is not None for x in v)}

    parts = body["scene"]["participants"]
    track = ("t_s", "x", "y", "heading", "vx", "vy")
    out["scene"] = {**body["scene"], "participants": [{**p, "track": columns(p["track"], track)} for p in parts]}
    cand = ("t_s", "x", "y", "vx", "vy", "heading")
    out["candidates"] = [{**c, "states": columns(c["states"], cand)} for c in body["candidates"]]
    return out


def _on_heatmaps(engine: Any, req: Any) -> Any:
    """`req`'s candidates on the heatmaps the engine predicts for its scene, given instead of the scene."""
    from service.contract.schemas import HeatmapsRequest, PoraRequest

    hm = engine.heatmaps(HeatmapsRequest(scene=req.scene))
    body = req.model_dump(exclude={"scene"}, exclude_none=True)
    ego = req.scene.ego
    others = req.scene.others
    body["heatmaps"] = hm.model_dump(mode="json", exclude={"request_id", "model"}, exclude_none=True)
    body["av"] = {"length_m": ego.footprint[0], "width_m": ego.footprint[1]}
    body["participants"] = {
        "max_length_m": max(p.footprint[0] for p in others),
        "min_width_m": min(p.footprint[1] for p in others),
    }
    return PoraRequest.model_validate(body)


def _stats(samples_ms: list[float], elapsed_s: float, codes: dict[str, int]) -> dict[str, Any]:
    a = np.asarray(samples_ms) if samples_ms else np.asarray([np.nan])
    ok = codes.get("200", 0) + codes.get("OK", 0)
    return {
        "p50_ms": float(np.percentile(a, 50)),
        "p95_ms": float(np.percentile(a, 95)),
        "p99_ms": float(np.percentile(a, 99)),
        "throughput_rps": ok / elapsed_s if elapsed_s > 0 else 0.0,
        "requests": int(sum(codes.values())),
        "codes": codes,
    }


# ----------------------------------------------------------------------------- the server process


class _Server:
    def __init__(
        self,
        args: argparse.Namespace,
        processes: int | None = None,
        threads: int | None = None,
        queue_wait_factor: float | None = None,
    ):
        cmd = [sys.executable, "-m", "service.cli.main", "serve", "--http-port", "0", "--grpc-port", "0"]
        cmd += ["--model", args.model, "--max-batch", str(args.max_batch), "--max-wait-ms", str(args.max_wait_ms)]
        cmd += ["--queue-size", str(args.queue_size), "--workers", str(args.workers), "--log-level", "info"]
        factor = args.queue_wait_factor if queue_wait_factor is None else queue_wait_factor
        if factor is not None:
            cmd += ["--queue-wait-factor", str(factor)]
        threads = threads or args.threads
        processes = processes or args.processes
        if threads:
            cmd += ["--threads", str(threads)]
        if processes:
            cmd += ["--processes", str(processes)]
        self.proc = subprocess.Popen(
            cmd, stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"}
        )
        self.log: list[str] = []
        ready = threading.Event()
        self.url = self.target = ""

        def drain() -> None:
            assert self.proc.stderr is not None
            for line in self.proc.stderr:
                self.log.append(line)
                m = READY.search(line)
                if m:
                    self.url, self.target = m.group(1), m.group(2).rstrip(",")
                    ready.set()
            ready.set()

        threading.Thread(target=drain, daemon=True).start()
        if not ready.wait(300) or not self.url:
            self.proc.kill()
            raise RuntimeError("pora serve did not get ready:\n" + "".join(self.log[-20:]))

    def rss_mib(self) -> dict[str, float]:
        """RSS, PSS and peak RSS summed over the server's processes (PSS: shared pages divided among them)."""
        return tree_memory_mib(self.proc.pid)

    def torch_threads(self) -> int | None:
        for line in self.log:
            m = re.search(r"torch threads (\d+)", line)
            if m:
                return int(m.group(1))
        return None

    def layout(self) -> str:
        """The server's own start-up line: 'threads x processes chosen: T x P (why)'."""
        return next((line.split(": ", 1)[1].strip() for line in self.log if "threads x processes chosen" in line), "")

    def stop(self) -> int:
        self.proc.terminate()
        return self.proc.wait(60)


def _server_buckets(url: str) -> dict[tuple[str, str], list[tuple[float, float]]]:
    """The server's own latency histogram for answered /pora and ScorePora calls: (le, cumulative count)."""
    import httpx
    from prometheus_client.parser import text_string_to_metric_families

    wanted = {("rest", "/pora", "200"), ("grpc", "ScorePora", "OK")}
    out: dict[tuple[str, str], list[tuple[float, float]]] = {}
    for fam in text_string_to_metric_families(httpx.get(f"{url}/metrics", timeout=30).text):
        if fam.name != "pora_request_latency_ms":
            continue
        for sample in fam.samples:
            lab = sample.labels
            if sample.name.endswith("_bucket") and (lab["transport"], lab["route"], lab["status"]) in wanted:
                out.setdefault((lab["transport"], lab["route"]), []).append((float(lab["le"]), sample.value))
    return {k: sorted(v) for k, v in out.items()}


def _server_quantiles(before: list[tuple[float, float]], after: list[tuple[float, float]]) -> dict[str, float]:
    """Upper bucket bounds of the server-side p50/p99 over one level (the histogram's delta)."""
    base = dict(before)
    delta = [(le, n - base.get(le, 0.0)) for le, n in after]
    total = delta[-1][1] if delta else 0.0
    out = {}
    for q in (0.5, 0.99):
        le = next((b for b, n in delta if total and n >= q * total), float("nan"))
        out[f"server_p{round(q * 100)}_ms_le"] = le
    return out


# ----------------------------------------------------------------------------- load


REFUSED = ("429", "RESOURCE_EXHAUSTED")
FORMS = ("rest", "grpc", "rest-columnar", "grpc-packed", "rest-block", "grpc-block")  # the layout comparison's forms
# The paired c=1 summaries: (case, its reference, the conversion reference, a second reference or None).
PAIRED_FORMS: list[tuple[str, str, str | None, str | None]] = [
    ("rest", "in-process", "in-process+json", None),
    ("grpc", "in-process", "in-process+proto", None),
    ("rest-columnar", "in-process", "in-process+json-columnar", None),
    ("grpc-packed", "in-process", "in-process+proto-packed", None),
    ("rest-block", "in-process", "in-process+binary-block", "in-process (block)"),
    ("grpc-block", "in-process", "in-process+proto-block", "in-process (block)"),
    ("rest-block (httpx)", "in-process", None, "in-process (block)"),
    ("rest heatmaps base64", "in-process (heatmaps given)", None, None),
    ("rest heatmaps binary", "in-process (heatmaps given)", None, None),
    ("grpc heatmaps packed floats", "in-process (heatmaps given)", None, None),
    ("grpc heatmaps raw bytes", "in-process (heatmaps given)", None, None),
]


async def _closed_loop(call: Any, concurrency: int, seconds: float, backoff_s: float = 0.0) -> dict[str, Any]:
    """`concurrency` clients, each sending its next request when the last one is answered.

    A refused client waits `backoff_s` before its next try, as a real client honouring
    Retry-After does; without it the load generator, on the same cores, burns the CPU the
    server needs on instant retries and measures itself.
    """
    samples: list[float] = []
    codes: dict[str, int] = {}
    answered = [0]  # warm-up included: what the CPU over the whole level paid for
    warm_until = time.perf_counter() + 0.5
    stop_at = warm_until + seconds

    async def client() -> None:
        while True:
            t0 = time.perf_counter()
            if t0 >= stop_at:
                return
            code = await call()
            t1 = time.perf_counter()
            answered[0] += code in ("200", "OK")
            if t0 >= warm_until:
                codes[code] = codes.get(code, 0) + 1
                if code in ("200", "OK"):
                    samples.append((t1 - t0) * 1e3)
            if code in REFUSED and backoff_s > 0:
                await asyncio.sleep(backoff_s)

    await asyncio.gather(*[client() for _ in range(concurrency)])
    return {**_stats(samples, seconds, codes), "answered_with_warmup": answered[0]}


def _one_client(transport: str, server: _Server, body: bytes, msg: Any, seconds: float) -> dict[str, Any]:
    """Concurrency 1 alone: one blocking client in a plain loop, as a planner calls (sim_client's clients are sync).

    The asyncio clients of the other levels cost more per call (REST at c = 1: 32.4 against 29.9 ms paired,
    sync, in one run here).
    """
    import grpc
    import httpx

    from service.contract.grpc_stubs import pora_pb2_grpc

    http = httpx.Client(base_url=server.url, timeout=60)
    channel = grpc.insecure_channel(server.target)
    stub = pora_pb2_grpc.PoraServiceStub(channel)
    headers = {"content-type": "application/json"}

    def call() -> str:
        if transport == "rest":
            return str(http.post("/pora", content=body, headers=headers).status_code)
        try:
            stub.ScorePora(msg, timeout=60)
            return "OK"
        except grpc.RpcError as exc:
            return str(exc.code().name)

    samples: list[float] = []
    codes: dict[str, int] = {}
    warm_until = time.perf_counter() + 0.5
    stop_at = warm_until + seconds
    try:
        while (t0 := time.perf_counter()) < stop_at:
            code = call()
            if t0 >= warm_until:
                codes[code] = codes.get(code, 0) + 1
                if code in ("200", "OK"):
                    samples.append((time.perf_counter() - t0) * 1e3)
    finally:
        http.close()
        channel.close()
    return _stats(samples, seconds, codes)


async def _rest_level(
    url: str,
    body: bytes,
    concurrency: int,
    seconds: float,
    backoff_s: float,
    headers: dict[str, str] | None = None,
) -> dict[str, Any]:
    import httpx

    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    async with httpx.AsyncClient(base_url=url, timeout=60, limits=limits) as c:
        headers = headers or {"content-type": "application/json"}

        async def call() -> str:
            try:
                r = await c.post("/pora", content=body, headers=headers)
            except httpx.TransportError as exc:
                return type(exc).__name__  # counted, not fatal: a reset connection is a result too
            return str(r.status_code)

        return await _closed_loop(call, concurrency, seconds, backoff_s)


async def _grpc_level(target: str, msg: Any, concurrency: int, seconds: float, backoff_s: float) -> dict[str, Any]:
    """`concurrency` clients over as many channels (connections), taken in turn, as that many planners would.

    One shared channel would be one HTTP/2 connection, and so one server process of several.
    """
    import grpc

    from service.contract.grpc_stubs import pora_pb2_grpc

    channels = [
        grpc.aio.insecure_channel(target, options=[("grpc.use_local_subchannel_pool", 1)]) for _ in range(concurrency)
    ]
    stubs = [pora_pb2_grpc.PoraServiceStub(ch) for ch in channels]
    turn = iter(range(1 << 62))
    try:

        async def call() -> str:
            try:
                await stubs[next(turn) % concurrency].ScorePora(msg, timeout=60)
                return "OK"
            except grpc.aio.AioRpcError as exc:
                return str(exc.code().name)

        return await _closed_loop(call, concurrency, seconds, backoff_s)
    finally:
        for ch in channels:
            await ch.close()


def _overload_level(
    transport: str, server: _Server, body: bytes, msg: Any, rows: list[dict[str, Any]], args: argparse.Namespace
) -> dict[str, Any]:
    """Open-loop arrivals at `args.overload` x the capacity, which a short calibration measures first.

    The calibration starts at twice the best closed-loop throughput just measured for this transport
    and doubles until half the arrivals are refused: the accepted rate then is what this server
    answers when it has more than it can take (bench/overload.py). The level's first second is left
    out of the figures (the queue filling); its one-client p50 is the c = 1 level's, measured alone.
    """
    from bench.overload import capacity_rps, grpc_overload, rest_overload, summarize

    def run(rate: float, seconds: float) -> Any:
        if transport == "rest":
            return rest_overload(server.url, body, rate, seconds, args.seed)
        return grpc_overload(server.target, msg, rate, seconds, args.seed)

    closed = [r for r in rows if r["transport"] == transport and r["mode"] == "alone"]
    one = next((r["p50_ms"] for r in closed if r["concurrency"] == 1), float("nan"))
    best = max((r["throughput_rps"] for r in closed), default=10.0)
    capacity, calibration = asyncio.run(capacity_rps(run, 2 * best))
    key = ("rest", "/pora") if transport == "rest" else ("grpc", "ScorePora")
    before = _server_buckets(server.url).get(key, [])
    clock = CpuClock(server.proc.pid)
    outcomes = asyncio.run(run(args.overload * capacity, args.seconds + 1.0))
    busy = clock.cores_busy()
    res = summarize(outcomes, 1.0, one)
    res.update(busy)
    res.update(_server_quantiles(before, _server_buckets(server.url).get(key, [])))
    # The table's columns: the accepted requests' latency and rate.
    res |= {"p50_ms": res["accepted_p50_ms"], "p95_ms": res["accepted_p95_ms"], "p99_ms": res["accepted_p99_ms"]}
    res |= {"throughput_rps": res["accepted_rps"], "capacity_rps": capacity, "calibration": calibration}
    row = {"transport": transport, "concurrency": f"{args.overload:g}x", "mode": "open loop", "overload": True}
    row |= {"factor": args.overload, **res}
    print(_overload_line(row), file=sys.stderr)
    return row


def _overload_line(r: dict[str, Any]) -> str:
    ratio = r["p99_over_target"]
    met = "met" if ratio <= 1 else "not met" if ratio > 1 else "no c = 1 level to compare with"
    return (
        f"{r['transport']} overload {r['factor']:g}x the capacity ({r['capacity_rps']:.1f} rps; offered "
        f"{r['offered_rps']:.1f} rps, open loop): accepted {r['accepted']} at {r['accepted_rps']:.1f} rps, p50 "
        f"{r['accepted_p50_ms']:.0f} / p99 {r['accepted_p99_ms']:.0f} ms; refused {r['refused']}, p50 "
        f"{r['refused_p50_ms']:.1f} / p99 {r['refused_p99_ms']:.1f} ms, {r['refused_without_retry_after']} without "
        f"Retry-After; lost {r['lost']}; one-client p50 {r['one_client_p50_ms']:.1f} ms: p99 / (3 x p50) = "
        f"{r['p99_over_target']:.2f} ({met}); load generator {r['client_cores_busy']:.2f} cores, late by "
        f"{r['generator_lag_p99_ms']:.1f} ms p99; server {r['server_cores_busy']:.2f} cores"
    )


async def _stream(target: str, msg: Any, hz: float, seconds: float) -> dict[str, Any]:
    """A planner at `hz`: one frame per period with latest_only; latency from send to answer."""
    import grpc

    from service.contract.grpc_stubs import pora_pb2 as pb
    from service.contract.grpc_stubs import pora_pb2_grpc

    sent: dict[int, float] = {}
    latencies: list[float] = []
    dropped: list[int] = []
    answered: dict[int, float] = {}  # frame id: its latency, ms
    errors = 0
    n = int(seconds * hz)
    async with grpc.aio.insecure_channel(target) as ch:
        call = pora_pb2_grpc.PoraServiceStub(ch).StreamScores(timeout=seconds + 60)

        async def send() -> None:
            start = time.perf_counter()
            for i in range(n):
                await asyncio.sleep(max(start + i / hz - time.perf_counter(), 0.0))
                sent[i] = time.perf_counter()
                await call.write(pb.StreamFrame(frame_id=i, request=msg, latest_only=True))
            await call.done_writing()

        sender = asyncio.create_task(send())
        async for reply in call:
            latencies.append((time.perf_counter() - sent[reply.frame_id]) * 1e3)
            answered[reply.frame_id] = latencies[-1]
            dropped.extend(reply.dropped_frame_ids)
            errors += reply.HasField("error")
        await sender
    a = np.asarray(latencies)
    period_ms = 1e3 / hz
    # A frame is dropped (latest_only) when a newer one is already waiting as the server gets to it, which
    # needs the frame answered before it to have taken over a period. A drop after a frame answered within
    # the period is one the issue rules out ("no frame dropped while the service time is under 50 ms").
    # Such a drop can also be the client's: a sender running late writes two frames at once, and the older
    # is then rightly stale. Those are counted apart (the next frame written within half a period).
    answered_ids = sorted(answered)
    after_fast = bursts = 0
    for j in dropped:
        before = [i for i in answered_ids if i < j]
        if before and answered[before[-1]] <= period_ms:
            after_fast += 1
            bursts += j + 1 in sent and (sent[j + 1] - sent[j]) * 1e3 < period_ms / 2
    return {
        "frames_over_period": int((a > period_ms).sum()),
        "drops_after_a_frame_within_period": after_fast,
        "of_which_sent_in_a_burst": bursts,
        "hz": hz,
        "frames_sent": n,
        "frames_answered": len(latencies),
        "frames_dropped": len(dropped),
        "frame_errors": errors,
        "p50_ms": float(np.percentile(a, 50)),
        "p95_ms": float(np.percentile(a, 95)),
        "p99_ms": float(np.percentile(a, 99)),
        "max_ms": float(a.max()),
    }


def _paired_c1(
    server: _Server, req_body: dict[str, Any], raw: bytes, msg: Any, args: argparse.Namespace
) -> list[dict[str, Any]]:
    """Concurrency 1: the in-process references and both transports, one call each per round.

    In a shuffled order each round, for `5 x seconds` in all, so that a change in the machine's
    speed shows in every case alike and the differences are the transport's.
    """
    import grpc
    import httpx
    import torch

    from service.api.collector import CollectorGate
    from service.api.model_loader import load_model
    from service.contract import binary
    from service.contract.grpc_stubs import pora_pb2 as pb
    from service.contract.grpc_stubs import pora_pb2_grpc
    from service.contract.proto_convert import request_from_proto, to_proto
    from service.contract.schemas import PoraRequest, PoraResponse, in_block_form
    from sim_client.clients import PoraClient

    # The server's torch threads per process (one by default now: one process per CPU), so the reference
    # does the same work the same way; all CPUs here would be the two spinning threads the server gave up.
    torch.set_num_threads(server.torch_threads() or args.threads or len(os.sched_getaffinity(0)))
    engine = load_model(args.model).engine
    req = PoraRequest.model_validate(req_body)
    wire = msg.SerializeToString()
    # The same request with its states as columns: JSON columns over REST, packed doubles over gRPC.
    col_req = PoraRequest.model_validate(_columnar(req_body))
    col_raw = col_req.model_dump_json(exclude_none=True).encode()
    col_msg = to_proto(col_req, pb.PoraRequest)
    col_wire = col_msg.SerializeToString()
    same = [r.model_dump() for r in engine.pora(req).results] == [r.model_dump() for r in engine.pora(col_req).results]
    if not same:
        raise AssertionError("the columnar request does not give the object form's numbers")
    # And as blocks (one tensor for the tracks, one for the candidates): REST's binary form, gRPC's raw_data.
    blk_req = in_block_form(req)
    blk_bin, blk_headers = binary.raw_request(blk_req)
    blk_header_length = blk_headers[binary.HEADER_LENGTH]
    blk_msg = to_proto(blk_req, pb.PoraRequest)
    blk_wire = blk_msg.SerializeToString()
    if [r.model_dump() for r in engine.pora(blk_req).results] != [r.model_dump() for r in engine.pora(req).results]:
        raise AssertionError("the block request does not give the object form's numbers")
    # The same candidates scored on precomputed heatmaps (the scene's own), the heatmaps in each form: base64
    # JSON and REST's binary form (a JSON header, then the raw float32 bytes); gRPC's packed floats and raw bytes.
    hm_req = _on_heatmaps(engine, col_req)
    hm_raw = hm_req.model_dump_json(exclude_none=True).encode()
    hm_bin, hm_bin_headers = binary.raw_request(hm_req)
    hm_raw_msg = to_proto(hm_req, pb.PoraRequest)
    hm_packed_msg = pb.PoraRequest()
    hm_packed_msg.CopyFrom(hm_raw_msg)
    hm_packed_msg.heatmaps.ClearField("raw_data")
    hm_packed_msg.heatmaps.ClearField("encoding")
    assert hm_req.heatmaps is not None
    hm_packed_msg.heatmaps.data.extend(hm_req.heatmaps.array().ravel())  # the form before raw bytes
    # REST through the project's client (sim_client.clients.PoraClient: a kept-alive stdlib connection, what
    # the planner and RL clients use), the answer's bytes read but not parsed, as gRPC's stub leaves a proto
    # message; and the block request once more through httpx, to show what a heavier client adds.
    client = PoraClient(server.url, timeout_s=60)
    http = httpx.Client(base_url=server.url, timeout=60)
    channel = grpc.insecure_channel(server.target)
    stub = pora_pb2_grpc.PoraServiceStub(channel)

    def post(body: bytes, headers: dict[str, str] | None = None) -> None:
        client.start_json("/pora", body, PoraResponse, headers).content()

    def rest() -> None:
        post(raw)

    def rest_columnar() -> None:
        post(col_raw)

    # The converting references handle garbage as the server does: the collector held off while the
    # request lives (service/api/collector.py), and the parsed request freed after the answer is out,
    # which the server does once the response is sent (REST) and these do after the clock stops.
    gate = CollectorGate()
    done: list[Any] = []

    def via_json(body: bytes = raw) -> str:
        with gate.held():
            parsed = PoraRequest.model_validate_json(body)
            done.append(parsed)
            return engine.pora(parsed).model_dump_json()

    def via_binary(body: bytes = blk_bin) -> str:
        with gate.held():
            parsed = binary.parse(PoraRequest, body, blk_header_length)
            done.append(parsed)
            return engine.pora(parsed).model_dump_json()

    def via_proto(message: bytes = wire) -> bytes:
        with gate.held():
            parsed = request_from_proto(pb.PoraRequest.FromString(message), PoraRequest)
            done.append(parsed)
            out: bytes = to_proto(engine.pora(parsed), pb.PoraResponse).SerializeToString()
            return out

    cases: dict[str, Any] = {
        "in-process": lambda: engine.pora(req),
        "in-process+json": via_json,
        "in-process+proto": via_proto,
        "rest": rest,
        "grpc": lambda: stub.ScorePora(msg, timeout=60),
        "in-process+json-columnar": lambda: via_json(col_raw),
        "in-process+proto-packed": lambda: via_proto(col_wire),
        "rest-columnar": rest_columnar,
        "grpc-packed": lambda: stub.ScorePora(col_msg, timeout=60),
        # The block form, and the engine on the block request (no objects or columns to convert into arrays).
        "in-process (block)": lambda: engine.pora(blk_req),
        "in-process+binary-block": via_binary,
        "in-process+proto-block": lambda: via_proto(blk_wire),
        "rest-block": lambda: post(blk_bin, blk_headers),
        "rest-block (httpx)": lambda: http.post("/pora", content=blk_bin, headers=blk_headers).raise_for_status(),
        "grpc-block": lambda: stub.ScorePora(blk_msg, timeout=60),
        "in-process (heatmaps given)": lambda: engine.pora(hm_req),
        "rest heatmaps base64": lambda: post(hm_raw),
        "rest heatmaps binary": lambda: post(hm_bin, hm_bin_headers),
        "grpc heatmaps packed floats": lambda: stub.ScorePora(hm_packed_msg, timeout=60),
        "grpc heatmaps raw bytes": lambda: stub.ScorePora(hm_raw_msg, timeout=60),
    }
    if args.paired_cases:
        unknown = set(args.paired_cases) - set(cases)
        if unknown:
            raise SystemExit(f"--paired-cases: no such case(s) {sorted(unknown)}; known: {list(cases)}")
        cases = {n: f for n, f in cases.items() if n == "in-process" or n in args.paired_cases}
    samples: dict[str, list[float]] = {name: [] for name in cases}
    rng = np.random.default_rng(args.seed)
    names = list(cases)
    try:
        for _ in range(3):
            for fn in cases.values():
                fn()
        gc.collect()
        gc.freeze()  # as the server does once warmed up, so both pay the same for garbage collection
        stop_at = time.perf_counter() + 5 * args.seconds
        while time.perf_counter() < stop_at:
            for name in rng.permutation(names):
                t0 = time.perf_counter()
                cases[name]()
                samples[name].append((time.perf_counter() - t0) * 1e3)
                with gate.held():
                    done.clear()
    finally:
        client.close()
        http.close()
        channel.close()
    rows = []
    sizes = {"rest": len(raw), "grpc": len(wire), "rest-columnar": len(col_raw), "grpc-packed": len(col_wire)}
    sizes |= {"rest-block": len(blk_bin), "rest-block (httpx)": len(blk_bin), "grpc-block": len(blk_wire)}
    sizes |= {"rest heatmaps base64": len(hm_raw), "rest heatmaps binary": len(hm_bin)}
    sizes |= {"grpc heatmaps packed floats": hm_packed_msg.ByteSize(), "grpc heatmaps raw bytes": hm_raw_msg.ByteSize()}
    for name, xs in samples.items():
        row = _stats(xs, sum(xs) / 1e3, {"OK": len(xs)})  # closed loop at c=1: throughput is 1 / latency
        # Each round made one call of every case, so sample i of every case is round i: the median of the
        # round-by-round differences is the overhead with the machine's drift taken out round by round.
        ref = samples["in-process"]
        row["paired_diff_p50_ms"] = float(np.median(np.subtract(xs, ref[: len(xs)])))
        row["rounds"] = len(xs)
        row["samples_ms"] = [round(x, 4) for x in xs]
        if name in sizes:
            # No server-side quantiles here: its histogram mixes the object and column forms' calls.
            row["wire_bytes"] = sizes[name]
        else:
            row["torch_threads"] = torch.get_num_threads()
        rows.append({"transport": name, "concurrency": 1, "mode": "paired", "overload": False, **row})
    return rows


def _in_process_cpu_ms(engine: Any, req: Any, raw: bytes, seconds: float) -> dict[str, float]:
    """CPU ms per call (this thread's, `time.thread_time`) of `Engine.pora` on one torch thread, in this process.

    The parsed request, and bytes to bytes (parse, score, dump: what the REST route does); medians of
    the calls made in `seconds` each, after two warm-up calls.
    """
    import torch

    from service.contract.schemas import PoraRequest

    torch.set_num_threads(1)

    def parsed() -> None:
        engine.pora(req)

    def via_json() -> None:
        engine.pora(PoraRequest.model_validate_json(raw)).model_dump_json()

    out = {}
    for name, fn in (("parsed", parsed), ("json", via_json)):
        for _ in range(2):
            fn()
        cpu = []
        stop_at = time.perf_counter() + seconds
        while time.perf_counter() < stop_at:
            t0 = time.thread_time()
            fn()
            cpu.append((time.thread_time() - t0) * 1e3)
        out[f"in_process_{name}_cpu_ms"] = float(np.median(cpu))
    return out


def _c1_cpu(
    transport: str, server: _Server, body: bytes, msg: Any, seconds: float, headers: dict[str, str] | None = None
) -> dict[str, float]:
    """One blocking client for `seconds` (after 0.5 s of warm-up): p50, and the server tree's CPU per request."""
    import grpc
    import httpx

    from service.contract.grpc_stubs import pora_pb2_grpc

    http = httpx.Client(base_url=server.url, timeout=60)
    channel = grpc.insecure_channel(server.target)
    stub = pora_pb2_grpc.PoraServiceStub(channel)
    headers = headers or {"content-type": "application/json"}

    def call() -> None:
        if transport.startswith("rest"):
            http.post("/pora", content=body, headers=headers).raise_for_status()
        else:
            stub.ScorePora(msg, timeout=60)

    try:
        warm_until = time.perf_counter() + 0.5
        while time.perf_counter() < warm_until:
            call()
        lat = []
        cpu0, wall0 = tree_cpu_s(server.proc.pid), time.perf_counter()
        while time.perf_counter() < wall0 + seconds:
            t0 = time.perf_counter()
            call()
            lat.append((time.perf_counter() - t0) * 1e3)
        cpu, wall = tree_cpu_s(server.proc.pid) - cpu0, time.perf_counter() - wall0
    finally:
        http.close()
        channel.close()
    return {
        "p50_ms": float(np.median(lat)),
        "throughput_rps": len(lat) / wall,
        "server_cpu_ms_per_request": 1e3 * cpu / len(lat),
        "server_cores_busy": cpu / wall,
        "requests": len(lat),
    }


def _per_process(url: str) -> dict[str, float]:
    """Requests answered per server process (pid), from /metrics."""
    import httpx
    from prometheus_client.parser import text_string_to_metric_families

    out: dict[str, float] = {}
    for fam in text_string_to_metric_families(httpx.get(f"{url}/metrics", timeout=30).text):
        if fam.name == "pora_process_requests":
            for sample in fam.samples:
                if sample.name.endswith("_total"):
                    out[sample.labels["pid"]] = out.get(sample.labels["pid"], 0.0) + sample.value
    return out


def _layouts(args: argparse.Namespace, body: dict[str, Any], raw: bytes, msg: Any) -> dict[str, Any]:
    """Each layout P x T (processes x torch threads), in `layout_rounds` rounds, the order rotated each round.

    Per layout and round: REST and gRPC at one client (p50, the server tree's CPU per request, over the
    in-process single-thread CPU measured in the same round), at `layout_clients` clients (throughput
    over one client's), requests per process, and the tree's RSS and PSS after the load.
    """
    from service.api.model_loader import load_model
    from service.contract import binary
    from service.contract.grpc_stubs import pora_pb2 as pb
    from service.contract.proto_convert import to_proto
    from service.contract.schemas import PoraRequest, in_block_form

    engine = load_model(args.model).engine
    req = PoraRequest.model_validate(body)
    # The object forms (the request), the column forms, and the block forms the clients send
    # (sim_client/clients.py): the binary form over REST, raw_data over gRPC.
    col_req = PoraRequest.model_validate(_columnar(body))
    blk_req = in_block_form(req)
    blk_bin, blk_headers = binary.raw_request(blk_req)
    forms: dict[str, tuple[bytes, Any, dict[str, str] | None]] = {
        "rest": (raw, None, None),
        "grpc": (b"", msg, None),
        "rest-columnar": (col_req.model_dump_json(exclude_none=True).encode(), None, None),
        "grpc-packed": (b"", to_proto(col_req, pb.PoraRequest), None),
        "rest-block": (blk_bin, None, dict(blk_headers)),
        "grpc-block": (b"", to_proto(blk_req, pb.PoraRequest), None),
    }
    layouts = [tuple(int(x) for x in name.lower().split("x")) for name in args.layouts]
    runs: list[dict[str, Any]] = []
    for rnd in range(args.layout_rounds):
        ref = _in_process_cpu_ms(engine, req, raw, min(args.seconds, 3.0))
        print(f"round {rnd}: in-process single-thread CPU {ref}", file=sys.stderr)
        order = layouts[rnd % len(layouts) :] + layouts[: rnd % len(layouts)]
        for procs, threads in order:
            load = os.getloadavg()[0]
            # Capacity, not the overload policy: the length bound alone (40 in flight per process, above the
            # clients), so no request is refused and the throughput is what the layout can do.
            server = _Server(args, processes=procs, threads=threads, queue_wait_factor=0.0)
            run: dict[str, Any] = {"round": rnd, "layout": f"{procs}x{threads}", "load_1m": load, **ref}
            try:
                run["server_says"] = server.layout()
                for t, (data, message, hdrs) in forms.items():
                    one = _c1_cpu(t, server, data, message, args.seconds, hdrs)
                    c = args.layout_clients
                    backoff = args.refusal_backoff_ms / 1e3
                    cpu0, client0 = tree_cpu_s(server.proc.pid), time.process_time()
                    if t.startswith("rest"):
                        many = asyncio.run(_rest_level(server.url, data, c, args.seconds, backoff, hdrs))
                    else:
                        many = asyncio.run(_grpc_level(server.target, message, c, args.seconds, backoff))
                    n = max(many["answered_with_warmup"], 1)
                    # The CPU a request costs under load: what bounds the throughput on these cores.
                    many["server_cpu_ms_per_request"] = 1e3 * (tree_cpu_s(server.proc.pid) - cpu0) / n
                    many["client_cpu_ms_per_request"] = 1e3 * (time.process_time() - client0) / n
                    run[t] = {
                        "c1": one,
                        f"c{c}": many,
                        "cpu_over_in_process_parsed": one["server_cpu_ms_per_request"]
                        / ref["in_process_parsed_cpu_ms"],
                        "cpu_over_in_process_json": one["server_cpu_ms_per_request"] / ref["in_process_json_cpu_ms"],
                        f"throughput_c{c}_over_c1": many["throughput_rps"] / one["throughput_rps"],
                    }
                run["per_process_requests"] = _per_process(server.url)
                run["memory"] = server.rss_mib()
                run["processes_seen"] = len(process_tree(server.proc.pid))
            finally:
                run["exit_code"] = server.stop()
            runs.append(run)
            r, g = run["rest"], run["grpc"]
            print(
                f"{run['layout']} (load {load:.1f}): CPU/request c=1 REST "
                f"{r['c1']['server_cpu_ms_per_request']:.1f} ms "
                f"(x{r['cpu_over_in_process_parsed']:.2f}), gRPC {g['c1']['server_cpu_ms_per_request']:.1f} ms "
                f"(x{g['cpu_over_in_process_parsed']:.2f}); c{args.layout_clients}/c1 REST "
                f"x{r[f'throughput_c{args.layout_clients}_over_c1']:.2f}, gRPC "
                f"x{g[f'throughput_c{args.layout_clients}_over_c1']:.2f}; PSS {run['memory']['pss_mib']:.0f} MiB",
                file=sys.stderr,
            )
    return {"runs": runs, "summary": _layout_summary(runs, args.layout_clients)}


def _layout_summary(runs: list[dict[str, Any]], clients: int) -> dict[str, Any]:
    """Per layout: the median and [min, max] over the rounds of each figure."""

    def spread(xs: list[float]) -> dict[str, float]:
        return {"median": float(np.median(xs)), "min": float(min(xs)), "max": float(max(xs))}

    out: dict[str, Any] = {}
    for name in dict.fromkeys(r["layout"] for r in runs):
        rs = [r for r in runs if r["layout"] == name]
        row: dict[str, Any] = {"rounds": len(rs), "load_1m": spread([r["load_1m"] for r in rs])}
        for t in FORMS:
            row[t] = {
                "c1_p50_ms": spread([r[t]["c1"]["p50_ms"] for r in rs]),
                "c1_rps": spread([r[t]["c1"]["throughput_rps"] for r in rs]),
                "c1_server_cpu_ms_per_request": spread([r[t]["c1"]["server_cpu_ms_per_request"] for r in rs]),
                "cpu_over_in_process_parsed": spread([r[t]["cpu_over_in_process_parsed"] for r in rs]),
                "cpu_over_in_process_json": spread([r[t]["cpu_over_in_process_json"] for r in rs]),
                f"c{clients}_rps": spread([r[t][f"c{clients}"]["throughput_rps"] for r in rs]),
                f"c{clients}_server_cpu_ms_per_request": spread(
                    [r[t][f"c{clients}"]["server_cpu_ms_per_request"] for r in rs]
                ),
                f"c{clients}_client_cpu_ms_per_request": spread(
                    [r[t][f"c{clients}"]["client_cpu_ms_per_request"] for r in rs]
                ),
                f"throughput_c{clients}_over_c1": spread([r[t][f"throughput_c{clients}_over_c1"] for r in rs]),
            }
        for key in ("rss_mib", "pss_mib", "peak_rss_mib"):
            row[key] = spread([r["memory"][key] for r in rs])
        row["in_process_parsed_cpu_ms"] = spread([r["in_process_parsed_cpu_ms"] for r in rs])
        row["in_process_json_cpu_ms"] = spread([r["in_process_json_cpu_ms"] for r in rs])
        out[name] = row
    return out


def _print_layouts(result: dict[str, Any], clients: int) -> None:
    def f(d: dict[str, float], fmt: str = ".1f") -> str:
        return f"{d['median']:{fmt}} [{d['min']:{fmt}}, {d['max']:{fmt}}]"

    rows = []
    for name, s in result["summary"].items():
        for t in FORMS:
            x = s[t]
            rows.append(
                {
                    "layout PxT": name,
                    "transport": t,
                    "c1 p50 ms": f(x["c1_p50_ms"]),
                    "CPU ms/req c1": f(x["c1_server_cpu_ms_per_request"]),
                    "x in-process 1 thread": f(x["cpu_over_in_process_parsed"], ".2f"),
                    "x in-process+json": f(x["cpu_over_in_process_json"], ".2f"),
                    f"c{clients} rps": f(x[f"c{clients}_rps"]),
                    f"CPU ms/req c{clients} server + client": (
                        f"{x[f'c{clients}_server_cpu_ms_per_request']['median']:.1f}"
                        f" + {x[f'c{clients}_client_cpu_ms_per_request']['median']:.1f}"
                    ),
                    f"c{clients}/c1": f(x[f"throughput_c{clients}_over_c1"], ".2f"),
                    "RSS / PSS MiB": f"{s['rss_mib']['median']:.0f} / {s['pss_mib']['median']:.0f}",
                    "load": f(s["load_1m"]),
                }
            )
    print_table(rows, list(rows[0]))
    ref = next(iter(result["summary"].values()))
    print(
        f"in-process, one torch thread, CPU per call: parsed {f(ref['in_process_parsed_cpu_ms'])} ms, "
        f"bytes to bytes {f(ref['in_process_json_cpu_ms'])} ms (median [min, max] over the rounds)"
    )


def _c1_line(rows: list[dict[str, Any]]) -> str:
    return "c=1 paired: " + ", ".join(f"{r['transport']} {r['p50_ms']:.1f} ms" for r in rows)


# ----------------------------------------------------------------------------- main


def main(args: argparse.Namespace) -> int:
    from service.contract.grpc_stubs import pora_pb2 as pb
    from service.contract.proto_convert import to_proto
    from service.contract.schemas import PoraRequest

    body = _request(args.seed)
    req = PoraRequest.model_validate(body)
    body_bytes = req.model_dump_json(exclude_none=True).encode()
    msg = to_proto(req, pb.PoraRequest)
    print(f"request: 32 participants, 64 candidates, {len(body_bytes) / 1024:.0f} KiB JSON", file=sys.stderr)

    load_before = os.getloadavg()
    layouts = _layouts(args, body, body_bytes, msg) if args.layouts and args.layout_rounds > 0 else None
    if layouts is not None:
        _print_layouts(layouts, args.layout_clients)
    if args.only_layouts:
        if layouts is None:
            raise SystemExit("--only-layouts needs --layouts and --layout-rounds > 0")
        info = {**machine(), "load_average_1m_before_after": [round(load_before[0], 2), round(os.getloadavg()[0], 2)]}
        path = write_results(
            "serve_layouts",
            {
                "benchmark": "serve layouts",
                "machine": info,
                "config": {k: v for k, v in vars(args).items() if k != "func"},
                "layouts": layouts,
            },
        )
        print(f"wrote {path}")
        return 0
    server = _Server(args)
    rows: list[dict[str, Any]] = []
    try:
        if 1 in args.concurrency:
            rows += _paired_c1(server, body, body_bytes, msg, args)
            print(_c1_line(rows), file=sys.stderr)
        levels = list(args.concurrency)
        for transport in ("rest", "grpc"):
            for c in levels:
                backoff = args.refusal_backoff_ms / 1e3
                key = ("rest", "/pora") if transport == "rest" else ("grpc", "ScorePora")
                before = _server_buckets(server.url).get(key, [])
                clock = CpuClock(server.proc.pid)
                if c == 1:
                    res = _one_client(transport, server, body_bytes, msg, args.seconds)
                elif transport == "rest":
                    res = asyncio.run(_rest_level(server.url, body_bytes, c, args.seconds, backoff))
                else:
                    res = asyncio.run(_grpc_level(server.target, msg, c, args.seconds, backoff))
                busy = clock.cores_busy()  # over the level, its 0.5 s warm-up included: the same load
                res.update(busy)
                # CPU (client + server) per answered request: what bounds a closed loop's throughput.
                res["cpu_ms_per_request"] = 1e3 * sum(busy.values()) / res["throughput_rps"]
                res.update(_server_quantiles(before, _server_buckets(server.url).get(key, [])))
                rows.append({"transport": transport, "concurrency": c, "mode": "alone", "overload": False, **res})
                print(
                    f"{transport} c={c}: {res['p50_ms']:.1f} ms p50, {res['throughput_rps']:.1f} rps", file=sys.stderr
                )
            if args.overload > 0:
                rows.append(_overload_level(transport, server, body_bytes, msg, rows, args))
        stream = (
            asyncio.run(_stream(server.target, msg, args.stream_hz, args.stream_seconds))
            if args.stream_seconds > 0
            else None
        )
        memory = server.rss_mib()
        server_threads = server.torch_threads()
        server_layout = server.layout()
    finally:
        exit_code = server.stop()

    def level(t: str, c: int, mode: str = "alone") -> dict[str, Any]:
        return next(r for r in rows if r["transport"] == t and r["concurrency"] == c and r["mode"] == mode)

    summary: dict[str, Any] = {}
    c_lo, c_hi = min(args.concurrency), max(args.concurrency)
    paired = 1 in args.concurrency
    for t in ("rest", "grpc"):
        lo, hi = level(t, c_lo), level(t, c_hi)
        cores = os.cpu_count() or 1
        summary[t] = {
            f"p50_c{c_lo}_alone_ms": lo["p50_ms"],
            f"throughput_c{c_hi}_over_c{c_lo}": hi["throughput_rps"] / lo["throughput_rps"],
            f"cores_busy_c{c_lo}": lo["client_cores_busy"] + lo["server_cores_busy"],
            f"cores_busy_c{c_hi}": hi["client_cores_busy"] + hi["server_cores_busy"],
            # At c_lo's CPU per request, all cores busy give at most this many times c_lo's throughput;
            # only work saved per request (batching) or more cores raise it.
            f"throughput_ratio_bound_at_c{c_lo}_cpu": cores / (lo["client_cores_busy"] + lo["server_cores_busy"]),
        }
    if paired:
        paired_rows = {r["transport"]: r for r in rows if r["mode"] == "paired"}

        def diff(a: str, b: str) -> float:
            # The median of round-by-round differences: each round called every case once.
            xs, ys = paired_rows[a]["samples_ms"], paired_rows[b]["samples_ms"]
            return float(np.median(np.subtract(xs[: len(ys)], ys[: len(xs)])))

        for t, ref, conv, second in PAIRED_FORMS:
            if t not in paired_rows or ref not in paired_rows:
                continue  # left out by --paired-cases
            same, base = paired_rows[t], paired_rows[ref]
            out: dict[str, Any] = {
                # The headline: everything the transport adds over the engine's work on a parsed request.
                "reference": ref,
                "overhead_p50_ms": same["p50_ms"] - base["p50_ms"],
                "overhead_ratio_p50": same["p50_ms"] / base["p50_ms"],
                "overhead_paired_median_ms": diff(t, ref),
                "rounds": same["rounds"],
            }
            if "wire_bytes" in same:
                out["wire_bytes"] = same["wire_bytes"]
            if conv is not None and conv in paired_rows:
                # What is left once converting the body and the answer (parse, validate, render) counts as work.
                out |= {
                    "conversion_reference": conv,
                    "conversion_p50_ms": paired_rows[conv]["p50_ms"] - base["p50_ms"],
                    "overhead_beyond_conversion_p50_ms": same["p50_ms"] - paired_rows[conv]["p50_ms"],
                }
            if second is not None and second in paired_rows:
                # Over the engine on the block request itself, which has no states to convert into arrays:
                # what the transport alone adds to the very work the server does.
                out["second_reference"] = second
                out["overhead_over_second_p50_ms"] = same["p50_ms"] - paired_rows[second]["p50_ms"]
                out["overhead_over_second_paired_median_ms"] = diff(t, second)
            summary.setdefault(t, {}).update(out)
    machine_info: dict[str, Any] = {
        **machine(),
        "server_torch_threads": server_threads,
        "client": "same machine, loopback",
        # Other work on the machine skews everything; say how busy it was.
        "load_average_1m_before_after": [round(load_before[0], 2), round(os.getloadavg()[0], 2)],
    }
    payload: dict[str, Any] = {
        "benchmark": "serve",
        "machine": machine_info,
        "config": {k: v for k, v in vars(args).items() if k != "func"},
        "request": {
            "participants": 32,
            "candidates": 64,
            "steps": 6,
            "grid": [192, 192],
            "json_bytes": len(body_bytes),
        },
        "levels": rows,
        "stream": stream,
        "server_memory": memory,
        "server_layout": server_layout,
        "layouts": layouts,
        "summary": summary,
        "targets": TARGETS,
        "server_exit_code": exit_code,
    }
    path = write_results("serve", payload)
    cols = ["transport", "concurrency", "mode", "p50_ms", "p95_ms", "p99_ms", "throughput_rps", "requests"]
    cols += ["server_p50_ms_le", "server_p99_ms_le", "client_cores_busy", "server_cores_busy", "cpu_ms_per_request"]
    print_table(
        [{**r, "concurrency": f"{r['concurrency']}{' (overload)' if r.get('overload') else ''}"} for r in rows], cols
    )
    print()
    for t, s in summary.items():
        if "reference" in s:  # paired at c=1: over the in-process call
            line = (
                f"{t}: overhead p50 {s['overhead_p50_ms']:.2f} ms over {s['reference']} "
                f"(median of round-by-round differences {s['overhead_paired_median_ms']:.2f} ms, {s['rounds']} rounds)"
            )
            if "conversion_p50_ms" in s:
                line += (
                    f"; converting {s['conversion_p50_ms']:.2f} ms of it, "
                    f"{s['overhead_beyond_conversion_p50_ms']:.2f} ms beyond"
                )
            if "second_reference" in s:
                line += (
                    f"; over {s['second_reference']} {s['overhead_over_second_p50_ms']:.2f} ms "
                    f"(round by round {s['overhead_over_second_paired_median_ms']:.2f})"
                )
            if "wire_bytes" in s:
                line += f"; {s['wire_bytes'] / 1024:.0f} KiB"
            print(line)
        if f"p50_c{c_lo}_alone_ms" in s:
            bound = s[f"throughput_ratio_bound_at_c{c_lo}_cpu"]
            print(
                f"{t}: p50 at c={c_lo} alone {s[f'p50_c{c_lo}_alone_ms']:.2f} ms; "
                f"throughput c{c_hi}/c{c_lo} x{s[f'throughput_c{c_hi}_over_c{c_lo}']:.2f} "
                f"(cores busy {s[f'cores_busy_c{c_lo}']:.2f} at c={c_lo}, {s[f'cores_busy_c{c_hi}']:.2f} at "
                f"c={c_hi}: at c={c_lo}'s CPU per request this machine allows at most x{bound:.2f})"
            )
    for r in rows:
        if r.get("overload"):
            print(_overload_line(r))
    if stream is not None:
        print(
            f"stream {stream['hz']:.0f} Hz: p50 {stream['p50_ms']:.1f} ms, p99 {stream['p99_ms']:.1f} ms, "
            f"{stream['frames_dropped']} of {stream['frames_sent']} frames dropped "
            f"({stream['drops_after_a_frame_within_period']} of them after a frame answered within the period, "
            f"{stream['of_which_sent_in_a_burst']} of those sent by a late client right before the next; "
            f"{stream['frames_over_period']} frames took over {1e3 / stream['hz']:.0f} ms)"
        )
    print(
        f"server RSS {memory['rss_mib']:.0f} MiB, PSS {memory['pss_mib']:.0f} MiB "
        f"(peak RSS {memory['peak_rss_mib']:.0f} MiB), summed over its {memory['processes']:.0f} processes; "
        f"server: {server_layout}; "
        f"machine: {machine_info['cores']} cores, server torch threads {server_threads}, "
        f"load average (1 min) before/after {machine_info['load_average_1m_before_after']}"
    )
    print(f"wrote {path}")
    return 0
