"""Both event loops `pora serve --event-loop` offers serve REST and gRPC alike; uvloop is the default."""

from __future__ import annotations

import grpc
import httpx
import pytest
import uvloop

from service.api.settings import ServerSettings
from service.contract.grpc_stubs import pora_pb2 as pb
from service.contract.grpc_stubs import pora_pb2_grpc
from service.contract.proto_convert import to_proto
from service.contract.schemas import PoraRequest
from tests.api.bodies import pora_body
from tests.api.conftest import ServerFactory


def test_uvloop_is_the_default() -> None:
    assert ServerSettings().event_loop == "uvloop"


@pytest.mark.parametrize("loop", ["uvloop", "asyncio"])
def test_each_loop_serves_both_transports(make_server: ServerFactory, loop: str) -> None:
    srv = make_server(event_loop=loop)
    assert isinstance(srv._loop, uvloop.Loop) == (loop == "uvloop")
    with httpx.Client(base_url=srv.ports.http_url, timeout=30) as http:
        rest = http.post("/pora", json=pora_body())
        assert rest.status_code == 200, rest.text
    with grpc.insecure_channel(srv.ports.grpc_target) as channel:
        req = to_proto(PoraRequest.model_validate(pora_body()), pb.PoraRequest)
        answer = pora_pb2_grpc.PoraServiceStub(channel).ScorePora(req, timeout=30)
    assert [r.score for r in answer.results] == pytest.approx([r["score"] for r in rest.json()["results"]], abs=1e-12)
