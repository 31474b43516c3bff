"""One request, the same numbers: REST, gRPC, the in-process Engine and the offline `pora score`."""

from __future__ import annotations

import asyncio
import json

import httpx

from service.cli.main import main
from service.contract.grpc_stubs import pora_pb2 as pb
from service.contract.proto_convert import from_proto
from service.contract.schemas import PoraRequest, PoraResponse, SurrogatesRequest, SurrogatesResponse
from service.engine import Engine
from sim_client.clients import AsyncPoraClient, PoraClient, PoraGrpcClient
from tests.api.bodies import pora_body, surrogates_body
from tests.api.protobodies import to_message


def _numbers(resp: PoraResponse | SurrogatesResponse) -> dict:
    d = resp.model_dump()
    d.pop("timing_ms")
    return d


def test_pora_same_numbers_everywhere(server, stub, tmp_path, capsys) -> None:
    body = pora_body(5, request_id="same")
    engine = _numbers(Engine().pora(PoraRequest.model_validate(body)))
    rest = _numbers(PoraResponse.model_validate_json(httpx.post(f"{server.ports.http_url}/pora", json=body).content))
    raw_grpc = _numbers(from_proto(stub.ScorePora(to_message(body, pb.PoraRequest), timeout=30), PoraResponse))
    with PoraGrpcClient(server.ports.grpc_target) as g, PoraClient(server.ports.http_url) as h:
        via_grpc_client = _numbers(g.pora(PoraRequest.model_validate(body)))
        via_http_client = _numbers(h.pora(PoraRequest.model_validate(body)))
    f = tmp_path / "req.json"
    f.write_text(json.dumps(body))
    assert main(["score", str(f), "--model", "kinematic"]) == 0
    cli = _numbers(PoraResponse.model_validate_json(capsys.readouterr().out))
    assert engine["results"][0]["score"] > 0  # a scene where something is at stake
    assert rest == engine == raw_grpc == via_grpc_client == via_http_client == cli


def test_surrogates_same_numbers_rest_grpc_engine(server) -> None:
    body = surrogates_body(4)
    req = SurrogatesRequest.model_validate(body)
    engine = _numbers(Engine().surrogates(req))
    with PoraGrpcClient(server.ports.grpc_target) as g, PoraClient(server.ports.http_url) as h:
        assert _numbers(h.surrogates(req)) == engine == _numbers(g.surrogates(req))


def test_async_client_mirrors_the_sync_one(server) -> None:
    req = PoraRequest.model_validate(pora_body(2))

    async def go() -> dict:
        async with AsyncPoraClient(server.ports.http_url) as a:
            assert await a.ready()
            return _numbers(await a.pora(req))

    got = asyncio.run(go())
    with PoraClient(server.ports.http_url) as h:
        assert got == _numbers(h.pora(req))
