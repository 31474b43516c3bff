"""Every RPC on a real grpc.aio server on loopback; health and reflection."""

from __future__ import annotations

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from service.contract.grpc_stubs import pora_pb2 as pb
from tests.api.bodies import heatmaps_body, pora_body, surrogates_body
from tests.api.protobodies import to_message


def test_score_pora(stub) -> None:
    reply = stub.ScorePora(to_message(pora_body(3, request_id="g1"), pb.PoraRequest), timeout=30)
    assert reply.request_id == "g1" and reply.model.name == "kinematic"
    assert [r.id for r in reply.results] == ["c0", "c1", "c2"] and len(reply.results[0].per_step) == 6
    assert reply.best in {"c0", "c1", "c2"} and "total" in reply.timing_ms


def test_surrogates(stub) -> None:
    reply = stub.ScoreSurrogates(to_message(surrogates_body(2), pb.SurrogatesRequest), timeout=30)
    assert len(reply.results) == 2 and reply.results[0].HasField("ttc2") and reply.results[0].HasField("density")


def test_predict_heatmaps_as_packed_floats(stub) -> None:
    reply = stub.PredictHeatmaps(to_message(heatmaps_body(steps=2), pb.HeatmapsRequest), timeout=30)
    assert (reply.rows, reply.cols, len(reply.times_s)) == (192, 192, 2)
    assert len(reply.data) == 2 * 192 * 192 and max(reply.data) > 0.5


def test_encode_is_failed_precondition(stub) -> None:
    with pytest.raises(grpc.RpcError) as err:
        stub.Encode(to_message(heatmaps_body(), pb.EncodeRequest), timeout=30)
    assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION


def test_health_and_reflection(server) -> None:
    with grpc.insecure_channel(server.ports.grpc_target) as ch:
        health = health_pb2_grpc.HealthStub(ch)
        for name in ("", "pora.v1.PoraService"):
            status = health.Check(health_pb2.HealthCheckRequest(service=name), timeout=5).status
            assert status == health_pb2.HealthCheckResponse.SERVING
        refl = reflection_pb2_grpc.ServerReflectionStub(ch)
        answers = list(refl.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(list_services="")])))
        names = {s.name for s in answers[0].list_services_response.service}
        assert {"pora.v1.PoraService", "grpc.health.v1.Health"} <= names


def test_stream_answers_every_frame_in_order(stub) -> None:
    frames = [
        pb.StreamFrame(frame_id=i, request=to_message(pora_body(2, request_id=f"f{i}"), pb.PoraRequest))
        for i in range(10)
    ]
    bad = to_message(pora_body(2), pb.PoraRequest)
    bad.candidates[0].states[0].x = float("nan")
    frames.insert(5, pb.StreamFrame(frame_id=100, request=bad))
    replies = list(stub.StreamScores(iter(frames), timeout=60))
    assert [r.frame_id for r in replies] == [f.frame_id for f in frames]
    assert replies[5].HasField("error") and replies[5].error.code == "INVALID_ARGUMENT"
    assert "candidates[0].states[0].x" in replies[5].error.message
    assert all(r.HasField("response") for i, r in enumerate(replies) if i != 5)
    assert [r.response.request_id for r in replies if r.HasField("response")] == [f"f{i}" for i in range(10)]
    assert all(not r.dropped_frame_ids for r in replies)
