"""Every bad-input class of the foundation (the same cases `pora score` refuses) over REST and gRPC:
422 / INVALID_ARGUMENT naming the field, and the server goes on serving."""

from __future__ import annotations

import copy
import json
from typing import Any

import grpc
import httpx
import pytest

from service.contract.grpc_stubs import pora_pb2 as pb
from tests.api.bodies import pora_body
from tests.api.protobodies import to_message
from tests.cli.test_bad_input import _mutations, _scene_mutations, _valid

CASES: list[tuple[str, Any, str]] = [
    (name, (lambda mut: lambda: _mutated(_valid, mut))(mutate), field) for name, mutate, field in _mutations()
] + [
    (name, (lambda mk, mut: lambda: _mutated(mk, mut))(make, mutate), field)
    for name, make, mutate, field in _scene_mutations()
]
IDS = [c[0] for c in CASES]


def _mutated(make: Any, mutate: Any) -> dict[str, Any]:
    body = copy.deepcopy(make())
    mutate(body)
    return body


def _still_serving(server) -> None:
    assert httpx.get(f"{server.ports.http_url}/healthz").status_code == 200
    assert httpx.post(f"{server.ports.http_url}/pora", json=pora_body(1)).status_code == 200


@pytest.mark.parametrize(("name", "make", "field"), CASES, ids=IDS)
def test_rest_names_the_field(server, http: httpx.Client, name: str, make: Any, field: str) -> None:
    # json.dumps writes NaN/Infinity literals, as a careless client would; the server must refuse them cleanly.
    r = http.post("/pora", content=json.dumps(make()), headers={"content-type": "application/json"})
    assert r.status_code == 422, f"{name}: {r.status_code} {r.text}"
    body = r.json()
    assert body["code"] == "invalid_argument"
    named = [e["field"] for e in body["errors"]] + [body.get("limit") or ""]
    assert any(field in f for f in named) or field in body["message"], f"{name}: {body}"
    _still_serving(server)


@pytest.mark.parametrize(("name", "make", "field"), CASES, ids=IDS)
def test_grpc_names_the_field(server, stub, name: str, make: Any, field: str) -> None:
    # gRPC carries heatmaps as packed floats, so "nested shape mismatch" arrives as a length mismatch.
    with pytest.raises(grpc.RpcError) as err:
        stub.ScorePora(to_message(make(), pb.PoraRequest), timeout=30)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT, name
    assert field in err.value.details(), f"{name}: {err.value.details()}"
    _still_serving(server)


def test_rest_malformed_json_and_wrong_types(http: httpx.Client) -> None:
    r = http.post("/pora", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "body"
    body = pora_body(1)
    body["scene"]["participants"][1]["track"][0]["x"] = "east"
    r = http.post("/pora", json=body)
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "scene.participants[1].track[0].x"
    r = http.post("/surrogates", json={**pora_body(1), "metrics": ["ttc9"]})
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "metrics[0]"


# A bad deadline header (under 1 ms, not a number) is a 400 naming it: tests/api/test_schemathesis.py.
