"""The clients take several server addresses and spread their calls round robin; a replica down costs no call.

Two real servers on loopback; what each one served is read from its own /metrics.
"""

from __future__ import annotations

import asyncio
import re

import httpx

from service.api.server import BackgroundServer
from service.contract.schemas import PoraRequest, PoraResponse
from sim_client.clients import AsyncPoraClient, PoraClient, PoraGrpcClient, Retry, addresses
from tests.api.bodies import pora_body


def _served(srv: BackgroundServer, transport: str, route: str) -> int:
    """How many `route` requests this server answered with success (its own Prometheus counter)."""
    assert srv.ports is not None
    text = httpx.get(f"{srv.ports.http_url}/metrics").text
    status = "200" if transport == "rest" else "OK"
    pat = rf'pora_requests_total{{route="{re.escape(route)}",status="{status}",transport="{transport}"}} (\S+)'
    m = re.search(pat, text)
    return int(float(m.group(1))) if m else 0


def _scores(resp: PoraResponse) -> list[float]:
    return [r.score for r in resp.results]


def test_addresses_take_lists_and_commas() -> None:
    assert addresses("http://a:1") == ["http://a:1"]
    assert addresses(" http://a:1, http://b:2 ,") == ["http://a:1", "http://b:2"]
    assert addresses(["a:1", "b:2"]) == ["a:1", "b:2"]


def test_calls_alternate_over_two_servers_and_survive_one_going_down(make_server) -> None:
    a, b = make_server(), make_server()
    req = PoraRequest.model_validate(pora_body(2))
    urls = [a.ports.http_url, b.ports.http_url]
    retry = Retry(retries=4, base_s=0.01, max_s=0.05)
    with (
        PoraClient(urls, retry=retry, timeout_s=30) as rest,
        PoraGrpcClient(f"{a.ports.grpc_target},{b.ports.grpc_target}", retry=retry, timeout_s=30) as rpc,
    ):
        rest.wait_ready(30)
        answers = [rest.pora(req) for _ in range(6)]
        body = req.model_dump_json(exclude_none=True).encode()
        answers += [rest.start_json("/pora", body, PoraResponse).result() for _ in range(4)]
        grpc_answers = [rpc.pora(req) for _ in range(6)]
        assert (_served(a, "rest", "/pora"), _served(b, "rest", "/pora")) == (5, 5)
        assert (_served(a, "grpc", "ScorePora"), _served(b, "grpc", "ScorePora")) == (3, 3)
        # Both replicas serve the same model: the same numbers whichever answered.
        assert all(_scores(x) == _scores(answers[0]) for x in answers + grpc_answers)

        b.stop()
        # Every call still succeeds: the one that lands on the stopped replica is retried on the next.
        for _ in range(4):
            assert _scores(rest.pora(req)) == _scores(answers[0])
            assert _scores(rpc.pora(req)) == _scores(answers[0])
        assert _served(a, "rest", "/pora") == 9 and _served(a, "grpc", "ScorePora") == 7
        assert rest.not_ready() == [urls[1]]


def test_the_async_client_alternates_too(make_server) -> None:
    a, b = make_server(), make_server()
    req = PoraRequest.model_validate(pora_body(1))

    async def run() -> list[PoraResponse]:
        async with AsyncPoraClient(f"{a.ports.http_url},{b.ports.http_url}", timeout_s=30) as c:
            await c.wait_ready(30)
            return [await c.pora(req) for _ in range(4)]

    out = asyncio.run(run())
    assert len(out) == 4
    assert (_served(a, "rest", "/pora"), _served(b, "rest", "/pora")) == (2, 2)
