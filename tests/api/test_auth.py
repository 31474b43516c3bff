"""API keys on and off: REST (Bearer, X-API-Key) and gRPC (authorization metadata); health stays open."""

from __future__ import annotations

import grpc
import httpx
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from service.contract.grpc_stubs import pora_pb2 as pb
from service.contract.grpc_stubs import pora_pb2_grpc
from sim_client.clients import PoraError, PoraGrpcClient
from tests.api.bodies import pora_body
from tests.api.protobodies import to_message


def test_auth_off_needs_no_key(http: httpx.Client) -> None:
    assert http.post("/pora", json=pora_body(1)).status_code == 200


def test_auth_on(make_server, tmp_path) -> None:
    key_file = tmp_path / "keys"
    key_file.write_text("# planners\nfile-key-1\n")
    srv = make_server(api_keys="env-key-1,env-key-2", api_key_file=key_file)
    body = pora_body(1)
    with httpx.Client(base_url=srv.ports.http_url, timeout=30) as c:
        assert c.post("/pora", json=body).status_code == 401
        assert c.post("/pora", json=body, headers={"Authorization": "Bearer wrong"}).status_code == 401
        assert c.post("/pora", json=body, headers={"X-API-Key": "env-key-"}).status_code == 401  # a prefix is no key
        assert c.post("/pora", json=body, headers={"Authorization": "Bearer env-key-2"}).status_code == 200
        assert c.post("/pora", json=body, headers={"X-API-Key": "file-key-1"}).status_code == 200
        assert c.get("/models").status_code == 401 and c.get("/metrics").status_code == 401
        assert c.get("/healthz").status_code == 200 and c.get("/readyz").status_code == 200
        assert c.get("/openapi.json").status_code == 200

    msg = to_message(body, pb.PoraRequest)
    with grpc.insecure_channel(srv.ports.grpc_target) as ch:
        stub = pora_pb2_grpc.PoraServiceStub(ch)
        with pytest.raises(grpc.RpcError) as err:
            stub.ScorePora(msg, timeout=30)
        assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED
        with pytest.raises(grpc.RpcError) as err:
            list(stub.StreamScores(iter([pb.StreamFrame(frame_id=1, request=msg)]), timeout=30))
        assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED
        assert stub.ScorePora(msg, timeout=30, metadata=(("authorization", "Bearer file-key-1"),)).results
        health = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(service=""), timeout=5)
        assert health.status == health_pb2.HealthCheckResponse.SERVING
        refl = reflection_pb2_grpc.ServerReflectionStub(ch)
        listing = list(refl.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(list_services="")])))
        assert "pora.v1.PoraService" in {s.name for s in listing[0].list_services_response.service}
    with PoraGrpcClient(srv.ports.grpc_target, api_key="env-key-1") as g:
        assert g.pora(pora_body_model()).results
    with PoraGrpcClient(srv.ports.grpc_target, api_key="nope") as g, pytest.raises(PoraError) as perr:
        g.pora(pora_body_model())
    assert perr.value.status == "UNAUTHENTICATED"


def pora_body_model():
    from service.contract.schemas import PoraRequest

    return PoraRequest.model_validate(pora_body(1))
