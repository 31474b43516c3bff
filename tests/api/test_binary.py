"""Heatmaps as raw bytes give the very numbers the text forms give: /heatmaps answers and /pora requests
on precomputed heatmaps, over REST (the binary form: a JSON header, then the bytes) and gRPC (`raw_data`),
float32 and float16, against base64, nested JSON and gRPC's packed floats; bad binary bodies are refused
naming what is wrong. Real servers on loopback."""

from __future__ import annotations

import json
from typing import Any

import grpc
import httpx
import numpy as np
import pytest

from service.api.server import BackgroundServer
from service.contract import binary
from service.contract.grpc_stubs import pora_pb2 as pb
from service.contract.proto_convert import from_proto, to_proto
from service.contract.schemas import HeatmapSet, HeatmapsRequest, HeatmapsResponse, PoraRequest, PoraResponse
from sim_client.clients import PoraClient, PoraGrpcClient
from tests.api.bodies import heatmaps_body, pora_body
from tests.api.protobodies import to_message


def _heatmaps(http: httpx.Client, encoding: str) -> HeatmapsResponse:
    r = http.post("/heatmaps", json={**heatmaps_body(), "encoding": encoding})
    assert r.status_code == 200, r.text
    if encoding.startswith("raw-"):
        assert r.headers["content-type"] == binary.CONTENT_TYPE
        return binary.parse(HeatmapsResponse, r.content, r.headers.get(binary.HEADER_LENGTH))
    return HeatmapsResponse.model_validate_json(r.content)


def test_heatmaps_answers_are_the_same_in_every_form(http: httpx.Client, stub: Any, server: BackgroundServer) -> None:
    assert server.ports is not None
    f32 = _heatmaps(http, "base64-f32").array()
    assert np.array_equal(_heatmaps(http, "raw-f32").array(), f32)
    assert np.array_equal(_heatmaps(http, "nested").array(), f32)
    # gRPC: packed floats (no encoding asked for: the old form stays) and raw bytes.
    req = HeatmapsRequest.model_validate(heatmaps_body())
    legacy = stub.PredictHeatmaps(to_proto(req, pb.HeatmapsRequest), timeout=30)
    assert legacy.data and not legacy.raw_data
    assert np.array_equal(from_proto(legacy, HeatmapsResponse).array(), f32)
    with PoraGrpcClient(server.ports.grpc_target) as g:
        assert np.array_equal(g.heatmaps(req).array(), f32)  # the client asks for raw-f32
        f16 = g.heatmaps(req.model_copy(update={"encoding": "raw-f16"})).array()
    with PoraClient(server.ports.http_url) as c:
        assert np.array_equal(c.heatmaps(req).array(), f32)
    # float16: the same values however they travel, and float32's rounded to half precision.
    assert np.array_equal(_heatmaps(http, "raw-f16").array(), _heatmaps(http, "base64-f16").array())
    assert np.array_equal(f16, _heatmaps(http, "base64-f16").array())
    assert np.array_equal(f16, f32.astype(np.float16).astype(np.float32))


def _on_heatmaps(http: httpx.Client, encoding: str) -> dict[str, Any]:
    """A /pora body on precomputed heatmaps (the server's own, for the scene), the set in `encoding`."""
    hm = _heatmaps(http, "base64-f32")
    body = pora_body(4)
    del body["scene"]
    text = HeatmapSet.from_array(
        hm.array(), times_s=hm.times_s, resolution_m=hm.resolution_m, x_min=hm.x_min, y_min=hm.y_min, frame=hm.frame
    )
    as_set = (
        text if encoding == "base64-f32" else HeatmapSet.from_array(text.array(), **_geometry(text), encoding=encoding)
    )  # type: ignore[arg-type]
    body["heatmaps"] = (
        json.loads(as_set.model_dump_json()) if encoding != "base64-f32" else text.model_dump(mode="json")
    )
    body |= {"av": {"length_m": 4.8, "width_m": 1.9}, "participants": {"max_length_m": 4.6, "min_width_m": 1.9}}
    return body


def _geometry(h: HeatmapSet) -> dict[str, Any]:
    return {"times_s": h.times_s, "resolution_m": h.resolution_m, "x_min": h.x_min, "y_min": h.y_min, "frame": h.frame}


def _scores(resp: PoraResponse) -> list[Any]:
    return [r.model_dump() for r in resp.results]


def test_pora_on_heatmaps_is_the_same_in_every_form(http: httpx.Client, stub: Any, server: BackgroundServer) -> None:
    assert server.ports is not None
    body = _on_heatmaps(http, "base64-f32")
    ref = _scores(PoraResponse.model_validate_json(http.post("/pora", json=body).content))
    assert any(r["score"] > 0 for r in ref)  # the candidates meet some occupancy: a comparison that can fail
    nested = _on_heatmaps(http, "nested")
    assert _scores(PoraResponse.model_validate_json(http.post("/pora", json=nested).content)) == ref
    req = PoraRequest.model_validate(body)
    # REST's binary form, by hand and through the client.
    content, headers = binary.raw_request(req)
    r = http.post("/pora", content=content, headers=headers)
    assert r.status_code == 200, r.text
    assert _scores(PoraResponse.model_validate_json(r.content)) == ref
    with PoraClient(server.ports.http_url) as c:
        assert _scores(c.pora(req)) == ref
    # gRPC: packed floats (the old form, built independently of our converter) and raw bytes (the client's).
    legacy = to_message(json.loads(req.model_dump_json(exclude_none=True)), pb.PoraRequest)
    assert legacy.heatmaps.data and not legacy.heatmaps.raw_data
    assert _scores(from_proto(stub.ScorePora(legacy, timeout=30), PoraResponse)) == ref
    msg = to_proto(req, pb.PoraRequest)
    assert msg.heatmaps.raw_data and not msg.heatmaps.data and msg.heatmaps.encoding == "raw-f32"
    with PoraGrpcClient(server.ports.grpc_target) as g:
        assert _scores(g.pora(req)) == ref
    # float16: base64 and raw bytes give the same scores.
    half = PoraRequest.model_validate(_on_heatmaps(http, "base64-f16"))
    ref16 = _scores(PoraResponse.model_validate_json(http.post("/pora", content=half.model_dump_json()).content))
    content, headers = binary.raw_request(half)
    assert headers[binary.HEADER_LENGTH] and b'"raw-f16"' in content[: int(headers[binary.HEADER_LENGTH])]
    assert (
        _scores(PoraResponse.model_validate_json(http.post("/pora", content=content, headers=headers).content)) == ref16
    )
    with PoraGrpcClient(server.ports.grpc_target) as g:
        assert _scores(g.pora(half)) == ref16


def _fields(r: httpx.Response) -> list[str]:
    return [e["field"] for e in r.json()["errors"]]


def test_bad_binary_bodies_are_refused_naming_what_is_wrong(http: httpx.Client, stub: Any) -> None:
    req = PoraRequest.model_validate(_on_heatmaps(http, "base64-f32"))
    content, headers = binary.raw_request(req)
    n = int(headers[binary.HEADER_LENGTH])
    octet = {"content-type": binary.CONTENT_TYPE}
    r = http.post("/pora", content=content, headers=octet)  # no header length
    assert r.status_code == 400 and _fields(r) == [binary.HEADER_LENGTH]
    r = http.post("/pora", content=content, headers={**octet, binary.HEADER_LENGTH: str(len(content) + 1)})
    assert r.status_code == 400 and _fields(r) == [binary.HEADER_LENGTH]
    r = http.post("/pora", content=content[:-4], headers=headers)  # one float32 short
    assert r.status_code == 422 and _fields(r) == ["heatmaps.data"]
    r = http.post("/pora", content=content[:n], headers=headers)  # a raw encoding without its bytes
    assert r.status_code == 422 and _fields(r) == ["heatmaps.data"]
    r = http.post("/pora", content=content[:n])  # ... or sent as plain JSON
    assert r.status_code == 422 and _fields(r) == ["heatmaps.data"]
    scene_only = json.dumps(pora_body(1)).encode()
    r = http.post(
        "/pora", content=scene_only + b"\0" * 8, headers={**octet, binary.HEADER_LENGTH: str(len(scene_only))}
    )
    assert r.status_code == 400 and _fields(r) == [binary.HEADER_LENGTH]  # bytes nothing carries
    r = http.post("/pora", content=scene_only, headers={**octet, binary.HEADER_LENGTH: str(len(scene_only))})
    assert r.status_code == 200  # a header alone is a JSON body in the binary form
    msg = to_proto(req, pb.PoraRequest)
    msg.heatmaps.raw_data = msg.heatmaps.raw_data[:-2]
    with pytest.raises(grpc.RpcError) as err:
        stub.ScorePora(msg, timeout=30)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "heatmaps.data" in (err.value.details() or "")
    assert http.post("/pora", json=pora_body(1)).status_code == 200  # and the server goes on serving


def test_the_clients_raw_calls_send_and_read_the_binary_form(http: httpx.Client, server: BackgroundServer) -> None:
    """`start_json` reads a binary answer, `start_binary` sends a binary body: the studies' path (sim_client/study)."""
    assert server.ports is not None
    scene = json.dumps(heatmaps_body()["scene"])
    with PoraClient(server.ports.http_url) as c:
        hm = c.post_json("/heatmaps", ('{"scene":' + scene + ',"encoding":"raw-f16"}').encode(), HeatmapsResponse)
        assert hm.encoding == "raw-f16" and hm.data is None
        assert np.array_equal(hm.array(), _heatmaps(http, "base64-f16").array())
        body = _on_heatmaps(http, "base64-f16")
        ref = _scores(PoraResponse.model_validate_json(http.post("/pora", json=body).content))
        del body["heatmaps"]
        head = (
            json.dumps(body)[:-1]
            + ',"heatmaps":'
            + hm.model_dump_json(exclude={"request_id", "model"}, exclude_none=True)
            + "}"
        )
        calls = [c.start_binary("/pora", head.encode(), hm.raw_bytes(), PoraResponse) for _ in range(3)]
        assert [_scores(call.result()) for call in calls] == [ref] * 3
