"""The clients survive a server restart: connection loss and UNAVAILABLE are retried with backoff."""

from __future__ import annotations

import socket
import threading
import time

from service.api.server import BackgroundServer
from service.contract.schemas import PoraRequest
from sim_client.clients import PoraClient, PoraGrpcClient, Retry
from tests.api.bodies import pora_body
from tests.api.conftest import settings


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_clients_survive_a_restart() -> None:
    http_port, grpc_port = _free_port(), _free_port()
    cfg = settings(http_port=http_port, grpc_port=grpc_port)
    req = PoraRequest.model_validate(pora_body(1))
    retry = Retry(retries=40, base_s=0.05, max_s=0.3)
    rest = PoraClient(f"http://127.0.0.1:{http_port}", retry=retry, timeout_s=10)
    rpc = PoraGrpcClient(f"127.0.0.1:{grpc_port}", retry=retry, timeout_s=10)
    try:
        with BackgroundServer(cfg):
            first = rest.pora(req), rpc.pora(req)
        # The server is gone; both clients keep retrying until it is back.
        got: dict[str, object] = {}
        calls = [
            threading.Thread(target=lambda: got.update(rest=rest.pora(req))),
            threading.Thread(target=lambda: got.update(rpc=rpc.pora(req))),
        ]
        for t in calls:
            t.start()
        time.sleep(0.8)
        assert not got  # nothing answered while the server was down
        with BackgroundServer(cfg):
            for t in calls:
                t.join(30)
        assert got["rest"].results == first[0].results and got["rpc"].results == first[1].results
    finally:
        rest.close()
        rpc.close()


def test_smoke_entry_point_scores_the_example_over_both_transports(server, capsys) -> None:
    from sim_client.clients import main

    code = main(["--url", server.ports.http_url, "--grpc", server.ports.grpc_target, "docs/examples/pora_request.json"])
    assert code == 0 and "REST and gRPC agree: True" in capsys.readouterr().out


def test_each_retry_waits_at_least_half_its_step() -> None:
    # Equal jitter: a retry budget rides out at least half the steps' sum, whatever the draws.
    retry = Retry(retries=8, base_s=0.25, max_s=4.0)
    steps = [min(4.0, 0.25 * 2**a) for a in range(8)]
    for _ in range(200):
        delays = [retry.delay(a) for a in range(8)]
        assert all(s / 2 <= d <= s for d, s in zip(delays, steps, strict=True))
        assert sum(delays) >= retry.min_total_s() == sum(steps) / 2 == 9.875
