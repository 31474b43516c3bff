"""Server settings: `pora serve` flags override `PORA_*` environment variables override defaults."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from service.contract.limits import Limits

__all__ = ["Layout", "ServerSettings", "available_cpus"]


def available_cpus() -> int:
    """The CPUs this process may use: its affinity, capped by a cgroup CPU quota (a container's CPU limit).

    The quota as a container sees its own cgroup: v2's `cpu.max`, or v1's `cfs_quota_us / cfs_period_us`.
    """
    n = len(os.sched_getaffinity(0))
    quota = period = None
    try:
        q, per = Path("/sys/fs/cgroup/cpu.max").read_text().split()
        quota, period = (None if q == "max" else int(q)), int(per)
    except (OSError, ValueError):
        try:
            v1 = Path("/sys/fs/cgroup/cpu")
            q1 = int((v1 / "cpu.cfs_quota_us").read_text())
            quota, period = (q1 if q1 > 0 else None), int((v1 / "cpu.cfs_period_us").read_text())
        except (OSError, ValueError):
            pass
    if quota is not None and period:
        n = min(n, max(1, math.ceil(quota / period)))
    return n


@dataclass(frozen=True)
class Layout:
    """How `pora serve` spreads inference: `processes` server processes of `threads` torch threads each."""

    processes: int
    threads: int
    reason: str

    def describe(self) -> str:
        return f"threads x processes chosen: {self.threads} x {self.processes} ({self.reason})"


class ServerSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="PORA_", extra="ignore")

    host: str = "127.0.0.1"
    http_port: int = Field(default=8000, ge=0, le=65535)  # 0: pick a free port (tests)
    grpc_port: int = Field(default=50051, ge=0, le=65535)
    model: str = "production"  # production | NAME/VERSION | kinematic
    model_store: Path | None = None  # None: the repository's model_store/models
    max_batch: int = Field(default=8, ge=1)
    max_wait_ms: float = Field(default=2.0, ge=0)
    queue_size: int = Field(default=32, ge=1)  # with workers*max_batch running: ~40 in flight bounds latency
    # Admission by expected wait (service/api/wait_bound.py); 0 turns each off. With both, the smaller wins.
    max_queue_wait_ms: float = Field(default=0.0, ge=0)
    # In measured service times, counting what the running request has done (WaitBound.check). 0.5: an accepted
    # request waits at most about half a service time (the rest of the one in hand) and is answered in about
    # one and a half, whatever a service time is on this machine and model, which leaves the tail room under
    # the "accepted p99 <= 3 x the one-client p50"; 2 put the bound itself at three service times, so
    # the p99 was over by construction, and 1 measured about twice 0.5's p99 at 4x overload on the 2-core VM
    # (docs/server.md, "Overload bounded in time").
    queue_wait_factor: float = Field(default=0.5, ge=0)
    workers: int = Field(default=1, ge=1)  # inference threads; each runs torch with `threads` threads
    # Server processes forked after the model is loaded (`pora serve` only; service/api/processes.py) and torch
    # threads in each. None: chosen from the CPUs (`layout`): one single-thread process per CPU by default.
    processes: int | None = Field(default=None, ge=1)
    threads: int | None = Field(default=None, ge=1)  # torch threads; None: see `layout` (in-process: the CPUs)
    request_timeout_s: float = Field(default=30.0, gt=0)  # default per-request deadline
    api_keys: str = ""  # comma-separated; PORA_API_KEYS
    api_key_file: Path | None = None  # one key per line; '#' starts a comment
    tls_cert: Path | None = None  # gRPC TLS (both or neither)
    tls_key: Path | None = None
    drain_s: float = Field(default=0.0, ge=0)  # on SIGTERM, stay up NOT_SERVING this long before closing
    shutdown_grace_s: float = Field(default=30.0, gt=0)  # then give in-flight requests this long
    max_body_bytes: int = Field(default=Limits().max_body_bytes, gt=0)
    max_participants: int = Field(default=Limits().max_participants, gt=0)
    max_track_states: int = Field(default=Limits().max_track_states, gt=0)
    max_map_polylines: int = Field(default=Limits().max_map_polylines, gt=0)
    max_polyline_points: int = Field(default=Limits().max_polyline_points, gt=0)
    max_map_points: int = Field(default=Limits().max_map_points, gt=0)
    max_candidates: int = Field(default=Limits().max_candidates, gt=0)
    log_level: str = "info"
    # The event loop REST and gRPC share. uvloop (libuv): the loop's share of a request, its socket reads and
    # the inference thread's hand-back, cost less than asyncio's selector loop (docs/server.md, "The event loop").
    event_loop: Literal["uvloop", "asyncio"] = "uvloop"

    def layout(self) -> Layout:
        """Processes and torch threads: as given, else from the CPUs available.

        Neither given: one single-thread process per CPU. On the 2-core AMD EPYC VM that layout, 2 x 1,
        cost about one single-thread in-process call's CPU per request, where one process of two torch
        threads cost 7-14 times that on the busy machine (OpenMP's spinning), and it had the lowest
        one-client p50 there (docs/server.md, "Worker processes"). One given: the CPUs divided by it.
        """
        cpus = available_cpus()
        procs, threads = self.processes, self.threads
        if procs is None and threads is None:
            return Layout(cpus, 1, f"{cpus} CPU(s): one single-thread process per CPU, the layout measured best")
        if procs is None:
            assert threads is not None
            return Layout(max(1, cpus // threads), threads, f"--threads {threads} on {cpus} CPU(s)")
        if threads is None:
            return Layout(procs, max(1, cpus // procs), f"--processes {procs} on {cpus} CPU(s)")
        return Layout(procs, threads, "both given")

    def limits(self) -> Limits:
        return Limits(
            max_body_bytes=self.max_body_bytes,
            max_participants=self.max_participants,
            max_track_states=self.max_track_states,
            max_map_polylines=self.max_map_polylines,
            max_polyline_points=self.max_polyline_points,
            max_map_points=self.max_map_points,
            max_candidates=self.max_candidates,
        )
