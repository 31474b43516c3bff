"""Conversion between the two halves of the contract: the pydantic bodies and the proto messages.

Part of the contract (it imports only `service.contract.schemas` and the generated stubs), so the
server and the clients convert the same way. Field for field the messages mirror the JSON
bodies, so one walk per direction, planned once per message type from its descriptor, does
what json_format would (the tests check against json_format) at a fraction of its cost on
a planner request's thousands of states. The shapes that differ: polylines (`[[x, y], ...]`
vs `repeated Point`) and heatmap data (base64 or nested JSON vs packed floats, copied as
numpy arrays, never as Python lists, or raw little-endian bytes in `raw_data`: float32 or float16,
read with one frombuffer), and states as columns (JSON `"track": {"t_s": [...]}`,
proto `StateColumns` in `track_columns`): packed doubles, read from the message's bytes with
`numpy.frombuffer` (where every set of a kind is packed, all at once into that kind's block) and
written from the arrays' bytes, never a Python object per state; and states as
one block (`tracks_block`, `candidates_block`: JSON's base64 `data` or binary-form bytes, proto's
`raw_data`), whose bytes go to the model as they are and are read with one `frombuffer`.
"""

from __future__ import annotations

import base64
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar, get_args

import numpy as np
from google.protobuf.descriptor import Descriptor
from google.protobuf.message import Message
from pydantic import BaseModel, ValidationError

from service.contract import schemas as s
from service.contract.grpc_stubs import pora_pb2 as pb
from service.contract.state_columns import CHECKED, CandidateColumns, StateColumns, TrackColumns

__all__ = [
    "Packed",
    "columns_from_proto",
    "columns_to_proto",
    "encode_varint",
    "from_proto",
    "heatmaps_response_from_proto",
    "heatmaps_response_to_proto",
    "length_delimited",
    "request_from_proto",
    "to_proto",
]

M = TypeVar("M", bound=BaseModel)
P = TypeVar("P", bound=Message)


@dataclass(frozen=True)
class _Field:
    name: str
    is_msg: bool
    is_map: bool
    repeated: bool
    presence: bool
    points: bool  # repeated Point: JSON [[x, y], ...]
    leaf: bool  # a message field whose type has scalar fields only (states, params, ...)
    columns: bool  # a StateColumns field `<name>_columns`: JSON's `<name>` given as columns
    block: bool  # a StateBlock field (tracks_block, candidates_block): its values as raw float64 bytes
    absent_when_empty: bool  # a repeated field whose emptiness means "not given" (a track left to the block)


@dataclass(frozen=True)
class _Plan:
    """How to walk one message type, worked out once from its descriptor."""

    fields: tuple[_Field, ...]
    names: frozenset[str]


_PLANS: dict[str, _Plan] = {}
_OPTIONAL_POLYLINES = ("left_boundary", "right_boundary")
_COLUMNS = "pora.v1.StateColumns"
_BLOCK = "pora.v1.StateBlock"
# A participant's `track` may be left out of the body (the tracks are in the scene's `tracks_block`); proto has
# no absent repeated field, so empty is absent here (an empty list would be refused as a list of no states).
_ABSENT_WHEN_EMPTY = {"pora.v1.Participant.track"}
_COLUMN_NUMBERS = {f.name: f.number for f in pb.StateColumns.DESCRIPTOR.fields}
_COLUMN_NAMES = {n: name for name, n in _COLUMN_NUMBERS.items()}


def _varint(buf: bytes, pos: int) -> tuple[int, int]:
    out = shift = 0
    while True:
        b = buf[pos]
        pos += 1
        out |= (b & 0x7F) << shift
        if b < 0x80:
            return out, pos
        shift += 7


def encode_varint(n: int) -> bytes:
    """n as a protobuf base-128 varint (tags and lengths on the wire)."""
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def length_delimited(field: int, payload: bytes) -> bytes:
    """A length-delimited field (wire type 2) on the wire: tag, length, the bytes."""
    return encode_varint((field << 3) | 2) + encode_varint(len(payload)) + payload


class Packed(bytes):
    """A StateColumns message's serialised bytes, as `_message_to_dict` hands packed columns on (read when stacked)."""

    __slots__ = ()


def _packed(msg: Message) -> Packed:
    return Packed(msg.SerializeToString())


def _scan(raw: bytes) -> dict[str, bytes]:
    """A serialised StateColumns -> {column: its packed doubles' bytes}, in the order the fields come.

    protobuf hands packed doubles out one Python float at a time; its wire format is the raw
    little-endian doubles behind a tag and a length, so a column is a slice of the message's bytes.
    Serialising re-encodes packed (proto3's rule for repeated doubles) whatever the sender used.
    """
    out: dict[str, bytes] = {}
    pos, end = 0, len(raw)
    while pos < end:
        # Tags are one byte (field numbers under 16) and lengths one or two (a column under 2 KiB) on the
        # common path, read inline: a request has ~600 columns.
        key = raw[pos]
        if key & 0x80:
            key, pos = _varint(raw, pos)
        else:
            pos += 1
        number, wire = key >> 3, key & 7
        if wire != 2:  # not length-delimited: only an unknown field could be; the schema has none
            raise ValueError(f"StateColumns: field {number} is not a packed column")
        size = raw[pos]
        if size < 0x80:
            pos += 1
        elif raw[pos + 1] < 0x80:  # 16 to 2,047 doubles: a track of 2 s at 10 Hz, a candidate of 3.5 s
            size = (size & 0x7F) | (raw[pos + 1] << 7)
            pos += 2
        else:
            size, pos = _varint(raw, pos)
        name = _COLUMN_NAMES.get(number)
        if name is not None:
            if size % 8:
                raise ValueError(f"StateColumns: column {name!r} has {size} bytes, not a whole number of doubles")
            out[name] = raw[pos : pos + size]
        pos += size
    return out


def columns_from_proto(msg: Message) -> dict[str, np.ndarray]:
    """A StateColumns message -> {column: float64 array}, each a `numpy.frombuffer` view over its packed bytes."""
    return _arrays(_scan(msg.SerializeToString()))


def _arrays(columns: dict[str, bytes]) -> dict[str, np.ndarray]:
    return {name: np.frombuffer(b, dtype="<f8") for name, b in columns.items()}


def _required(cls: type[StateColumns]) -> frozenset[str]:
    """The columns every set of `cls` must give."""
    return frozenset(cls.COLUMNS) - cls.OPTIONAL


def columns_to_proto(columns: dict[str, Any], target: Message) -> None:
    """{column: array or list} -> `target` (a StateColumns), from the arrays' bytes in one merge."""
    parts = []
    for name, values in columns.items():
        if values is None:
            continue
        number = _COLUMN_NUMBERS.get(name)
        if number is None:
            raise ValueError(f"{_COLUMNS} has no field {name!r}")
        data = np.asarray(values, dtype="<f8").tobytes()  # a JSON null (absent there) is NaN
        parts.append(length_delimited(number, data))
    target.SetInParent()
    target.MergeFromString(b"".join(parts))


_DIRECT: dict[str, bool] = {}


def _direct(desc: Descriptor) -> bool:
    """Whether the JSON shape of `desc` is exactly the message's (no polylines, columns or heatmaps inside)."""
    known = _DIRECT.get(desc.full_name)
    if known is None:
        _DIRECT[desc.full_name] = False  # a recursive type is taken the slow, general way
        known = all(
            f.message_type is None
            or f.message_type.GetOptions().map_entry
            or (
                not f.message_type.full_name.endswith(".Point")
                and f.message_type.full_name not in (_COLUMNS, _BLOCK)
                and f.message_type.full_name != "pora.v1.HeatmapSet"
                and _direct(f.message_type)
            )
            for f in desc.fields
        )
        _DIRECT[desc.full_name] = known
    return known


def _is_leaf(desc: Descriptor) -> bool:
    return all(f.message_type is None and not f.is_repeated for f in desc.fields)


def _plan(desc: Descriptor) -> _Plan:
    plan = _PLANS.get(desc.full_name)
    if plan is None:
        fields = []
        for f in desc.fields:
            is_msg = f.message_type is not None
            is_map = is_msg and f.message_type.GetOptions().map_entry
            repeated = bool(f.is_repeated)
            points = repeated and is_msg and f.message_type.full_name.endswith(".Point")
            leaf = is_msg and not is_map and _is_leaf(f.message_type)
            columns = is_msg and f.message_type.full_name == _COLUMNS and f.name.endswith("_columns")
            block = is_msg and f.message_type.full_name == _BLOCK
            fields.append(
                _Field(
                    f.name,
                    is_msg,
                    is_map,
                    repeated,
                    f.has_presence,
                    points,
                    leaf,
                    columns,
                    block,
                    f.full_name in _ABSENT_WHEN_EMPTY,
                )
            )
        plan = _Plan(fields=tuple(fields), names=frozenset(f.name for f in fields))
        _PLANS[desc.full_name] = plan
    return plan


def _compile_leaf(full_name: str, plain: tuple[str, ...], optional: tuple[str, ...]) -> Callable[[Message], dict]:
    """A converter for one scalar-only message type, written out as Python source once per type.

    A planner request carries thousands of such messages (track and candidate states); a function
    with the field names spelled out (one dict display, one HasField per optional field) converts
    each in about half the time of a generic loop over the fields. Names come from the compiled
    descriptor (identifiers by protobuf's rules), never from a request.
    """
    for name in plain + optional:
        if not name.isidentifier():
            raise ValueError(f"{full_name}: field name {name!r} is not an identifier")
    lines = ["def to_dict(m):", "    d = {" + ", ".join(f"{n!r}: m.{n}" for n in plain) + "}"]
    for n in optional:
        lines += [f"    if m.HasField({n!r}):", f"        d[{n!r}] = m.{n}"]
    lines.append("    return d")
    namespace: dict[str, Any] = {}
    exec(compile("\n".join(lines), f"<proto_convert {full_name}>", "exec"), namespace)
    fn: Callable[[Message], dict] = namespace["to_dict"]
    return fn


def _message_to_dict(msg: Message) -> dict[str, Any]:
    """Proto -> the JSON body's shape: every field without presence, present optional ones, Points as [x, y].

    Hand-rolled rather than json_format.MessageToDict, which is several times slower on the
    thousands of track and candidate states a planner request carries: one compiled converter
    per message type (`_compile_leaf`, `_compile_message`), so a message costs one call.
    """
    return _converter(msg.DESCRIPTOR)(msg)


_CONVERTERS: dict[str, Callable[[Message], dict[str, Any]]] = {}


def _converter(desc: Descriptor) -> Callable[[Message], dict[str, Any]]:
    fn = _CONVERTERS.get(desc.full_name)
    if fn is None:
        plan = _plan(desc)
        if _is_leaf(desc):
            # Fields without presence are always in the JSON shape; proto3 `optional` ones only when set.
            plain = tuple(f.name for f in plan.fields if not f.presence)
            optional = tuple(f.name for f in plan.fields if f.presence)
            fn = _compile_leaf(desc.full_name, plain, optional)
        else:
            fn = _compile_message(desc, plan)
        _CONVERTERS[desc.full_name] = fn
    return fn


def _compile_message(desc: Descriptor, plan: _Plan) -> Callable[[Message], dict[str, Any]]:
    """A converter for one message type with message, repeated or special fields, written out once.

    The same rules a walk over `plan.fields` would apply field by field (that walk is the reference
    in tests/contract/test_proto_convert.py), decided here once per type instead of once per message:
    a request's 32 participants each paid ~6 us for the walk's per-field branching (docs/server.md).
    Nested messages convert through `_converter`, looked up once per field, not once per element, and
    only when used, so recursive types compile too. Names come from the compiled descriptor.
    """
    lines = ["def to_dict(m):", "    d = {}"]
    namespace: dict[str, Any] = {"_converter": _converter, "_columns": _packed}
    for i, f in enumerate(plan.fields):
        n = f.name
        if not n.isidentifier():
            raise ValueError(f"{desc.full_name}: field name {n!r} is not an identifier")
        fd = desc.fields_by_name[n]
        if f.is_msg and not f.is_map:
            namespace[f"_T{i}"] = fd.message_type
        if f.columns:  # the states as columns: JSON's field of that name holds them
            lines += [f"    if m.HasField({n!r}):", f"        d[{n.removesuffix('_columns')!r}] = _columns(m.{n})"]
        elif f.block:  # the bytes as they came: one frombuffer at validation (schemas.StateBlock)
            lines += [
                f"    if m.HasField({n!r}):",
                f"        v = m.{n}",
                f"        d[{n!r}] = {{'ids': list(v.ids), 'lengths': list(v.lengths), "
                "'encoding': 'raw-f64', 'data': v.raw_data}",
            ]
        elif f.presence:
            value = f"_converter(_T{i})(m.{n})" if f.is_msg else f"m.{n}"
            lines += [f"    if m.HasField({n!r}):", f"        d[{n!r}] = {value}"]
        else:
            if f.points:
                value = "[[p.x, p.y] for p in v]"
            elif f.is_map:
                value = "dict(v)"
            elif f.repeated and f.is_msg:
                value = f"list(map(_converter(_T{i}), v)) if v else []"
            elif f.repeated:
                value = "list(v)"
            else:
                value = "v"
            # An empty boundary is an absent one; an empty `track` is one left to the block.
            skip_empty = f.absent_when_empty or (f.points and n in _OPTIONAL_POLYLINES)
            lines.append(f"    v = m.{n}")
            lines += ["    if v:", f"        d[{n!r}] = {value}"] if skip_empty else [f"    d[{n!r}] = {value}"]
    lines.append("    return d")
    exec(compile("\n".join(lines), f"<proto_convert {desc.full_name}>", "exec"), namespace)
    fn: Callable[[Message], dict[str, Any]] = namespace["to_dict"]
    return fn


def _fill(msg: Message, data: dict[str, Any]) -> None:
    """The JSON body's shape -> `msg`, in place: the inverse of `_message_to_dict` (None means absent).

    Replaces json_format.ParseDict, which costs tens of milliseconds on a planner request:
    scalar-only messages are added with one `add(**fields)` call each, done in C.
    """
    plan = _plan(msg.DESCRIPTOR)
    unknown = data.keys() - plan.names
    if unknown:
        raise ValueError(f"{msg.DESCRIPTOR.full_name} has no field(s) {sorted(unknown)}")
    for f in plan.fields:
        value = data.get(f.name)
        if value is None:
            continue
        if f.columns:
            continue  # filled from JSON's field of the other name, below
        if f.repeated and f.leaf and isinstance(value, dict):  # states given as columns
            columns_to_proto(value, getattr(msg, f"{f.name}_columns"))
        elif f.points:
            target = getattr(msg, f.name)
            for x, y in value:
                target.add(x=x, y=y)
        elif f.is_map:
            getattr(msg, f.name).update(value)
        elif f.repeated and f.is_msg:
            target = getattr(msg, f.name)
            for item in value:
                if f.leaf:
                    target.add(**item)  # model_dump(exclude_none=True) left no None inside
                else:
                    _fill(target.add(), item)
        elif f.repeated:
            getattr(msg, f.name).extend(value)
        elif f.is_msg:
            sub = getattr(msg, f.name)
            sub.SetInParent()  # present even when every field is at its default
            _fill(sub, value)
        else:
            setattr(msg, f.name, value)


def _f32_base64(values: Any) -> str:
    return base64.b64encode(np.asarray(values, dtype="<f4").tobytes()).decode("ascii")


def request_from_proto(msg: Message, model: type[M]) -> M:
    """A request message -> its pydantic body (raises pydantic.ValidationError like REST does)."""
    context: dict[str, Any] = {}
    data_msg = None
    if msg.DESCRIPTOR.fields_by_name.get("heatmaps") is not None and msg.HasField("heatmaps"):
        data_msg = msg.heatmaps
        light = type(msg)()
        light.CopyFrom(msg)
        light.heatmaps.ClearField("data")
        light.heatmaps.ClearField("raw_data")
        msg = light
    body = _message_to_dict(msg)
    if data_msg is not None:
        hm = body["heatmaps"]
        hm.pop("raw_data", None)
        hm.pop("data", None)  # an empty repeated field; the values are set below
        if data_msg.raw_data:
            # The fast form: the bytes as they came, read with one frombuffer at validation.
            hm["encoding"] = data_msg.encoding if data_msg.HasField("encoding") else "raw-f32"
            context[s.RAW_DATA] = data_msg.raw_data
        else:
            hm["data"] = _f32_base64(data_msg.data)
            hm["encoding"] = "base64-f32"
    if "metrics" in body and not body["metrics"]:
        del body["metrics"]  # empty repeated field: the JSON default (all metrics)
    # Packed columns come out of `_message_to_dict` as their bytes. Where every set of a kind is packed, they
    # are stacked into that kind's block, the request the block form would have sent; else read as arrays.
    restore = _packed_into_blocks(body, model)
    if _construct_columns(body):
        context[CHECKED] = True
    try:
        return model.model_validate(body, context=context or None)
    except ValidationError:
        if not restore:
            raise
    # Refused with the sets stacked: validate the sets as they came, so the error names the field the client
    # wrote (`candidates[3].states_columns`, not a row of a block it never sent).
    for undo in restore:
        undo()
    context.pop(CHECKED, None)
    if _construct_columns(body):
        context[CHECKED] = True
    return model.model_validate(body, context=context or None)


def _packed_into_blocks(body: dict[str, Any], model: type[BaseModel]) -> list[Callable[[], None]]:
    """A scene's tracks and a request's candidates, when every one of them came as packed columns, stacked
    into `tracks_block` / `candidates_block` in place: one array per kind, checked by the block's rules.

    Validating ~100 column sets one model at a time, and then stacking them for the engine, was most of a
    packed request's conversion; a block is checked with a few numpy calls over every set. Returns how to
    put each kind back as it came (for the error of a refused request).
    """
    restore: list[Callable[[], None]] = []
    scene = body.get("scene")
    if isinstance(scene, dict) and "tracks_block" not in scene:
        parts = scene.get("participants") or []
        tracks = [p.get("track") for p in parts]
        stacked = _stack_packed(tracks, TrackColumns) if parts else None
        if stacked is not None:
            for p in parts:
                del p["track"]
            scene["tracks_block"] = _block_body([p.get("id", "") for p in parts], *stacked)

            def undo_tracks(scene: dict[str, Any] = scene, parts: list = parts, tracks: list = tracks) -> None:
                del scene["tracks_block"]
                for p, t in zip(parts, tracks, strict=True):
                    p["track"] = t

            restore.append(undo_tracks)
    cands = body.get("candidates") or []
    if cands and "candidates_block" in model.model_fields and "candidates_block" not in body:
        states = [c.get("states") for c in cands]
        stacked = _stack_packed(states, CandidateColumns)
        if stacked is not None:
            body["candidates_block"] = _block_body([c.get("id", "") for c in cands], *stacked)
            body["candidates"] = []

            def undo_candidates(cands: list = cands) -> None:
                del body["candidates_block"]
                body["candidates"] = cands

            restore.append(undo_candidates)
    return restore


def _block_body(ids: list[str], states: np.ndarray, lengths: list[int]) -> dict[str, Any]:
    return {"ids": ids, "lengths": lengths, "encoding": "raw-f64", "data": states}


def _stack_packed(sets: list[Any], cls: type[StateColumns]) -> tuple[np.ndarray, list[int]] | None:
    """Packed column sets -> ([N, 6] float64 in `cls.COLUMNS` order, lengths); None unless every set is packed
    with its required columns, all of one length (else the sets validate one by one)."""
    if not sets or not all(isinstance(raw, Packed) for raw in sets):
        return None
    return _stack_alike(sets, cls) or _stack_each(sets, cls)


def _stack_alike(sets: list[Packed], cls: type[StateColumns]) -> tuple[np.ndarray, list[int]] | None:
    """The common case read at once: sets whose bytes have one layout (the same columns, the same length, so
    the same headers: a planner's candidates, tracks of one history). The bytes of all sets are then one
    [sets, columns, header + values] array; None where they are not."""
    size = len(sets[0])
    if any(len(raw) != size for raw in sets):
        return None
    first = _scan(sets[0])
    k = len(first)
    width = len(next(iter(first.values()), b""))
    if not width or size % k or any(len(b) != width for b in first.values()):
        return None
    if not _required(cls) <= first.keys():
        return None
    stride = size // k
    head = stride - width  # every column's tag and length, the same in every set
    # The first set is exactly its columns one after another (no field _scan skipped), so the others, whose
    # headers are checked equal to its own below, are laid out the same.
    heads = [encode_varint((_COLUMN_NUMBERS[name] << 3) | 2) + encode_varint(width) for name in first]
    rebuilt = b"".join(h + b for h, b in zip(heads, first.values(), strict=True))
    if any(len(h) != head for h in heads) or sets[0] != rebuilt:
        return None
    wire = np.frombuffer(b"".join(sets), dtype=np.uint8).reshape(len(sets), k, stride)
    if not (wire[:, :, :head] == wire[0, :, :head]).all():
        return None
    n = width // 8
    values = wire[:, :, head:]  # [sets, columns, 8 n] bytes
    out = np.empty((len(sets) * n, len(cls.COLUMNS)))
    order = list(first)
    for j, name in enumerate(cls.COLUMNS):
        if name in first:
            out[:, j] = np.ascontiguousarray(values[:, order.index(name), :]).view("<f8").reshape(-1)
        else:
            out[:, j] = math.nan  # an optional column no set gives: absent everywhere
    return out, [n] * len(sets)


def _stack_each(sets: list[Packed], cls: type[StateColumns]) -> tuple[np.ndarray, list[int]] | None:
    """Sets of different layouts: each set's columns found on its own, then joined column by column."""
    scanned = [_scan(raw) for raw in sets]
    required = _required(cls)
    lengths: list[int] = []
    for cols in scanned:
        # Every column of a set one size (`_scan` keeps only the schema's columns), the required ones there.
        if not required <= cols.keys() or len(set(map(len, cols.values()))) != 1:
            return None
        size = len(cols["t_s"])
        if not size:
            return None
        lengths.append(size // 8)
    out = np.empty((sum(lengths), len(cls.COLUMNS)))
    for j, name in enumerate(cls.COLUMNS):
        given = [cols.get(name) for cols in scanned]
        if not any(given):  # an optional column no set gives: absent everywhere
            out[:, j] = math.nan
            continue
        # Left out of some sets: absent at each of their states, NaN.
        parts = [b if b is not None else _nan_bytes(n) for b, n in zip(given, lengths, strict=True)]
        out[:, j] = np.frombuffer(b"".join(parts), dtype="<f8")
    return out, lengths


@functools.lru_cache(maxsize=64)
def _nan_bytes(n: int) -> bytes:
    return np.full(n, math.nan, dtype="<f8").tobytes()


def _construct_columns(body: dict[str, Any]) -> bool:
    """Every set of packed columns in `body` as its column model, checked all at once; or left as it was.

    Validating a planner request's ~100 column sets one model at a time cost more than everything
    else in its conversion. The checks a column set's validation makes (non-empty, equal lengths,
    required columns finite, no infinity in an optional one) are made here over all of them with a
    few numpy calls, and the models built without validation (`StateColumns.trusted`), which pydantic then takes as they
    are. Where any check fails nothing is replaced: the full validation finds the fault and names
    its field. Increasing timestamps are still checked by the owning model's validator. True when
    every set was replaced (and validation may skip the sets' own checks).
    """
    found: list[tuple[dict[str, Any], str, type[StateColumns]]] = []
    scene = body.get("scene")
    if isinstance(scene, dict):
        found += [
            (p, "track", TrackColumns)
            for p in scene.get("participants", ())
            if isinstance(p.get("track"), dict | Packed)
        ]
    found += [
        (c, "states", CandidateColumns)
        for c in body.get("candidates", ())
        if isinstance(c.get("states"), dict | Packed)
    ]
    if not found:
        return False
    for owner, key, _ in found:
        cols = owner[key]
        if isinstance(cols, Packed):
            owner[key] = _arrays(_scan(cols))  # packed columns, as the bytes came
    required: list[np.ndarray] = []
    optional: list[np.ndarray] = []
    for owner, key, cls in found:
        cols = owner[key]
        t = cols.get("t_s")
        if t is None or not len(t) or cols.keys() - cls.model_fields.keys():
            return False
        if _required(cls) - cols.keys():
            return False  # a required column left out: full validation names it (`trusted` would take the set)
        n = len(t)
        for name, col in cols.items():
            if len(col) != n:
                return False
            (optional if name in cls.OPTIONAL else required).append(col)
    if not math.isfinite(float(np.add.reduce(np.concatenate(required) * 0.0))):
        return False  # inf * 0 and NaN * 0 are NaN: some required value is not finite
    if optional and np.isinf(np.concatenate(optional)).any():
        return False
    for owner, key, cls in found:
        owner[key] = cls.trusted(owner[key])
    return True


def to_proto(body: BaseModel, message: type[P]) -> P:
    """A pydantic body -> its proto message (requests on the client, responses on the server)."""
    if isinstance(body, s.HeatmapsResponse):
        return heatmaps_response_to_proto(body)
    heatmaps = getattr(body, "heatmaps", None)
    exclude = {"heatmaps": {"data", "encoding"}} if isinstance(heatmaps, s.HeatmapSet) else None
    # Python mode (the same dict as JSON mode for this contract) with the columns kept as arrays.
    d = body.model_dump(exclude_none=True, exclude=exclude, context={"arrays": True})
    if d.get("encoding") not in s.RAW_ENCODINGS:
        d.pop("encoding", None)  # HeatmapsRequest.encoding: base64 or nested mean packed floats on gRPC
    if _direct(message.DESCRIPTOR):
        # The JSON shape is the message's own: its constructor builds the whole tree in C, nested dicts,
        # lists and maps included (a PoraResponse of 64 results: about a third of `_fill`'s time).
        return message(**d)
    out = message()
    _fill(out, d)
    if isinstance(heatmaps, s.HeatmapSet):
        # Always the fast form: raw bytes (float16 when the set is float16), never a float at a time.
        raw = heatmaps.as_raw()
        out.heatmaps.raw_data = raw.raw_bytes()
        out.heatmaps.encoding = raw.encoding
    return out


def _models_in(annotation: Any) -> list[type[BaseModel]]:
    """The pydantic models inside an annotation such as `Peak | None` or `list[CandidateResult]`."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    return [m for arg in get_args(annotation) for m in _models_in(arg)]


def _fill_nulls(data: Any, model: type[BaseModel]) -> Any:
    """Absent proto `optional` fields are JSON nulls: give required-but-nullable fields their None."""
    if isinstance(data, list):
        return [_fill_nulls(v, model) for v in data]
    if not isinstance(data, dict):
        return data
    for name, info in model.model_fields.items():
        if name not in data:
            if info.is_required() and type(None) in get_args(info.annotation):
                data[name] = None
            continue
        for sub in _models_in(info.annotation):
            data[name] = _fill_nulls(data[name], sub)
    return data


def from_proto(msg: Message, model: type[M]) -> M:
    """A response message -> its pydantic body (the client side)."""
    if model is s.HeatmapsResponse:
        return heatmaps_response_from_proto(msg)  # type: ignore[return-value]
    return model.model_validate(_fill_nulls(_message_to_dict(msg), model))


def heatmaps_response_to_proto(resp: s.HeatmapsResponse) -> pb.HeatmapsResponse:
    d = resp.model_dump(mode="json", exclude_none=True, exclude={"data", "encoding"})
    out = pb.HeatmapsResponse()
    _fill(out, d)
    if resp.encoding in s.RAW_ENCODINGS:  # asked for: the raw bytes
        out.raw_data = resp.raw_bytes()
        out.encoding = resp.encoding
    else:
        out.data.extend(resp.array().ravel())
    return out


def heatmaps_response_from_proto(msg: pb.HeatmapsResponse) -> s.HeatmapsResponse:
    light = pb.HeatmapsResponse()
    light.CopyFrom(msg)
    light.ClearField("data")
    light.ClearField("raw_data")
    d = _message_to_dict(light)
    d.pop("raw_data", None)
    d.pop("data", None)  # an empty repeated field; the values are set below
    if msg.raw_data:
        d["encoding"] = msg.encoding if msg.HasField("encoding") else "raw-f32"
        return s.HeatmapsResponse.model_validate(d, context={s.RAW_DATA: msg.raw_data})
    d["data"] = _f32_base64(msg.data)
    d["encoding"] = "base64-f32"
    return s.HeatmapsResponse.model_validate(d)
