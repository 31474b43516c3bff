"""Prometheus metrics, one registry per server (so tests can run several servers in one process).

Under `pora serve --processes N` (N > 1) the parent sets `PROMETHEUS_MULTIPROC_DIR` before it
forks (service/api/processes.py): each process writes its values there and `/metrics`, whichever
process answers it, reports the whole service (counters and histograms summed over the processes,
the live processes' queue depths summed, `pora_ready` their minimum: 1 only when all are ready).
`pora_process_requests_total{pid,transport}` counts each process's own answers either way.
"""

from __future__ import annotations

import os

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.multiprocess import MultiProcessCollector

from service.api.inference import CoreStats

__all__ = ["LATENCY_BUCKETS_MS", "MULTIPROC_ENV", "ServerMetrics"]

MULTIPROC_ENV = "PROMETHEUS_MULTIPROC_DIR"

# Milliseconds: a 20 Hz planner needs answers well under 50 ms; the tail shows overload.
LATENCY_BUCKETS_MS = (
    0.5,
    1,
    2,
    5,
    10,
    20,
    30,
    50,
    75,
    100,
    150,
    200,
    300,
    500,
    750,
    1000,
    1500,
    2000,
    3000,
    5000,
    10000,
    30000,
)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64)


class ServerMetrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.multiprocess_dir = os.environ.get(MULTIPROC_ENV) or None
        self.pid = str(os.getpid())
        self.requests = Counter(
            "pora_requests",
            "Requests answered, by transport, route and status",
            ["transport", "route", "status"],
            registry=r,
        )
        self.latency_ms = Histogram(
            "pora_request_latency_ms",
            "Request latency in milliseconds, by transport, route and status (refusals are fast: keep them apart)",
            ["transport", "route", "status"],
            buckets=LATENCY_BUCKETS_MS,
            registry=r,
        )
        self.process_requests = Counter(
            "pora_process_requests",
            "Requests answered by each server process (pid), by transport",
            ["pid", "transport"],
            registry=r,
        )
        self.queue_depth = Gauge(
            "pora_queue_depth", "Jobs waiting in the inference queue", registry=r, multiprocess_mode="livesum"
        )
        self.batch_size = Histogram("pora_batch_size", "Jobs per inference batch", buckets=BATCH_BUCKETS, registry=r)
        self.rejected = Counter("pora_rejected", "Jobs refused or dropped, by reason", ["reason"], registry=r)
        self.stream_dropped = Counter("pora_stream_frames_dropped", "Stale stream frames skipped", registry=r)
        # A gauge of 1 with the labels: what an Info metric renders, and it works across processes (Info does not).
        self.model = Gauge(
            "pora_model_info",
            "The served model",
            ["name", "version", "source", "requested"],
            registry=r,
            multiprocess_mode="livemax",
        )
        self.ready = Gauge(
            "pora_ready",
            "1 once warmed up and serving (every live process, with several), 0 otherwise",
            registry=r,
            multiprocess_mode="livemin",
        )

    def core_stats(self) -> CoreStats:
        return CoreStats(
            on_queue_depth=self.queue_depth.set,
            on_batch=self.batch_size.observe,
            on_reject=lambda reason: self.rejected.labels(reason).inc(),
        )

    def set_model(self, name: str, version: str, source: str, requested: str) -> None:
        self.model.labels(name, version, source, requested).set(1)

    def observe(self, transport: str, route: str, status: str | int, ms: float) -> None:
        self.requests.labels(transport, route, str(status)).inc()
        self.latency_ms.labels(transport, route, str(status)).observe(ms)
        self.process_requests.labels(self.pid, transport).inc()

    def render(self) -> bytes:
        if self.multiprocess_dir is None:
            return generate_latest(self.registry)
        merged = CollectorRegistry()
        MultiProcessCollector(merged, path=self.multiprocess_dir)
        return generate_latest(merged)
