"""The collector gate: the cyclic collector off while requests are in flight, always restored after."""

from __future__ import annotations

import gc
import time
from collections.abc import Iterator

import grpc
import httpx
import pytest

from service.api.collector import CollectorGate, collector_paused
from service.api.server import BackgroundServer
from service.contract.grpc_stubs import pora_pb2, pora_pb2_grpc
from service.contract.proto_convert import to_proto
from tests.api.bodies import candidates, small_scene


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def collector_on() -> Iterator[None]:
    was = gc.isenabled()
    gc.enable()
    yield
    if was:
        gc.enable()
    else:
        gc.disable()


def test_off_while_requests_are_in_flight_and_on_when_none_is(collector_on: None) -> None:
    gate = CollectorGate()
    gate.enter()
    assert not gc.isenabled() and gate.holding
    gate.enter()  # overlapping requests share the hold
    gate.exit()
    assert not gc.isenabled()
    gate.exit()
    assert gc.isenabled() and not gate.holding and gate.live == 0


def test_sustained_overlap_gives_the_collector_back(collector_on: None) -> None:
    clock = Clock()
    gate = CollectorGate(max_hold_s=0.5, clock=clock)
    gate.enter()
    clock.t = 0.4
    gate.enter()
    gate.exit()
    assert not gc.isenabled()
    clock.t = 0.6  # never idle for longer than the bound: collect as usual from here
    gate.enter()
    assert gc.isenabled() and not gate.holding
    gate.exit()
    gate.exit()
    assert gc.isenabled() and gate.live == 0
    gate.enter()  # idle again: the next request holds it afresh
    assert not gc.isenabled()
    gate.exit()
    assert gc.isenabled()


def test_a_long_request_releases_on_exit_after_the_bound(collector_on: None) -> None:
    clock = Clock()
    gate = CollectorGate(max_hold_s=0.5, clock=clock)
    gate.enter()
    gate.enter()
    clock.t = 1.0
    gate.exit()  # one still in flight, but held too long
    assert gc.isenabled()
    gate.exit()
    assert gc.isenabled()


def test_never_undoes_someone_elses_disable(collector_on: None) -> None:
    gate = CollectorGate()
    gc.disable()
    gate.enter()
    assert not gate.holding
    gate.exit()
    assert not gc.isenabled()  # still theirs to turn back on
    gc.enable()
    assert collector_paused(gc.isenabled) is False
    assert gc.isenabled()


def test_the_server_restores_the_collector_after_every_kind_of_request(server: BackgroundServer) -> None:
    assert server.ports is not None and server.runtime is not None
    gc.enable()
    body = {"request_id": "gc", "scene": small_scene(), "candidates": candidates()}
    with httpx.Client(base_url=server.ports.http_url, timeout=30) as http:
        assert http.post("/pora", json=body).status_code == 200
        assert http.post("/pora", json={"scene": small_scene()}).status_code == 422
        assert http.post("/pora", content=b"{not json").status_code == 422
    from service.contract.schemas import PoraRequest

    msg = to_proto(PoraRequest.model_validate(body), pora_pb2.PoraRequest)
    with grpc.insecure_channel(server.ports.grpc_target) as channel:
        stub = pora_pb2_grpc.PoraServiceStub(channel)
        assert stub.ScorePora(msg, timeout=30).results
        with pytest.raises(grpc.RpcError) as err:
            stub.ScorePora(pora_pb2.PoraRequest(), timeout=30)
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    # gRPC lets go of a request once the RPC is over, just after the client has its reply.
    deadline = time.monotonic() + 5.0
    while server.runtime.gate.live and time.monotonic() < deadline:
        time.sleep(0.01)
    assert server.runtime.gate.live == 0
    assert gc.isenabled()


def test_a_grpc_call_that_runs_out_of_time_or_is_cancelled_still_lets_go(server: BackgroundServer) -> None:
    assert server.ports is not None and server.runtime is not None
    from service.contract.schemas import PoraRequest

    big = {"scene": small_scene(12), "candidates": candidates(32)}
    msg = to_proto(PoraRequest.model_validate(big), pora_pb2.PoraRequest)
    with grpc.insecure_channel(server.ports.grpc_target) as channel:
        stub = pora_pb2_grpc.PoraServiceStub(channel)
        with pytest.raises(grpc.RpcError) as err:
            stub.ScorePora(msg, timeout=0.001)
        assert err.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
        future = stub.ScorePora.future(msg, timeout=30)
        future.cancel()
        assert stub.ScorePora(msg, timeout=30).results  # and the server goes on serving
    deadline = time.monotonic() + 5.0
    while server.runtime.gate.live and time.monotonic() < deadline:
        time.sleep(0.01)
    assert server.runtime.gate.live == 0
    assert gc.isenabled()
