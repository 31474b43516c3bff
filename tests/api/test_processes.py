"""`pora serve --processes 2` (real subprocesses, the shipped model): the same answers as one process, both
processes serving, a killed process restarted, /metrics across processes, SIGTERM ending every process."""

from __future__ import annotations

import asyncio
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import grpc
import httpx
import pytest
from prometheus_client.parser import text_string_to_metric_families

from service.api.server import BackgroundServer
from service.api.settings import ServerSettings
from service.contract.grpc_stubs import pora_pb2 as pb
from service.contract.grpc_stubs import pora_pb2_grpc
from service.contract.proto_convert import from_proto
from service.contract.schemas import PoraResponse
from tests.api.bodies import pora_body, slow_pora_body
from tests.api.protobodies import to_message

READY = re.compile(r"ready: REST on (http://\S+), gRPC on (\S+) ")
START_LIMIT_S = 300.0  # a limit on a hung start, not a speed check (the machine may be loaded)


@dataclass
class Service:
    proc: subprocess.Popen[str]
    url: str
    target: str
    log: list[str] = field(default_factory=list)

    def children(self) -> set[int]:
        out: set[int] = set()
        for task in Path(f"/proc/{self.proc.pid}/task").glob("*/children"):
            out |= {int(p) for p in task.read_text().split()}
        return out

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()


def start(*extra: str) -> Service:
    cmd = [sys.executable, "-m", "service.cli.main", "serve", "--http-port", "0", "--grpc-port", "0"]
    cmd += ["--processes", "2", "--threads", "1", "--queue-wait-factor", "0", *extra]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    assert proc.stderr is not None
    lines: list[str] = []
    found: list[tuple[str, str]] = []
    ready = threading.Event()

    def drain() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            lines.append(line)
            m = READY.search(line)
            if m and not found:
                found.append((m.group(1), m.group(2).rstrip(",")))
                ready.set()
        ready.set()

    threading.Thread(target=drain, daemon=True).start()
    if not ready.wait(START_LIMIT_S) or not found:
        proc.kill()
        raise AssertionError("pora serve --processes 2 did not get ready:\n" + "".join(lines[-30:]))
    return Service(proc, found[0][0], found[0][1], lines)


def per_process(url: str) -> dict[tuple[str, str], float]:
    """(pid, transport) -> requests that process answered, from /metrics."""
    out: dict[tuple[str, str], float] = {}
    for fam in text_string_to_metric_families(httpx.get(f"{url}/metrics", timeout=30).text):
        if fam.name == "pora_process_requests":
            for s in fam.samples:
                if s.name.endswith("_total"):
                    out[(s.labels["pid"], s.labels["transport"])] = s.value
    return out


def gauge(url: str, name: str) -> float:
    for fam in text_string_to_metric_families(httpx.get(f"{url}/metrics", timeout=30).text):
        if fam.name == name:
            return fam.samples[0].value
    raise AssertionError(f"{name} not in /metrics")


def _numbers(resp: PoraResponse) -> dict:
    d = resp.model_dump()
    d.pop("timing_ms")
    return d


def _rest_pora(url: str, body: dict) -> PoraResponse:
    # A new connection each call: the processes share one listener, so calls spread over them.
    r = httpx.post(f"{url}/pora", json=body, timeout=60, headers={"connection": "close"})
    assert r.status_code == 200, r.text
    return PoraResponse.model_validate_json(r.content)


def _grpc_pora(target: str, body: dict) -> PoraResponse:
    # Its own connection (no shared subchannel): the kernel spreads connections over the processes.
    with grpc.insecure_channel(target, options=[("grpc.use_local_subchannel_pool", 1)]) as ch:
        msg = pora_pb2_grpc.PoraServiceStub(ch).ScorePora(to_message(body, pb.PoraRequest), timeout=60)
    return from_proto(msg, PoraResponse)


@pytest.fixture(scope="module")
def service() -> Iterator[Service]:
    srv = start()  # the shipped model (production)
    yield srv
    srv.stop()


def test_same_answers_as_one_process(service: Service) -> None:
    body = pora_body(5, request_id="same")
    one = ServerSettings(http_port=0, grpc_port=0, threads=1, log_level="warning")  # production, one process
    with BackgroundServer(one) as single:
        assert single.ports is not None
        expected = _numbers(_rest_pora(single.ports.http_url, body))
        assert expected == _numbers(_grpc_pora(single.ports.grpc_target, body))
    assert expected["model"]["name"] != "kinematic"  # the learned model on both
    for _ in range(4):  # both processes, most likely; each answer to the bit
        assert _numbers(_rest_pora(service.url, body)) == expected
        assert _numbers(_grpc_pora(service.target, body)) == expected


def test_both_processes_serve_both_transports(service: Service) -> None:
    body = pora_body(2)
    children = {str(p) for p in service.children()}
    assert len(children) == 2
    for _ in range(60):
        _rest_pora(service.url, body)
        _grpc_pora(service.target, body)
        counts = per_process(service.url)
        served = {
            t: {pid for (pid, tr), n in counts.items() if tr == t and n > 0 and pid in children}
            for t in ("rest", "grpc")
        }
        if served["rest"] == children and served["grpc"] == children:
            break
    assert served == {"rest": children, "grpc": children}, counts
    assert gauge(service.url, "pora_ready") == 1.0


def test_a_killed_process_is_restarted_and_nothing_is_refused(service: Service) -> None:
    body = pora_body(2)
    before = service.children()
    victim = min(before)
    os.kill(victim, signal.SIGKILL)
    deadline = time.monotonic() + START_LIMIT_S
    answered = 0
    while time.monotonic() < deadline:
        # Served throughout by the other process (and the listener's queue), over both transports.
        _rest_pora(service.url, body)
        _grpc_pora(service.target, body)
        answered += 1
        now = service.children()
        if len(now) == 2 and victim not in now and any("restarting process" in line for line in service.log):
            new = (now - before).pop()
            if any(f"(pid {new}) ready" in line for line in service.log):
                break
        time.sleep(0.1)
    else:
        raise AssertionError("the killed process was not replaced:\n" + "".join(service.log[-20:]))
    assert answered >= 1
    assert httpx.get(f"{service.url}/readyz").status_code == 200
    assert gauge(service.url, "pora_ready") == 1.0  # the dead process' gauge is gone, the new one's is 1
    assert any(f"pid {victim}) exited with -9 while serving" in line for line in service.log)


def test_sigterm_ends_every_process_and_loses_nothing_in_flight() -> None:
    srv = start("--model", "kinematic", "--max-batch", "1", "--drain-s", "0.5")
    try:
        pids = srv.children()
        assert len(pids) == 2
        body = slow_pora_body()
        channels = [
            grpc.insecure_channel(srv.target, options=[("grpc.use_local_subchannel_pool", 1)]) for _ in range(4)
        ]
        calls = [
            pora_pb2_grpc.PoraServiceStub(ch).ScorePora.future(to_message(body, pb.PoraRequest), timeout=60)
            for ch in channels
        ]

        async def go() -> list[int]:
            # Six connections (limits) so the calls spread over both processes' accept loops.
            limits = httpx.Limits(max_connections=6, max_keepalive_connections=0)
            async with httpx.AsyncClient(base_url=srv.url, timeout=60, limits=limits) as c:
                rest = [asyncio.create_task(c.post("/pora", json=body)) for _ in range(6)]
                await asyncio.sleep(0.4)
                srv.proc.send_signal(signal.SIGTERM)
                return [(await t).status_code for t in rest]

        assert asyncio.run(go()) == [200] * 6
        assert all(f.result().results for f in calls)
        assert srv.proc.wait(timeout=120) == 0
        for ch in channels:
            ch.close()
        for pid in pids:
            assert not Path(f"/proc/{pid}").exists(), f"process {pid} outlived its parent"
        assert sum(" exited with 0" in line for line in srv.log) == 2
    finally:
        srv.stop()


def test_layout_rules(monkeypatch: pytest.MonkeyPatch) -> None:
    import service.api.settings as settings_mod

    monkeypatch.setattr(settings_mod, "available_cpus", lambda: 4)

    def layout(**kw: int) -> tuple[int, int]:
        got = ServerSettings(**kw).layout()
        return got.processes, got.threads

    assert layout() == (4, 1)  # one single-thread process per CPU
    assert layout(threads=2) == (2, 2)
    assert layout(processes=1) == (1, 4)  # one process: every CPU's thread, as before
    assert layout(processes=3, threads=3) == (3, 3)  # as given
    assert layout(threads=8) == (1, 8)
