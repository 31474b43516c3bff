"""States as columns give the very numbers the object form gives: in process (kinematic and the
shipped learned model), over REST, over gRPC (packed doubles), and through `pora score`; bad
columns are refused naming the field, over both transports."""

from __future__ import annotations

import copy
import json
from typing import Any

import grpc
import httpx
import numpy as np
import pytest

from service.api.model_loader import load_model
from service.cli.main import main
from service.contract.grpc_stubs import pora_pb2 as pb
from service.contract.proto_convert import (
    columns_from_proto,
    columns_to_proto,
    from_proto,
    request_from_proto,
    to_proto,
)
from service.contract.schemas import HeatmapsRequest, PoraRequest, PoraResponse, SurrogatesRequest
from service.engine import Engine
from tests.api.bodies import heatmaps_body, pora_body, surrogates_body

TRACK = ("t_s", "x", "y", "heading", "vx", "vy")
CANDIDATE = ("t_s", "x", "y", "vx", "vy", "heading")


def _columns(states: list[dict[str, Any]], names: tuple[str, ...]) -> dict[str, list[Any]]:
    """The object form's states as columns; a column no state gives is left out, a partial one holds nulls."""
    out: dict[str, list[Any]] = {}
    for n in names:
        col = [s.get(n) for s in states]
        if any(v is not None for v in col):
            out[n] = col
    return out


def as_columns(body: dict[str, Any], every: bool = False) -> dict[str, Any]:
    """The body with its tracks and candidates as columns: all of them, or every other one (both forms mixed)."""
    b = copy.deepcopy(body)
    for i, p in enumerate(b.get("scene", {}).get("participants", [])):
        if every or i % 2 == 0:
            p["track"] = _columns(p["track"], TRACK)
    for i, c in enumerate(b.get("candidates", [])):
        if every or i % 2 == 1:
            c["states"] = _columns(c["states"], CANDIDATE)
    return b


def _with_gaps(body: dict[str, Any]) -> dict[str, Any]:
    """Optional values left out on some states, given as null on others: both become 'absent'."""
    b = copy.deepcopy(body)
    parts = b["scene"]["participants"]
    for s in parts[1]["track"]:
        s.pop("heading", None)
    for s in parts[2]["track"][::2]:
        s["vx"] = None
    return b


def _numbers(resp: Any) -> dict[str, Any]:
    d: dict[str, Any] = resp.model_dump()
    d.pop("timing_ms", None)
    return d


@pytest.mark.parametrize("every", [True, False], ids=["all-columns", "mixed"])
def test_columns_give_the_same_numbers_in_process(every: bool) -> None:
    engine = Engine()
    body = _with_gaps(pora_body(6))
    cols = as_columns(body, every)
    assert isinstance(cols["candidates"][1]["states"]["t_s"], list)
    records = _numbers(engine.pora(PoraRequest.model_validate(body)))
    assert records["results"][0]["score"] > 0  # a scene where something is at stake
    assert _numbers(engine.pora(PoraRequest.model_validate(cols))) == records
    sur = _with_gaps(surrogates_body(4))
    assert _numbers(engine.surrogates(SurrogatesRequest.model_validate(as_columns(sur, every)))) == _numbers(
        engine.surrogates(SurrogatesRequest.model_validate(sur))
    )


def test_columns_give_the_same_heatmaps_from_the_learned_model() -> None:
    loaded = load_model("production")
    assert loaded.source == "model_store"  # the shipped model, whose features index the tracks
    body = _with_gaps(heatmaps_body())
    a = loaded.engine.heatmaps(HeatmapsRequest.model_validate(body))
    b = loaded.engine.heatmaps(HeatmapsRequest.model_validate(as_columns(body, every=True)))
    assert (a.array() == b.array()).all() and a.array().max() > 0


def test_columns_over_rest_and_offline(http: httpx.Client, tmp_path, capsys) -> None:
    body = _with_gaps(pora_body(4))
    cols = as_columns(body)
    rest = _numbers(PoraResponse.model_validate_json(http.post("/pora", json=cols).content))
    assert rest == _numbers(PoraResponse.model_validate_json(http.post("/pora", json=body).content))
    f = tmp_path / "cols.json"
    f.write_text(json.dumps(cols))
    assert main(["score", str(f), "--model", "kinematic"]) == 0
    assert _numbers(PoraResponse.model_validate_json(capsys.readouterr().out)) == rest
    # The parsed body keeps the form it came in (the response does not depend on it).
    assert (
        PoraRequest.model_validate(cols).model_dump(exclude_none=True)["candidates"][1]["states"]
        == (cols["candidates"][1]["states"])
    )


@pytest.mark.parametrize(
    ("change", "field"),
    [
        (lambda t: t["x"].pop(), "scene.participants[0].track.x"),  # unequal lengths
        (lambda t: t["y"].__setitem__(1, "north"), "scene.participants[0].track.y[1]"),
        (lambda t: t["t_s"].__setitem__(2, t["t_s"][1]), "scene.participants[0].track"),  # not increasing
        (lambda t: t.__setitem__("speed", [1.0] * len(t["t_s"])), "scene.participants[0].track.speed"),
        (lambda t: t.pop("y"), "scene.participants[0].track.y"),
        (lambda t: [t[k].clear() for k in ("t_s", "x", "y")], "scene.participants[0].track.t_s"),
    ],
    ids=["unequal", "not-a-number", "not-increasing", "unknown-column", "missing-column", "empty"],
)
def test_bad_columns_are_422_naming_the_field(http: httpx.Client, change: Any, field: str) -> None:
    body = as_columns(pora_body(1), every=True)
    track = body["scene"]["participants"][0]["track"]
    track.pop("heading", None)  # so "unequal" and the others touch only the columns they name
    change(track)
    r = http.post("/pora", json=body)
    assert r.status_code == 422, r.text
    assert field in [e["field"] for e in r.json()["errors"]], r.json()
    assert http.post("/pora", json=as_columns(pora_body(1))).status_code == 200  # and the server goes on


def test_bad_candidate_columns_name_the_field(http: httpx.Client) -> None:
    body = as_columns(pora_body(2), every=True)
    body["candidates"][1]["states"]["vy"] = body["candidates"][1]["states"]["vy"][:-1]
    r = http.post("/pora", json=body)
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "candidates[1].states.vy", r.text
    del body["candidates"][1]["states"]["vy"]
    r = http.post("/pora", json=body)
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "candidates[1].states.vy", r.text


def test_columns_over_grpc_give_the_same_numbers(http: httpx.Client, stub) -> None:
    body = _with_gaps(pora_body(4))
    cols = as_columns(body)
    msg = to_proto(PoraRequest.model_validate(cols), pb.PoraRequest)
    assert msg.scene.participants[0].HasField("track_columns") and not msg.scene.participants[0].track
    assert msg.candidates[1].HasField("states_columns") and not msg.candidates[1].states
    over_grpc = _numbers(from_proto(stub.ScorePora(msg, timeout=30), PoraResponse))
    over_rest = _numbers(PoraResponse.model_validate_json(http.post("/pora", json=body).content))
    assert over_grpc == over_rest


def test_packed_columns_are_protobufs_own_encoding_and_read_as_views() -> None:
    """Our bytes for a StateColumns are the ones protobuf itself writes; read back, arrays over the message."""
    cols = {"t_s": [0.0, 0.1, 0.2], "x": [1.0, 2.5, -3.0], "y": [0.0, 0.0, 1e-300], "vx": [1.0, float("nan"), 2.0]}
    ours = pb.StateColumns()
    columns_to_proto(cols, ours)
    theirs = pb.StateColumns(t_s=cols["t_s"], x=cols["x"], y=cols["y"], vx=cols["vx"])
    assert ours.SerializeToString() == theirs.SerializeToString()
    back = columns_from_proto(pb.StateColumns.FromString(theirs.SerializeToString()))
    assert set(back) == {"t_s", "x", "y", "vx"}
    assert all(not a.flags.owndata for a in back.values())  # views, no copy and no float per state
    assert back["x"].tolist() == cols["x"] and np.isnan(back["vx"][1])
    # On the server, with the sets mixed, a packed set's columns are those arrays (validated whole, in C) ...
    req = request_from_proto(
        to_proto(PoraRequest.model_validate(as_columns(pora_body(2))), pb.PoraRequest), PoraRequest
    )
    x = req.candidates[1].states.x
    assert isinstance(x, np.ndarray) and not x.flags.owndata
    # ... and with every set packed, they are stacked into the blocks, one array per kind.
    req = request_from_proto(
        to_proto(PoraRequest.model_validate(as_columns(pora_body(1), True)), pb.PoraRequest), PoraRequest
    )
    assert req.candidates_block is not None and req.scene is not None and req.scene.tracks_block is not None


def test_packed_columns_refuse_what_json_refuses(stub) -> None:
    body = as_columns(pora_body(1), every=True)
    msg = to_proto(PoraRequest.model_validate(body), pb.PoraRequest)
    c = msg.candidates[0].states_columns
    c.vx[3] = float("nan")  # NaN in a required column
    with pytest.raises(grpc.RpcError) as err:
        stub.ScorePora(msg, timeout=30)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "candidates[0].states.vx" in err.value.details()
    del c.vy[-1]  # unequal lengths
    c.vx[3] = 1.0
    with pytest.raises(grpc.RpcError) as err:
        stub.ScorePora(msg, timeout=30)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "candidates[0].states.vy" in err.value.details()
