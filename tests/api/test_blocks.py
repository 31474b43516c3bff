"""States as blocks (one tensor for a scene's tracks, one for a request's candidates) give the very numbers
the object and column forms give: in process (kinematic and the shipped learned model), over REST (base64 in
JSON, and the binary form), over gRPC (`raw_data`, built by our converter and by hand with the generated
classes), through the clients and `pora score`; bad blocks are refused naming the field, over both transports."""

from __future__ import annotations

import base64
import copy
import json
import math
import struct
from typing import Any

import grpc
import httpx
import numpy as np
import pytest

from service.api.model_loader import load_model
from service.cli.main import main
from service.contract import binary
from service.contract.grpc_stubs import pora_pb2 as pb
from service.contract.proto_convert import from_proto, request_from_proto, to_proto
from service.contract.schemas import (
    HeatmapsRequest,
    PoraRequest,
    PoraResponse,
    SurrogatesRequest,
    SurrogatesResponse,
    in_block_form,
)
from service.engine import Engine
from sim_client.clients import PoraClient, PoraGrpcClient
from tests.api.bodies import heatmaps_body, pora_body, surrogates_body
from tests.api.test_columns import _numbers, _with_gaps, as_columns

TRACK = ("t_s", "x", "y", "heading", "vx", "vy")
CANDIDATE = ("t_s", "x", "y", "vx", "vy", "heading")


def _rows(states: list[dict[str, Any]], names: tuple[str, ...]) -> list[list[float]]:
    return [[math.nan if s.get(n) is None else float(s[n]) for n in names] for s in states]


def _pack(rows: list[list[float]]) -> bytes:
    """Little-endian float64, a value at a time: the reference the blocks' bytes must equal."""
    return b"".join(struct.pack("<d", v) for row in rows for v in row)


def as_blocks(body: dict[str, Any], tracks: bool = True, candidates: bool = True) -> dict[str, Any]:
    """The JSON body with its tracks and/or candidates as base64 blocks, written by hand from the object form."""
    b = copy.deepcopy(body)
    if tracks:
        parts = b["scene"]["participants"]
        rows = [r for p in parts for r in _rows(p["track"], TRACK)]
        b["scene"]["tracks_block"] = {
            "ids": [p["id"] for p in parts],
            "lengths": [len(p["track"]) for p in parts],
            "data": base64.b64encode(_pack(rows)).decode(),
        }
        for p in parts:
            del p["track"]
    if candidates:
        cands = b.pop("candidates")
        rows = [r for c in cands for r in _rows(c["states"], CANDIDATE)]
        b["candidates_block"] = {
            "ids": [c["id"] for c in cands],
            "lengths": [len(c["states"]) for c in cands],
            "encoding": "base64-f64",
            "data": base64.b64encode(_pack(rows)).decode(),
        }
    return b


def test_blocks_give_the_same_numbers_in_process() -> None:
    engine = Engine()
    body = _with_gaps(pora_body(6))
    records = _numbers(engine.pora(PoraRequest.model_validate(body)))
    assert records["results"][0]["score"] > 0  # a scene where something is at stake
    for tracks, cands in ((True, True), (True, False), (False, True)):
        blk = as_blocks(body, tracks, cands)
        assert _numbers(engine.pora(PoraRequest.model_validate(blk))) == records
        mixed = as_columns(body, every=True)  # the rest of the request as columns: forms mix freely
        if tracks:
            mixed["scene"] = blk["scene"]
        if cands:
            mixed["candidates_block"] = blk["candidates_block"]
            del mixed["candidates"]
        assert _numbers(engine.pora(PoraRequest.model_validate(mixed))) == records
    sur = _with_gaps(surrogates_body(4))
    want = _numbers(engine.surrogates(SurrogatesRequest.model_validate(sur)))
    assert _numbers(engine.surrogates(SurrogatesRequest.model_validate(as_blocks(sur)))) == want
    # The conversion the clients use gives the blocks written by hand, bit for bit.
    converted = in_block_form(PoraRequest.model_validate(body))
    by_hand = PoraRequest.model_validate(as_blocks(body))
    assert converted.candidates == [] and converted.scene is not None and by_hand.scene is not None
    assert converted.candidates_block is not None and by_hand.candidates_block is not None
    assert converted.candidates_block.raw_bytes() == by_hand.candidates_block.raw_bytes()
    assert converted.scene.track_block().raw_bytes() == by_hand.scene.track_block().raw_bytes()


def test_blocks_give_the_same_heatmaps_from_the_learned_model() -> None:
    loaded = load_model("production")
    assert loaded.source == "model_store"  # the shipped model, whose features index the tracks
    body = _with_gaps(heatmaps_body())
    a = loaded.engine.heatmaps(HeatmapsRequest.model_validate(body))
    b = loaded.engine.heatmaps(HeatmapsRequest.model_validate(as_blocks(body, candidates=False)))
    assert (a.array() == b.array()).all() and a.array().max() > 0
    req = PoraRequest.model_validate(_with_gaps(pora_body(5)))
    assert _numbers(loaded.engine.pora(in_block_form(req))) == _numbers(loaded.engine.pora(req))


def _hand_made_proto(body: dict[str, Any]) -> pb.PoraRequest:
    """The block request built with the generated classes from the object form, independently of proto_convert."""
    scene = body["scene"]
    parts = scene["participants"]
    msg = pb.PoraRequest(request_id=body["request_id"])
    msg.scene.ego_id = scene["ego_id"]
    for p in parts:
        pm = msg.scene.participants.add(id=p["id"], type=p.get("type", "vehicle"))
        for k in ("length_m", "width_m"):
            if p.get(k) is not None:
                setattr(pm, k, p[k])
    for lane in scene["map"]["lanes"]:
        lm = msg.scene.map.lanes.add(id=lane["id"])
        for name in ("centerline", "left_boundary", "right_boundary"):
            for x, y in lane[name]:
                getattr(lm, name).add(x=x, y=y)
    for area in scene["map"]["drivable_areas"]:
        am = msg.scene.map.drivable_areas.add()
        for x, y in area["polygon"]:
            am.polygon.add(x=x, y=y)
    tracks = msg.scene.tracks_block
    tracks.ids.extend(p["id"] for p in parts)
    tracks.lengths.extend(len(p["track"]) for p in parts)
    tracks.raw_data = _pack([r for p in parts for r in _rows(p["track"], TRACK)])
    cands = body["candidates"]
    msg.candidates_block.ids.extend(c["id"] for c in cands)
    msg.candidates_block.lengths.extend(len(c["states"]) for c in cands)
    msg.candidates_block.raw_data = _pack([r for c in cands for r in _rows(c["states"], CANDIDATE)])
    return msg


def test_every_form_gives_the_same_numbers_on_a_real_server(server: Any, http: httpx.Client, stub: Any) -> None:
    """The pydantic forms (JSON objects, columns, base64 blocks, the binary form) and the proto forms (messages
    per state, packed columns, raw blocks by our converter and by hand) over loopback: one set of numbers."""
    body = _with_gaps(pora_body(5))
    want = _numbers(PoraResponse.model_validate_json(http.post("/pora", json=body).content))
    assert want["results"][0]["score"] > 0

    def rest(payload: dict[str, Any]) -> dict[str, Any]:
        r = http.post("/pora", json=payload)
        assert r.status_code == 200, r.text
        return _numbers(PoraResponse.model_validate_json(r.content))

    assert rest(as_columns(body, every=True)) == want
    assert rest(as_blocks(body)) == want
    assert rest(as_blocks(body, tracks=False)) == want
    content, headers = binary.raw_request(PoraRequest.model_validate(as_blocks(body)))
    assert headers["content-type"] == binary.CONTENT_TYPE
    r = http.post("/pora", content=content, headers=headers)
    assert r.status_code == 200, r.text
    assert _numbers(PoraResponse.model_validate_json(r.content)) == want

    def over_grpc(msg: pb.PoraRequest) -> dict[str, Any]:
        return _numbers(from_proto(stub.ScorePora(msg, timeout=30), PoraResponse))

    ours = to_proto(in_block_form(PoraRequest.model_validate(body)), pb.PoraRequest)
    assert ours.HasField("candidates_block") and not ours.candidates and ours.scene.HasField("tracks_block")
    hand = _hand_made_proto(body)
    assert ours.candidates_block == hand.candidates_block and ours.scene.tracks_block == hand.scene.tracks_block
    assert over_grpc(ours) == want
    assert over_grpc(hand) == want
    assert over_grpc(to_proto(PoraRequest.model_validate(body), pb.PoraRequest)) == want
    assert over_grpc(to_proto(PoraRequest.model_validate(as_columns(body, every=True)), pb.PoraRequest)) == want
    # The clients send the block form (REST: the binary form; gRPC: raw_data), and get the same numbers.
    assert server.ports is not None
    with PoraClient(server.ports.http_url) as c:
        assert _numbers(c.pora(PoraRequest.model_validate(body))) == want
        sur = SurrogatesRequest.model_validate(_with_gaps(surrogates_body(3)))
        rest_sur = _numbers(c.surrogates(sur))
    with PoraGrpcClient(server.ports.grpc_target) as g:
        assert _numbers(g.pora(PoraRequest.model_validate(body))) == want
        assert _numbers(g.surrogates(sur)) == rest_sur
    plain = _numbers(SurrogatesResponse.model_validate_json(http.post("/surrogates", json=sur.model_dump()).content))
    assert rest_sur == plain


def test_a_block_body_scores_offline_as_over_the_network(http: httpx.Client, tmp_path: Any, capsys: Any) -> None:
    blk = as_blocks(_with_gaps(pora_body(3)))
    f = tmp_path / "blocks.json"
    f.write_text(json.dumps(blk))
    assert main(["score", str(f), "--model", "kinematic"]) == 0
    offline = _numbers(PoraResponse.model_validate_json(capsys.readouterr().out))
    assert offline == _numbers(PoraResponse.model_validate_json(http.post("/pora", json=blk).content))


def _b64(rows: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(rows, dtype="<f8").tobytes()).decode()


def _set(body: dict[str, Any], where: str, key: str, value: Any) -> None:
    (body["scene"]["tracks_block"] if where == "tracks" else body["candidates_block"])[key] = value


def _rows_of(body: dict[str, Any], where: str) -> np.ndarray:
    blk = body["scene"]["tracks_block"] if where == "tracks" else body["candidates_block"]
    return np.frombuffer(base64.b64decode(blk["data"]), "<f8").reshape(-1, 6).copy()


def _bad_value(body: dict[str, Any], where: str, row: int, col: int, value: float) -> None:
    rows = _rows_of(body, where)
    rows[row, col] = value
    _set(body, where, "data", _b64(rows))


BAD = [
    # (what, change, field, words in the message)
    (
        "lengths not summing",
        lambda b: b["candidates_block"]["lengths"].__setitem__(0, 34),
        "candidates_block.lengths",
        "sum to",
    ),
    ("a length per id", lambda b: b["candidates_block"]["lengths"].pop(), "candidates_block.lengths", "one per id"),
    (
        "bytes not whole states",
        lambda b: _set(b, "c", "data", base64.b64encode(b"\0" * 47).decode()),
        "candidates_block.data",
        "whole number",
    ),
    ("not base64", lambda b: _set(b, "c", "data", "not base64!"), "candidates_block.data", "base64"),
    (
        "NaN where required",
        lambda b: _bad_value(b, "c", 40, 3, math.nan),
        "candidates_block.data",
        "candidate 'c1' (ids[1]), state 5: vx",
    ),
    (
        "infinity where optional",
        lambda b: _bad_value(b, "tracks", 3, 3, math.inf),
        "scene.tracks_block.data",
        "heading is inf",
    ),
    ("time going back", lambda b: _bad_value(b, "c", 2, 0, 0.0), "candidates_block.data", "strictly increasing"),
    (
        "ids mismatched",
        lambda b: b["scene"]["tracks_block"]["ids"].reverse(),
        "scene.tracks_block.ids",
        "participants' ids",
    ),
    ("ids repeated", lambda b: b["candidates_block"]["ids"].__setitem__(1, "c0"), "candidates_block.ids", "unique"),
    ("both forms", lambda b: b.__setitem__("candidates", pora_body(1)["candidates"]), "candidates", "not both"),
    (
        "a track too",
        lambda b: b["scene"]["participants"][1].__setitem__("track", pora_body(1)["scene"]["participants"][1]["track"]),
        "scene.participants[1].track",
        "not both",
    ),
    ("no track at all", lambda b: b["scene"].pop("tracks_block"), "scene.participants[0].track", "missing"),
    ("a raw block in plain JSON", lambda b: _set(b, "c", "encoding", "raw-f64"), "candidates_block.data", "raw bytes"),
]


@pytest.mark.parametrize(("what", "change", "field", "words"), BAD, ids=[b[0] for b in BAD])
def test_bad_blocks_are_422_naming_the_field(
    http: httpx.Client, what: str, change: Any, field: str, words: str
) -> None:
    body = as_blocks(pora_body(3))
    change(body)
    r = http.post("/pora", json=body)
    assert r.status_code == 422, r.text
    errors = r.json()["errors"]
    assert [e["field"] for e in errors][:1] == [field], errors
    assert words in errors[0]["message"], errors
    assert http.post("/pora", json=as_blocks(pora_body(3))).status_code == 200  # and the server goes on


def test_bad_binary_block_bodies_are_refused_naming_what_is_wrong(http: httpx.Client) -> None:
    req = PoraRequest.model_validate(as_blocks(pora_body(3)))
    content, headers = binary.raw_request(req)
    r = http.post("/pora", content=content[:-8], headers=headers)  # one double short: the last tensor's
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "candidates_block.data", r.text
    r = http.post("/pora", content=content + b"\0" * 48, headers=headers)  # a state more than the header says
    assert r.status_code == 400 and r.json()["errors"][0]["field"] == binary.HEADER_LENGTH, r.text
    assert http.post("/pora", content=content, headers=headers).status_code == 200


def test_bad_blocks_over_grpc_are_invalid_argument_naming_the_field(stub: Any) -> None:
    msg = to_proto(in_block_form(PoraRequest.model_validate(pora_body(3))), pb.PoraRequest)
    cases = [
        (lambda m: m.candidates_block.lengths.__setitem__(0, 1), "candidates_block.lengths"),
        (lambda m: setattr(m.candidates_block, "raw_data", m.candidates_block.raw_data[:-3]), "candidates_block.data"),
        (lambda m: m.scene.tracks_block.ids.__setitem__(0, "nobody"), "scene.tracks_block.ids"),
        (
            lambda m: setattr(m.scene.tracks_block, "raw_data", b"\0" * 8 * 6 * sum(m.scene.tracks_block.lengths)),
            "scene.tracks_block.data",
        ),
    ]
    for change, field in cases:
        bad = pb.PoraRequest()
        bad.CopyFrom(msg)
        change(bad)
        with pytest.raises(grpc.RpcError) as err:
            stub.ScorePora(bad, timeout=30)
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and field in err.value.details(), (
            field,
            err.value.details(),
        )
    assert stub.ScorePora(msg, timeout=30).results  # and the server goes on


def test_the_server_reads_a_block_as_one_view_over_its_bytes() -> None:
    msg = to_proto(in_block_form(PoraRequest.model_validate(pora_body(3))), pb.PoraRequest)
    req = request_from_proto(pb.PoraRequest.FromString(msg.SerializeToString()), PoraRequest)
    assert req.candidates_block is not None and req.candidates_block.data is None  # no copy kept in the body
    states = req.candidates_block.states()
    assert not states.flags.owndata and not states.flags.writeable  # a frombuffer view, no float per state


def test_blocks_and_heatmaps_share_one_binary_body_in_field_order(http: httpx.Client) -> None:
    """The binary form's tensors follow the header in the order the fields are declared (heatmaps, then the
    candidates block), whatever the order of the header's keys."""
    from tests.api.test_binary import _on_heatmaps

    body = _on_heatmaps(http, "base64-f32")
    want = _numbers(PoraResponse.model_validate_json(http.post("/pora", json=body).content))
    req = in_block_form(PoraRequest.model_validate(body))
    assert req.candidates_block is not None and req.heatmaps is not None
    content, headers = binary.raw_request(req)
    n = int(headers[binary.HEADER_LENGTH])
    header = json.loads(content[:n])
    assert list(header).index("heatmaps") < list(header).index("candidates_block")
    hm_bytes = len(req.heatmaps.as_raw().raw_bytes())
    assert len(content) - n == hm_bytes + len(req.candidates_block.raw_bytes())
    assert content[n + hm_bytes :] == req.candidates_block.raw_bytes()  # the heatmaps' bytes first
    reordered = json.dumps(dict(reversed(list(header.items())))).encode()
    for head in (content[:n], reordered):
        r = http.post("/pora", content=head + content[n:], headers={**headers, binary.HEADER_LENGTH: str(len(head))})
        assert r.status_code == 200, r.text
        assert _numbers(PoraResponse.model_validate_json(r.content)) == want
