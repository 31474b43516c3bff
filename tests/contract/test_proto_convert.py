"""`proto_convert` walks messages itself (json_format was too slow on planner requests); it must
build exactly the messages json_format builds, and read them back into equal bodies."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest
from google.protobuf import json_format
from google.protobuf.message import Message
from pydantic import BaseModel

from service.api.model_loader import load_model
from service.contract.grpc_stubs import pora_pb2 as pb
from service.contract.proto_convert import (
    Packed,
    _message_to_dict,
    from_proto,
    request_from_proto,
    to_proto,
)
from service.contract.schemas import (
    HeatmapSet,
    HeatmapsRequest,
    PoraRequest,
    PoraResponse,
    SurrogatesRequest,
    SurrogatesResponse,
    in_block_form,
)
from tests.api.bodies import heatmaps_body, pora_body, surrogates_body
from tests.api.protobodies import to_message
from tests.api.test_columns import as_columns


def _with_heatmaps() -> dict:
    body = pora_body(2)
    del body["scene"]
    arr = np.linspace(0.0, 1.0, 2 * 4 * 5, dtype=np.float32).reshape(2, 4, 5)
    hm = HeatmapSet.from_array(arr, times_s=[2.5, 3.0], resolution_m=0.5, x_min=-1.0, y_min=-1.0)
    body["heatmaps"] = hm.model_dump(mode="json")
    body["av"] = {"length_m": 4.8, "width_m": 1.9}
    body["participants"] = {"max_length_m": 4.6, "min_width_m": 1.9}
    return body


CASES: list[tuple[str, dict, type[BaseModel], type]] = [
    ("pora with a map", pora_body(3, params={"beta": 0.5, "weighting": "linear"}), PoraRequest, pb.PoraRequest),
    ("pora on heatmaps", _with_heatmaps(), PoraRequest, pb.PoraRequest),
    ("surrogates", surrogates_body(2, metrics=["ttc1", "density"]), SurrogatesRequest, pb.SurrogatesRequest),
    ("heatmaps", heatmaps_body(steps=3, grid={"rows": 64, "cols": 32}), HeatmapsRequest, pb.HeatmapsRequest),
]


@pytest.mark.parametrize(("name", "body", "model", "message"), CASES, ids=[c[0] for c in CASES])
def test_requests_match_json_format_both_ways(name: str, body: dict, model: type[BaseModel], message: type) -> None:
    parsed = model.model_validate(body)
    ours = to_proto(parsed, message)
    # Heatmaps go as raw float32 bytes (the fast form); the packed floats they replace are read too.
    reference = to_message(json.loads(parsed.model_dump_json(exclude_none=True)), message, raw_heatmaps=True)
    assert ours == reference
    # Compared as JSON: a heatmap set's decoded array (a private numpy attribute) defeats ==; the raw form's
    # set says raw-f32 and has no text, so its values are compared as arrays.
    packed = to_message(json.loads(parsed.model_dump_json(exclude_none=True)), message)
    assert request_from_proto(packed, model).model_dump_json() == parsed.model_dump_json()
    back = request_from_proto(reference, model)
    text = {"heatmaps": {"data", "encoding"}}
    assert back.model_dump_json(exclude=text) == parsed.model_dump_json(exclude=text)
    if isinstance(parsed, PoraRequest) and parsed.heatmaps is not None:
        assert isinstance(back, PoraRequest) and back.heatmaps is not None
        assert back.heatmaps.encoding == "raw-f32" and np.array_equal(back.heatmaps.array(), parsed.heatmaps.array())


def test_absent_optional_state_fields_stay_absent() -> None:
    body = pora_body(1)
    for state in body["scene"]["participants"][0]["track"]:
        state.pop("heading", None)
        state.pop("vx", None)
        state.pop("vy", None)
    parsed = PoraRequest.model_validate(body)
    msg = to_proto(parsed, pb.PoraRequest)
    assert not msg.scene.participants[0].track[0].HasField("vx")
    back = request_from_proto(msg, PoraRequest)
    assert back.scene is not None and "vx" not in back.scene.participants[0].track[0]
    assert back == parsed


def test_responses_match_json_format_both_ways() -> None:
    engine = load_model("kinematic").engine
    pora = engine.pora(PoraRequest.model_validate(pora_body(3)))
    surrogates = engine.surrogates(SurrogatesRequest.model_validate(surrogates_body(2)))
    for resp, message, model in (
        (pora, pb.PoraResponse, PoraResponse),
        (surrogates, pb.SurrogatesResponse, SurrogatesResponse),
    ):
        ours = to_proto(resp, message)
        reference = json_format.ParseDict(json.loads(resp.model_dump_json(exclude_none=True)), message())
        assert ours == reference
        assert from_proto(ours, model) == resp


def test_packed_columns_checked_at_once_build_what_validation_builds() -> None:
    """Where some sets are packed and others objects, the gRPC path checks the packed ones at once and builds their
    models unvalidated (`trusted`): the same instances model_construct makes, the same body full validation makes."""
    from service.contract.state_columns import CandidateColumns, TrackColumns
    from tests.api.test_columns import as_columns

    body = as_columns(pora_body(3))  # every other set packed
    parsed = PoraRequest.model_validate(body)
    back = request_from_proto(to_proto(parsed, pb.PoraRequest), PoraRequest)
    assert back.model_dump_json() == parsed.model_dump_json()  # arrays there, lists here: compare the JSON
    assert back.scene is not None and isinstance(back.scene.participants[0].track, TrackColumns)
    assert isinstance(back.candidates[1].states, CandidateColumns)
    cols = {"t_s": np.array([0.0, 0.5]), "x": np.array([1.0, 2.0]), "y": np.zeros(2)}
    cols |= {"vx": np.ones(2), "vy": np.zeros(2)}
    ours, theirs = CandidateColumns.trusted(cols), CandidateColumns.model_construct(**cols)
    assert ours.__dict__.keys() == theirs.__dict__.keys() and ours.model_fields_set == theirs.model_fields_set
    assert ours.__pydantic_extra__ == theirs.__pydantic_extra__
    assert ours.__pydantic_private__ == theirs.__pydantic_private__
    assert ours.model_dump_json() == theirs.model_dump_json() == CandidateColumns.model_validate(cols).model_dump_json()


@pytest.mark.parametrize("request_type", [PoraRequest, SurrogatesRequest])
def test_every_set_packed_is_read_as_the_block_form(request_type: type[PoraRequest | SurrogatesRequest]) -> None:
    """Every track and every candidate packed (with optional columns left out of some sets): the server reads
    the request the block form sends, the same blocks to the bit, checked by the block's rules."""
    from tests.api.test_columns import _with_gaps, as_columns

    body = pora_body(3) if request_type is PoraRequest else surrogates_body(2)
    body = as_columns(_with_gaps(body), every=True)
    body["scene"]["participants"][3]["track"].pop("heading", None)  # a column one set leaves out: NaN there
    parsed = request_type.model_validate(body)
    msg = to_proto(parsed, getattr(pb, request_type.__name__))
    assert msg.scene.participants[0].HasField("track_columns") and msg.candidates[0].HasField("states_columns")
    back = request_from_proto(msg, request_type)
    assert back.scene.tracks_block is not None and back.candidates_block is not None and not back.candidates
    assert all(p.track is None for p in back.scene.participants)
    expected = in_block_form(parsed)
    for got, want in (
        (back.scene.track_block(), expected.scene.track_block()),
        (back.candidate_block(), expected.candidate_block()),
    ):
        assert got.ids == want.ids and got.lengths == want.lengths
        assert np.array_equal(got.states(), want.states(), equal_nan=True)
    assert back.model_dump_json() == expected.model_dump_json()  # raw blocks: the values are not in the dump
    # What reads one track at a time sees the states it was sent.
    assert [dict(s) for s in back.scene.participants[3].track_states] == [
        dict(s) for s in parsed.scene.participants[3].track_states
    ]


@pytest.mark.parametrize(
    ("where", "column", "value", "field"),
    [
        ("track", "heading", float("inf"), "scene.participants[1].track.heading"),  # optional: NaN absent, inf not
        ("track", "x", float("nan"), "scene.participants[1].track.x"),
        ("states", "t_s", 0.0, "candidates[0].states"),  # timestamps no longer increasing
        ("track", "y", None, "scene.participants[1].track.y"),  # a required column left out
        ("states", "vx", None, "candidates[0].states.vx"),
    ],
)
def test_packed_columns_that_fail_a_check_are_named_by_full_validation(
    where: str, column: str, value: float | None, field: str
) -> None:
    from pydantic import ValidationError

    from service.contract.errors import field_errors
    from tests.api.test_columns import as_columns

    msg = to_proto(PoraRequest.model_validate(as_columns(pora_body(2), every=True)), pb.PoraRequest)
    target = msg.scene.participants[1].track_columns if where == "track" else msg.candidates[0].states_columns
    if value is None:
        target.ClearField(column)
    else:
        getattr(target, column)[-1] = value
    with pytest.raises(ValidationError) as err:
        request_from_proto(msg, PoraRequest)
    assert any(e["field"].startswith(field) for e in field_errors(err.value.errors()))


def _walk(msg: Message) -> dict[str, Any]:
    """The slow, plain reference for `_message_to_dict`: the rules field by field, from the descriptor."""
    out: dict[str, Any] = {}
    for fd in msg.DESCRIPTOR.fields:
        value = getattr(msg, fd.name)
        kind = fd.message_type.full_name if fd.message_type is not None else None
        if kind == "pora.v1.StateColumns":
            if msg.HasField(fd.name):
                out[fd.name.removesuffix("_columns")] = Packed(value.SerializeToString())  # read when stacked
        elif kind == "pora.v1.StateBlock":
            if msg.HasField(fd.name):
                out[fd.name] = {
                    "ids": list(value.ids),
                    "lengths": list(value.lengths),
                    "encoding": "raw-f64",
                    "data": value.raw_data,
                }
        elif fd.full_name == "pora.v1.Participant.track" and not value:
            pass  # left to the scene's tracks_block
        elif kind == "pora.v1.Point":
            if value or fd.name not in ("left_boundary", "right_boundary"):
                out[fd.name] = [[p.x, p.y] for p in value]
        elif fd.message_type is not None and fd.message_type.GetOptions().map_entry:
            out[fd.name] = dict(value)
        elif fd.is_repeated:
            out[fd.name] = [_walk(v) for v in value] if kind else list(value)
        elif fd.has_presence:
            if msg.HasField(fd.name):
                out[fd.name] = _walk(value) if kind else value
        else:
            out[fd.name] = value
    return out


def _plain(x: Any) -> Any:
    """Arrays as lists (and floats as they are) so that nested dicts compare with ==."""
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return ["nan" if v != v else v for v in x.tolist()]
    return x


def _every_form() -> list[Message]:
    body = pora_body(3, params={"beta": 0.5})
    body["scene"]["participants"][1]["track"][0].pop("vx")
    objects = PoraRequest.model_validate(body)
    columns = PoraRequest.model_validate(as_columns(body, every=True))
    engine = load_model("kinematic").engine
    return [
        to_proto(objects, pb.PoraRequest),
        to_proto(columns, pb.PoraRequest),
        to_proto(in_block_form(objects), pb.PoraRequest),
        to_proto(PoraRequest.model_validate(_with_heatmaps()), pb.PoraRequest),
        to_proto(SurrogatesRequest.model_validate(surrogates_body(2, metrics=["ttc1"])), pb.SurrogatesRequest),
        to_proto(HeatmapsRequest.model_validate(heatmaps_body(steps=3)), pb.HeatmapsRequest),
        to_proto(engine.pora(objects), pb.PoraResponse),
        to_proto(engine.surrogates(SurrogatesRequest.model_validate(surrogates_body(2))), pb.SurrogatesResponse),
        pb.PoraRequest(),  # nothing set: optional fields stay absent, repeated ones empty
    ]


def test_compiled_converters_give_what_the_field_by_field_walk_gives() -> None:
    msgs = _every_form()
    for msg in msgs:
        assert _plain(_message_to_dict(msg)) == _plain(_walk(msg)), type(msg).__name__
    # The forms really were exercised: columns, a block, a map's optional boundaries, a missing value.
    assert msgs[1].scene.participants[1].HasField("track_columns") and msgs[1].candidates[0].HasField("states_columns")
    assert msgs[2].scene.HasField("tracks_block") and msgs[2].HasField("candidates_block")
    assert "track" not in _message_to_dict(msgs[2].scene.participants[0])
    assert msgs[0].scene.map.lanes and "vx" not in _message_to_dict(msgs[0].scene.participants[1].track[0])


@pytest.mark.parametrize("layouts", ["alike", "lengths differ", "columns differ", "long", "unknown field"])
def test_packed_sets_stack_as_a_slow_loop_does(layouts: str) -> None:
    """`_stack_packed` (one reshape when every set has one layout, a join per column otherwise) against a loop
    over every state of every set; a column a set leaves out is NaN there."""
    from service.contract.proto_convert import _stack_packed, columns_to_proto, length_delimited
    from service.contract.state_columns import CandidateColumns

    rng = np.random.default_rng(7)
    sets: list[dict[str, np.ndarray]] = []
    for i in range(9):
        n = {"lengths differ": 5 + 7 * i, "long": 2100 + i}.get(layouts, 36)
        cols = {name: rng.normal(size=n) for name in ("t_s", "x", "y", "vx", "vy")}
        if layouts != "columns differ" or i % 3:
            cols["heading"] = rng.normal(size=n)
        sets.append(cols)
    packed = []
    for cols in sets:
        msg = pb.StateColumns()
        columns_to_proto(cols, msg)
        raw = msg.SerializeToString()
        if layouts == "unknown field":  # a field this schema does not know (a newer sender's), as long as a column
            raw = length_delimited(15, bytes(8 * len(cols["t_s"]))) + raw
        packed.append(Packed(raw))
    stacked = _stack_packed(packed, CandidateColumns)
    assert stacked is not None
    states, lengths = stacked
    expected = [
        [cols[c][k] if c in cols else np.nan for c in CandidateColumns.COLUMNS]
        for cols in sets
        for k in range(len(cols["t_s"]))
    ]
    assert lengths == [len(cols["t_s"]) for cols in sets]
    assert np.array_equal(states, np.array(expected), equal_nan=True)
    # A set without a required column, or with columns of two lengths, is left to the per-set validation.
    broken = pb.StateColumns()
    columns_to_proto({"t_s": [0.0, 1.0], "x": [0.0, 1.0], "y": [0.0, 0.0], "vx": [1.0, 1.0]}, broken)
    assert _stack_packed([*packed, Packed(broken.SerializeToString())], CandidateColumns) is None
    columns_to_proto({"vy": [0.0]}, broken)
    assert _stack_packed([*packed, Packed(broken.SerializeToString())], CandidateColumns) is None
