"""SIGTERM on `pora serve` (a real subprocess): NOT_SERVING first, in-flight requests all finish, exit 0."""

from __future__ import annotations

import asyncio
import os
import re
import signal
import subprocess
import sys
import time

import grpc
import httpx
from grpc_health.v1 import health_pb2, health_pb2_grpc

from service.contract.grpc_stubs import pora_pb2 as pb
from service.contract.grpc_stubs import pora_pb2_grpc
from tests.api.bodies import slow_pora_body
from tests.api.protobodies import to_message

READY = re.compile(r"ready: REST on (http://\S+), gRPC on (\S+) ")


def _start() -> tuple[subprocess.Popen[str], str, str]:
    cmd = [sys.executable, "-m", "service.cli.main", "serve", "--http-port", "0", "--grpc-port", "0"]
    cmd += ["--model", "kinematic", "--threads", "1", "--max-batch", "1", "--drain-s", "0.5"]
    cmd += ["--queue-wait-factor", "0"]  # all eight in flight at SIGTERM (the wait bound would refuse some)
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    assert proc.stderr is not None
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        m = READY.search(line)
        if m:
            return proc, m.group(1), m.group(2).rstrip(",")
        assert line or proc.poll() is None, "the server exited before it was ready"
    raise AssertionError("the server was not ready within 60 s")


def test_sigterm_finishes_in_flight_requests(tmp_path) -> None:
    proc, url, target = _start()
    try:
        body = slow_pora_body()
        channel = grpc.insecure_channel(target)
        stub = pora_pb2_grpc.PoraServiceStub(channel)
        health = health_pb2_grpc.HealthStub(channel)
        grpc_calls = [stub.ScorePora.future(to_message(body, pb.PoraRequest), timeout=60) for _ in range(3)]

        async def go() -> tuple[list[int], int, int]:
            async with httpx.AsyncClient(base_url=url, timeout=60) as c:
                rest = [asyncio.create_task(c.post("/pora", json=body)) for _ in range(5)]
                await asyncio.sleep(0.4)  # all eight sent and queued behind one another (~0.2 s each)
                proc.send_signal(signal.SIGTERM)
                await asyncio.sleep(0.2)
                ready = (await c.get("/readyz")).status_code  # still up (draining) but not ready
                status = health.Check(health_pb2.HealthCheckRequest(service=""), timeout=5).status
                return [(await t).status_code for t in rest], ready, status

        codes, ready, status = asyncio.run(go())
        assert codes == [200] * 5
        assert ready == 503 and status == health_pb2.HealthCheckResponse.NOT_SERVING
        assert all(f.result().results for f in grpc_calls)
        assert proc.wait(timeout=60) == 0
        channel.close()
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
