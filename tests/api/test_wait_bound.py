"""Admission bounded by the expected wait: refused at once with Retry-After / RESOURCE_EXHAUSTED + retry-after."""

from __future__ import annotations

import asyncio
import logging
import time

import grpc
import httpx
import pytest

from service.api.wait_bound import Overloaded, WaitBound
from service.contract.grpc_stubs import pora_pb2 as pb
from service.contract.grpc_stubs import pora_pb2_grpc
from tests.api.bodies import pora_body, slow_pora_body
from tests.api.protobodies import to_message


def test_the_bound_in_service_times_and_in_ms() -> None:
    off = WaitBound(workers=1)
    off.observe(0.5)
    off.check(1000)  # off: never refuses
    b = WaitBound(workers=1, factor=2.0)
    b.check(5)  # nothing measured yet: no basis to refuse on
    b.observe(0.1)
    b.check(0)
    b.check(2)  # two ahead: about two service times of wait, at the limit
    with pytest.raises(Overloaded) as err:
        b.check(3)
    assert err.value.retry_after_s == pytest.approx(0.3) and WaitBound.retry_after_header(err.value) == "1"
    two = WaitBound(workers=2, factor=2.0)
    two.observe(0.1)
    two.check(4)  # two workers halve the wait
    ms = WaitBound(workers=1, max_wait_ms=150.0, factor=2.0)
    ms.observe(0.1)
    ms.check(1)
    with pytest.raises(Overloaded):
        ms.check(2)  # 200 ms > 150 ms: the smaller limit wins
    slow = WaitBound(workers=1, factor=1.0)
    slow.observe(2.5)
    with pytest.raises(Overloaded) as err:
        slow.check(2)
    assert WaitBound.retry_after_header(err.value) == "5"  # the expected wait, whole seconds rounded up
    slow.observe(0.5)
    assert slow.service_s == pytest.approx(2.5 + 0.2 * (0.5 - 2.5))  # an exponential average


def test_the_wait_counts_what_the_running_requests_have_done() -> None:
    b = WaitBound(workers=1, factor=2.0)
    b.observe(0.125)  # binary fractions, so "at the limit" is exact
    with pytest.raises(Overloaded):
        b.check(3, elapsed_s=0.0625)  # 0.375 s of work ahead, 0.0625 done: 0.3125 s > 0.25 s
    b.check(3, elapsed_s=0.125)  # 0.25 s left: at the limit
    half = WaitBound(workers=1, factor=0.5)
    half.observe(0.125)
    with pytest.raises(Overloaded) as err:
        half.check(1)  # the one ahead has just started: a whole service time of wait
    assert err.value.retry_after_s == pytest.approx(0.125)
    half.check(1, elapsed_s=0.0625)  # half done: half a service time left, at the limit
    assert half.expected_wait_s(1, elapsed_s=0.5) == 0.0  # never negative


async def _burst(url: str, n: int) -> list[tuple[int, float, str | None]]:
    body = slow_pora_body()
    async with httpx.AsyncClient(base_url=url, timeout=120) as c:

        async def one() -> tuple[int, float, str | None]:
            t0 = time.perf_counter()
            r = await c.post("/pora", json=body)
            return r.status_code, time.perf_counter() - t0, r.headers.get("retry-after")

        return await asyncio.gather(*[one() for _ in range(n)])


def test_a_server_refuses_what_would_wait_over_two_service_times(make_server) -> None:
    # The length bound (32 queued) would admit all twelve; the wait bound admits about three at once.
    srv = make_server(queue_size=32, max_batch=1, queue_wait_factor=2.0)
    assert httpx.post(f"{srv.ports.http_url}/pora", json=slow_pora_body(), timeout=120).status_code == 200
    results = asyncio.run(_burst(srv.ports.http_url, 12))
    codes = [c for c, _, _ in results]
    assert set(codes) <= {200, 429}, codes
    assert codes.count(429) >= 6 and codes.count(200) >= 3, codes
    assert all(ra is not None and int(ra) >= 1 for c, _, ra in results if c == 429)
    slowest_refusal = max(t for c, t, _ in results if c == 429)
    fastest_answer = min(t for c, t, _ in results if c == 200)
    assert slowest_refusal < fastest_answer, results  # refused at once, not after waiting
    # gRPC: the same bound, RESOURCE_EXHAUSTED with a retry-after in the trailing metadata.
    msg = to_message(slow_pora_body(), pb.PoraRequest)
    with grpc.insecure_channel(srv.ports.grpc_target) as ch:
        stub = pora_pb2_grpc.PoraServiceStub(ch)
        futures = [stub.ScorePora.future(msg, timeout=120) for _ in range(10)]
        refused = []
        for f in futures:
            try:
                f.result()
            except grpc.RpcError as exc:
                assert exc.code() == grpc.StatusCode.RESOURCE_EXHAUSTED, exc
                refused.append(dict(exc.trailing_metadata() or ()))
    assert len(refused) >= 5 and all(int(md["retry-after"]) >= 1 for md in refused), refused
    assert httpx.post(f"{srv.ports.http_url}/pora", json=pora_body(1)).status_code == 200  # and it serves on


def test_the_wait_bound_is_on_by_default_and_loses_nothing_it_accepts(make_server, caplog) -> None:
    """Default settings: the bound is half a measured service time (the warm-up's second), said at start-up;
    a burst far over it is partly refused at once (429 + Retry-After, RESOURCE_EXHAUSTED + retry-after) and
    every request it accepts is answered."""
    caplog.set_level(logging.INFO, logger="pora.server")
    srv = make_server()
    assert srv.runtime.wait.factor == 0.5 and srv.runtime.wait.service_s is not None
    said = [r.getMessage() for r in caplog.records if r.getMessage().startswith("admission:")]
    assert said and "0.5 x the service time" in said[0] and "ms now" in said[0], said
    results = asyncio.run(_burst(srv.ports.http_url, 16))
    codes = [c for c, _, _ in results]
    assert set(codes) <= {200, 429} and codes.count(429) >= 4 and codes.count(200) >= 1, codes
    assert all(int(ra) >= 1 for c, _, ra in results if c == 429 and ra is not None)
    assert all(ra is not None for c, _, ra in results if c == 429)
    msg = to_message(slow_pora_body(), pb.PoraRequest)
    with grpc.insecure_channel(srv.ports.grpc_target) as ch:
        stub = pora_pb2_grpc.PoraServiceStub(ch)
        futures = [stub.ScorePora.future(msg, timeout=120) for _ in range(12)]
        answered, refused = 0, 0
        for f in futures:
            try:
                assert len(f.result().results) == len(slow_pora_body()["candidates"])
                answered += 1
            except grpc.RpcError as exc:
                assert exc.code() == grpc.StatusCode.RESOURCE_EXHAUSTED, exc
                assert int(dict(exc.trailing_metadata() or ())["retry-after"]) >= 1
                refused += 1
    assert answered >= 1 and refused >= 4, (answered, refused)
