"""Overload at a multiple of the measured capacity: open-loop arrivals, a lean load generator, what each side spent.

`pora bench serve`'s overload level. The offered load is `factor x capacity` requests per second,
the capacity being the best closed-loop throughput the bench measured on the same server just
before (c = 32 by default), so "4x overload" is four times what this server answers on this
machine, not a number of clients. Arrivals are open loop (Poisson, seeded): a request is sent at
its time whether or not earlier ones were answered, as independent planners would send theirs, and
a refused request is not retried (its retry is just another arrival in the offered load).

The generator is lean on purpose, because it shares the server's cores. The closed-loop levels'
httpx client with 128 coroutines held requests for seconds before their first byte reached the
server (measured with timestamps on both sides: docs/server.md, "Overload bounded in time"), which
is the client's time, not the server's. Here REST requests are one prebuilt byte string (headers and
the body) written to a pooled keep-alive connection, and the answer is read with httptools' parser
(uvicorn's own); gRPC uses grpcio's aio client over a few channels. Each request's latency runs from
the moment it is written; how late the generator was against the schedule is reported too
(`generator_lag_p99_ms`), and so is its CPU.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import urlsplit

import numpy as np

__all__ = ["Outcome", "RawHttp", "capacity_rps", "grpc_overload", "rest_overload", "summarize"]

ACCEPTED = ("200", "OK")
REFUSED = ("429", "RESOURCE_EXHAUSTED")


@dataclass
class Outcome:
    """One request: when it was due, sent and answered (perf_counter seconds), its code, its Retry-After."""

    due: float
    sent: float
    done: float
    code: str
    retry_after: str | None = None


@dataclass
class _Response:
    parser: Any = None
    headers: dict[bytes, bytes] = field(default_factory=dict)
    keep_alive: bool = False
    complete: bool = False

    # httptools' parser callbacks
    def on_header(self, name: bytes, value: bytes) -> None:
        self.headers[name.lower()] = value

    def on_headers_complete(self) -> None:
        # Read here: once the message is complete the parser has reset for the next one and says False.
        self.keep_alive = bool(self.parser.should_keep_alive())

    def on_message_complete(self) -> None:
        self.complete = True


class RawHttp:
    """HTTP/1.1 POSTs of prebuilt bodies over pooled keep-alive connections: a load generator's client.

    A connection is taken from the idle pool or opened, used for one request at a time, and put back
    unless the server asked to close it.
    """

    def __init__(self, url: str):
        parts = urlsplit(url)
        self.host = parts.hostname or "127.0.0.1"
        self.port = parts.port or 80
        self.netloc = parts.netloc
        self._idle: list[tuple[asyncio.StreamReader, asyncio.StreamWriter]] = []

    def request_bytes(self, path: str, body: bytes, headers: dict[str, str]) -> bytes:
        lines = [f"POST {path} HTTP/1.1", f"host: {self.netloc}", f"content-length: {len(body)}"]
        lines += [f"{k}: {v}" for k, v in headers.items()]
        return ("\r\n".join(lines) + "\r\n\r\n").encode() + body

    async def send(self, raw: bytes) -> tuple[int, dict[bytes, bytes]]:
        """Write one prebuilt request, read its whole answer; the status and the headers (lower-case names)."""
        import httptools

        reader, writer = self._idle.pop() if self._idle else await asyncio.open_connection(self.host, self.port)
        resp = _Response()
        parser = resp.parser = httptools.HttpResponseParser(resp)
        try:
            writer.write(raw)
            await writer.drain()
            while not resp.complete:
                data = await reader.read(65536)
                if not data:
                    raise ConnectionResetError("the server closed the connection before answering")
                parser.feed_data(data)
        except BaseException:
            writer.close()
            raise
        if resp.keep_alive:
            self._idle.append((reader, writer))
        else:
            writer.close()
        return parser.get_status_code(), resp.headers

    async def close(self) -> None:
        for _, writer in self._idle:
            writer.close()
        self._idle.clear()


async def _open_loop(
    call: Callable[[], Awaitable[tuple[str, str | None]]], rate_rps: float, seconds: float, seed: int
) -> list[Outcome]:
    """Poisson arrivals at `rate_rps` for `seconds`; every request runs to its answer (none is cut off)."""
    rng = np.random.default_rng(seed)
    outcomes: list[Outcome] = []

    async def one(due: float) -> None:
        sent = time.perf_counter()
        try:
            code, retry_after = await call()
        except (OSError, asyncio.IncompleteReadError) as exc:
            code, retry_after = type(exc).__name__, None  # counted as lost, not fatal
        outcomes.append(Outcome(due, sent, time.perf_counter(), code, retry_after))

    tasks: list[asyncio.Task[None]] = []
    start = time.perf_counter()
    due = start
    while True:
        due += rng.exponential(1.0 / rate_rps)
        if due >= start + seconds:
            break
        await asyncio.sleep(max(due - time.perf_counter(), 0.0))
        tasks.append(asyncio.create_task(one(due)))
    await asyncio.gather(*tasks)
    return outcomes


async def rest_overload(url: str, body: bytes, rate_rps: float, seconds: float, seed: int = 0) -> list[Outcome]:
    client = RawHttp(url)
    raw = client.request_bytes("/pora", body, {"content-type": "application/json"})

    async def call() -> tuple[str, str | None]:
        status, headers = await client.send(raw)
        ra = headers.get(b"retry-after")
        return str(status), None if ra is None else ra.decode()

    try:
        return await _open_loop(call, rate_rps, seconds, seed)
    finally:
        await client.close()


async def grpc_overload(
    target: str, msg: Any, rate_rps: float, seconds: float, seed: int = 0, channels: int = 8
) -> list[Outcome]:
    """Calls taken in turn by `channels` channels (connections), so they spread over the server's processes."""
    import grpc

    from service.contract.grpc_stubs import pora_pb2_grpc

    chans = [
        grpc.aio.insecure_channel(target, options=[("grpc.use_local_subchannel_pool", 1)]) for _ in range(channels)
    ]
    stubs = [pora_pb2_grpc.PoraServiceStub(ch) for ch in chans]
    turn = iter(range(1 << 62))

    async def call() -> tuple[str, str | None]:
        try:
            await stubs[next(turn) % channels].ScorePora(msg, timeout=60)
            return "OK", None
        except grpc.aio.AioRpcError as exc:
            meta = dict(exc.trailing_metadata() or ())
            ra = meta.get("retry-after")
            return str(exc.code().name), None if ra is None else str(ra)

    try:
        for ch in chans:  # connected before the clock starts: a connection's set-up is not an arrival's cost
            await ch.channel_ready()
        return await _open_loop(call, rate_rps, seconds, seed)
    finally:
        for ch in chans:
            await ch.close()


def _q(xs: list[float], p: float) -> float:
    return float(np.percentile(xs, p)) if xs else float("nan")


def summarize(outcomes: list[Outcome], warmup_s: float, one_client_p50_ms: float) -> dict[str, Any]:
    """The issue's figures: accepted p50 / p99 against 3 x the one-client p50, refusals and how fast, what was lost.

    Requests due in the first `warmup_s` (while the server's queue fills) are left out of the figures.
    """
    if not outcomes:
        return {"requests": 0}
    t0 = min(o.due for o in outcomes) + warmup_s
    kept = [o for o in outcomes if o.due >= t0]
    acc = [1e3 * (o.done - o.sent) for o in kept if o.code in ACCEPTED]
    ref = [1e3 * (o.done - o.sent) for o in kept if o.code in REFUSED]
    codes: dict[str, int] = {}
    for o in kept:
        codes[o.code] = codes.get(o.code, 0) + 1
    span = max(o.due for o in kept) - t0 if kept else 0.0
    p99 = _q(acc, 99)
    target = 3 * one_client_p50_ms
    return {
        "requests": len(kept),
        "offered_rps": len(kept) / span if span > 0 else float("nan"),
        "codes": codes,
        "accepted": len(acc),
        "accepted_rps": len(acc) / span if span > 0 else float("nan"),
        "accepted_p50_ms": _q(acc, 50),
        "accepted_p95_ms": _q(acc, 95),
        "accepted_p99_ms": p99,
        "accepted_max_ms": max(acc) if acc else float("nan"),
        "refused": len(ref),
        "refused_p50_ms": _q(ref, 50),
        "refused_p99_ms": _q(ref, 99),
        "refused_without_retry_after": sum(1 for o in kept if o.code in REFUSED and not o.retry_after),
        # Neither answered nor refused (a reset, a timeout, a 5xx): the "nothing accepted lost".
        "lost": sum(n for c, n in codes.items() if c not in ACCEPTED + REFUSED),
        "generator_lag_p99_ms": _q([1e3 * (o.sent - o.due) for o in kept], 99),
        "one_client_p50_ms": one_client_p50_ms,
        "target_p99_ms": target,
        "p99_over_target": p99 / target if target > 0 else float("nan"),  # NaN when no one-client p50 was measured
    }


async def capacity_rps(
    run: Callable[[float, float], Awaitable[list[Outcome]]], start_rps: float, seconds: float = 2.0
) -> tuple[float, list[dict[str, float]]]:
    """What the server answers per second when it has more than it can take: the accepted rate of an overload.

    `run(rate, seconds)` sends open-loop arrivals. Starting at `start_rps`, the rate doubles until at
    least half the arrivals are refused (the server is past its capacity); the accepted rate of that
    run is the capacity. The runs are returned too, so the calibration shows in the results.
    """
    rate = max(start_rps, 1.0)
    tried: list[dict[str, float]] = []
    for _ in range(5):
        outcomes = await run(rate, seconds)
        s = summarize(outcomes, 0.0, float("nan"))
        tried.append({"offered_rps": rate, "accepted_rps": s["accepted_rps"], "refused": s["refused"]})
        if s["refused"] >= 0.5 * s["requests"]:
            break
        rate *= 2
    return tried[-1]["accepted_rps"], tried
