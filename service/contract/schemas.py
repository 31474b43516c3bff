"""The REST contract: one set of pydantic models for every request and response body.

`pora score FILE`, `POST /pora` and the gRPC adapter all go through these models, so one
JSON file gives the same numbers everywhere. Field names follow SPEC sections 4, 5 and 8.
Validation here is static (types, finiteness, shapes, ordering); size limits are checked
separately (`service.contract.limits`) because they are configurable per deployment.
"""

from __future__ import annotations

import base64
import math
import operator
from collections.abc import Sequence
from typing import Annotated, Any, ClassVar, Literal, NotRequired, Self, TypeVar

import numpy as np
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Discriminator,
    Field,
    GetCoreSchemaHandler,
    PrivateAttr,
    SerializationInfo,
    Tag,
    ValidationInfo,
    field_validator,
    model_serializer,
    model_validator,
    with_config,
)
from pydantic_core import core_schema as cs
from typing_extensions import TypedDict  # pydantic refuses typing.TypedDict before Python 3.12

from service.contract import state_block
from service.contract.state_block import RawTensors
from service.contract.state_columns import CandidateColumns, TrackColumns, is_columns, states_form

__all__ = [
    "DEFAULT_FOOTPRINTS",
    "RAW_DATA",
    "RAW_ENCODINGS",
    "WEIGHTING_NAMES",
    "AVDimensions",
    "CalibrationEpisode",
    "CalibrationRequest",
    "CalibrationResponse",
    "Candidate",
    "CandidateBlock",
    "CandidateColumns",
    "CandidateResult",
    "CandidateState",
    "Crosswalk",
    "DensityValue",
    "DrivableArea",
    "EncodeRequest",
    "EncodeResponse",
    "Frame",
    "GridParams",
    "HeatmapEncoding",
    "HeatmapSet",
    "HeatmapsRequest",
    "HeatmapsResponse",
    "Lane",
    "MapData",
    "ModelInfo",
    "Participant",
    "ParticipantDimensions",
    "ParticipantType",
    "Peak",
    "PoraParams",
    "PoraRequest",
    "PoraResponse",
    "Scene",
    "StateBlock",
    "SurrogateMetric",
    "SurrogateResult",
    "SurrogatesRequest",
    "SurrogatesResponse",
    "TTCStatus",
    "TTCValue",
    "TrackBlock",
    "TrackColumns",
    "TrackState",
    "in_block_form",
]


def _integral(v: object) -> object:
    # JSON Schema's "integer" admits 2.0 but not "2" or true; pydantic's lax int admits all three, its
    # strict int refuses 2.0. This keeps lax (2.0 -> 2, 2.5 refused) without the string and bool forms.
    if isinstance(v, bool | str | bytes):
        raise ValueError("must be an integer")
    return v


def _integral_items(v: object) -> object:
    # `_integral` for every item of a list in one call (a block's lengths: one per set, ~100 a request);
    # a list of ints, the usual case, is passed on after one type test per item, in C.
    if isinstance(v, list) and not (all(map(int.__instancecheck__, v)) and not any(map(bool.__instancecheck__, v))):
        for x in v:
            _integral(x)
    return v


# Numbers are strict: a number, never the string "1.5" or the bool false that lax mode would turn into one,
# so the body the server accepts is exactly what the JSON schema in /openapi.json says (ints still pass).
Finite = Annotated[float, Field(allow_inf_nan=False, strict=True)]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False, strict=True)]
NonNegative = Annotated[float, Field(ge=0, allow_inf_nan=False, strict=True)]
Probability = Annotated[float, Field(ge=0, le=1, allow_inf_nan=False, strict=True)]
Count = Annotated[int, BeforeValidator(_integral)]
# The bounds before the validator: either other order (or `Count | None = Field(gt=0)`) makes pydantic write
# its own "gt"/"le" into the JSON schema instead of "exclusiveMinimum"/"maximum".
Steps = Annotated[int, Field(gt=0, le=50), BeforeValidator(_integral)]
Point = Annotated[list[Finite], Field(min_length=2, max_length=2)]

ParticipantType = Literal["vehicle", "bus", "truck", "motorcyclist", "cyclist", "pedestrian", "unknown"]
HeatmapEncoding = Literal["base64-f32", "base64-f16", "nested", "raw-f32", "raw-f16"]
# The values as raw little-endian bytes beside the JSON, not in it: REST's binary form (a JSON header, then
# the bytes: service/contract/binary.py), gRPC's `raw_data`. A validation context under RAW_DATA carries them.
RAW_ENCODINGS: tuple[str, ...] = ("raw-f32", "raw-f16")
RAW_DATA = "pora.raw_data"
SurrogateMetric = Literal["ttc1", "ttc2", "density"]
ALL_SURROGATES: tuple[SurrogateMetric, ...] = ("ttc1", "ttc2", "density")
TTCStatus = Literal["finite", "none", "overlapping", "undefined"]
Decision = Literal["continue", "abort", "brake"]

# length x width in metres (SPEC section 3), used where a participant gives none.
DEFAULT_FOOTPRINTS: dict[str, tuple[float, float]] = {
    "vehicle": (4.6, 1.9),
    "bus": (12.0, 2.6),
    "truck": (10.0, 2.6),
    "motorcyclist": (2.2, 0.8),
    "cyclist": (1.8, 0.7),
    "pedestrian": (0.6, 0.6),
    "unknown": (4.6, 1.9),
}


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, populate_by_name=True)


def _strictly_increasing(times: list[float], what: str) -> None:
    # Each pair compared in C (a request carries thousands of states); the loop only names the pair.
    if all(map(operator.lt, times, times[1:])):
        return
    for i in range(1, len(times)):
        if not times[i] > times[i - 1]:
            raise ValueError(
                f"{what} must be strictly increasing: t_s[{i}]={times[i]} follows t_s[{i - 1}]={times[i - 1]}"
            )


# ----------------------------------------------------------------------------- scene


# The states are TypedDicts, not models: a planner request carries thousands of them, and pydantic-core
# builds a validated dict in two thirds of the time of a model instance (and frees it in half): the
# /pora body parses in 2.5 instead of 3.5 ms. The JSON schema is the same object with the same fields;
# in Python a state is a plain dict, and an optional field left out is a missing key (`s.get("heading")`).
_STATE_CONFIG = ConfigDict(extra="forbid", allow_inf_nan=False)


@with_config(_STATE_CONFIG)
class TrackState(TypedDict):
    t_s: Finite
    x: Finite
    y: Finite
    heading: NotRequired[Finite | None]  # rad, CCW from +x; derived from positions when absent
    vx: NotRequired[Finite | None]  # m/s
    vy: NotRequired[Finite | None]  # m/s


# States as a list of objects ("records") or as columns (service/contract/state_columns.py). The tag picks
# the form from the JSON type, so an error names the field in the form given ("records"/"columns"
# are dropped from the error paths), never both forms' complaints at once.
TrackStates = Annotated[
    Annotated[list[TrackState], Field(min_length=1), Tag("records")] | Annotated[TrackColumns, Tag("columns")],
    Discriminator(states_form),
]


def _times(states: Any) -> list[float]:
    return states.times() if is_columns(states) else [s["t_s"] for s in states]


# ----------------------------------------------------------------------------- states as one block


def _block_data(v: Any) -> Any:
    # Python callers may hand the values over as they hold them: gRPC's raw_data bytes, or an array.
    if isinstance(v, str | bytes | bytearray | memoryview | np.ndarray):
        return v
    raise ValueError("must be a base64 string (or, from Python, raw bytes or a [states, 6] float64 array)")


class _BlockDataType:
    """A block's values: base64 text in JSON; from Python also raw bytes or an array (never serialised)."""

    @classmethod
    def __get_pydantic_core_schema__(cls, source: Any, handler: GetCoreSchemaHandler) -> cs.CoreSchema:
        return cs.json_or_python_schema(
            json_schema=cs.str_schema(strict=True),
            python_schema=cs.no_info_plain_validator_function(_block_data),
        )

    @classmethod
    def __get_pydantic_json_schema__(cls, core: cs.CoreSchema, handler: Any) -> dict[str, Any]:
        return {"type": "string", "contentEncoding": "base64"}


class StateBlock(_Model):
    """Every set of states (a scene's tracks, a request's candidates) in one [N, 6] float64 tensor.

    `ids[i]` owns `lengths[i]` states, the sets one after another, each state the 6 values of
    `COLUMNS` (little-endian float64, row-major; NaN in an optional column: absent). `encoding`
    `base64-f64` carries them in `data` (plain JSON); `raw-f64` beside the JSON (REST's binary form,
    gRPC's `raw_data`). Checked with a few numpy calls over all sets at once
    (service/contract/state_block.py), never a Python object per set or per state.
    """

    COLUMNS: ClassVar[tuple[str, ...]] = ()
    OPTIONAL: ClassVar[frozenset[str]] = frozenset()
    KIND: ClassVar[str] = "set"

    ids: list[Annotated[str, Field(min_length=1)]] = Field(min_length=1)
    lengths: Annotated[list[Annotated[int, Field(gt=0)]], BeforeValidator(_integral_items)] = Field(min_length=1)
    encoding: Literal["base64-f64", "raw-f64"] = "base64-f64"
    data: Annotated[Any, _BlockDataType] = None

    _states: np.ndarray | None = PrivateAttr(default=None)

    @model_validator(mode="after")
    def _decode_and_check(self, info: ValidationInfo) -> Self:
        if self._states is not None:
            return self  # an instance already checked (pydantic runs after-validators on instances too)
        if len(self.lengths) != len(self.ids):
            raise ValueError(f"lengths: {len(self.lengths)} lengths for {len(self.ids)} ids; give one per id")
        raw = info.context.get(RAW_DATA) if isinstance(info.context, dict) else None
        rows = sum(self.lengths)
        width = len(self.COLUMNS)
        data = self.data
        if self.encoding == "base64-f64":
            if not isinstance(data, str):
                raise ValueError("data: encoding 'base64-f64' needs the values as a base64 string")
            try:
                data = base64.b64decode(data, validate=True)
            except ValueError:
                raise ValueError("data: not valid base64") from None
        elif isinstance(data, str):
            raise ValueError("data: encoding 'raw-f64' carries the values as raw bytes beside the JSON, not in it")
        states = state_block.decode(data, width, rows, raw if isinstance(raw, RawTensors) else None)
        lengths = np.asarray(self.lengths, dtype=np.int64)
        state_block.check_states(states, lengths, self.ids, self.COLUMNS, self.OPTIONAL, self.KIND)
        self._states = states
        if self.encoding == "raw-f64":
            self.__dict__["data"] = None  # the bytes live on in `states()`; a dump carries none (as heatmaps)
        return self

    @model_serializer(mode="wrap")
    def _serialise(self, handler: Any, info: SerializationInfo) -> Any:
        # `context={"arrays": True}` (proto_convert): the values as gRPC's raw_data, whatever the encoding.
        if isinstance(info.context, dict) and info.context.get("arrays"):
            return {"ids": list(self.ids), "lengths": list(self.lengths), "raw_data": self.raw_bytes()}
        return handler(self)

    @classmethod
    def of(cls, ids: Sequence[str], lengths: Sequence[int] | np.ndarray, states: np.ndarray) -> Self:
        """A block from arrays (a client's, or the object and column forms' conversion), checked, `raw-f64`."""
        fields = {"ids": list(ids), "lengths": [int(n) for n in lengths], "encoding": "raw-f64", "data": states}
        return cls.model_validate(fields)

    def states(self) -> np.ndarray:
        """[sum(lengths), 6] float64 in `COLUMNS` order; NaN where an optional value is absent."""
        assert self._states is not None
        return self._states

    def raw_bytes(self) -> bytes:
        return np.ascontiguousarray(self.states(), dtype="<f8").tobytes()

    def as_raw(self) -> Self:
        """The same block with the values beside the JSON (`raw-f64`): REST's binary form, gRPC's raw_data."""
        if self.encoding == "raw-f64":
            return self
        out = self.model_copy(update={"encoding": "raw-f64", "data": None})
        out._states = self._states
        return out

    def as_base64(self) -> Self:
        """The same block with its values as base64 text in the JSON (a plain JSON body, `pora score FILE`)."""
        text = base64.b64encode(self.raw_bytes()).decode("ascii")
        out = self.model_copy(update={"encoding": "base64-f64", "data": text})
        out._states = self._states
        return out


class TrackBlock(StateBlock):
    """A scene's tracks as one block, in the order of its participants; `heading`, `vx`, `vy` optional."""

    COLUMNS: ClassVar[tuple[str, ...]] = TrackColumns.COLUMNS  # t_s, x, y, heading, vx, vy: TrackState's order
    OPTIONAL: ClassVar[frozenset[str]] = TrackColumns.OPTIONAL
    KIND: ClassVar[str] = "track"


class CandidateBlock(StateBlock):
    """A request's candidates as one block; `heading` optional (used only below 0.1 m/s)."""

    COLUMNS: ClassVar[tuple[str, ...]] = CandidateColumns.COLUMNS  # t_s, x, y, vx, vy, heading: CandidateState's
    OPTIONAL: ClassVar[frozenset[str]] = CandidateColumns.OPTIONAL
    KIND: ClassVar[str] = "candidate"

    @model_validator(mode="after")
    def _unique(self) -> Self:
        if len(set(self.ids)) != len(self.ids):
            raise ValueError("ids: candidate ids must be unique")
        return self


def _block_of(cls: type[B], ids: Sequence[str], sets: Sequence[Any]) -> B:
    """The object or column form's sets converted into the block form: the internal representation."""
    flat, lengths = state_block.flat_states(sets, cls.COLUMNS, cls.OPTIONAL)
    out = cls.model_construct(ids=list(ids), lengths=lengths.tolist(), encoding="raw-f64", data=None)
    out._states = flat  # already checked: the object and column forms' own validation made these rules
    return out


B = TypeVar("B", bound=StateBlock)


class Participant(_Model):
    # Not fields: where a scene carries every track in its `tracks_block`, this participant's rows of it (set by
    # the scene's validation, a slice: no copy) and the view `track_states` makes of them on first use.
    # Slots, not private attributes: pydantic sets those up per instance, a cost every participant would pay.
    __slots__ = ("_rows", "_view")

    id: str = Field(min_length=1)
    type: ParticipantType = "vehicle"
    length_m: Positive | None = None
    width_m: Positive | None = None
    # The states as objects or columns; absent when the scene carries every track in `tracks_block` (readers
    # that walk one track's states use `track_states`, which reads either).
    track: TrackStates | None = None

    @field_validator("track")
    @classmethod
    def _times_increase(cls, v: list[TrackState] | TrackColumns | None) -> list[TrackState] | TrackColumns | None:
        if v is not None:
            _strictly_increasing(_times(v), "track timestamps")
        return v

    @property
    def track_states(self) -> list[TrackState] | TrackColumns:
        """The track, whichever form it came in: a view of its rows of the scene's `tracks_block` when it came there.

        Made on first use, not at validation: the hot paths read the block itself (`Scene.track_block`), and a
        view per participant cost a third of a block request's conversion.
        """
        if self.track is not None:
            return self.track
        view: TrackColumns | None = getattr(self, "_view", None)
        if view is None:
            rows: np.ndarray | None = getattr(self, "_rows", None)
            if rows is None:
                raise ValueError(f"participant {self.id!r} has no track (nor a scene's tracks_block)")
            view = TrackColumns.trusted({name: rows[:, j] for j, name in enumerate(TrackColumns.COLUMNS)})
            object.__setattr__(self, "_view", view)
        return view

    @property
    def footprint(self) -> tuple[float, float]:
        """(length, width) in metres, the type default where the participant gives none."""
        d_len, d_wid = DEFAULT_FOOTPRINTS[self.type]
        return (self.length_m or d_len, self.width_m or d_wid)


class Lane(_Model):
    id: str
    centerline: list[Point] = Field(min_length=2)
    left_boundary: list[Point] | None = None
    right_boundary: list[Point] | None = None


class DrivableArea(_Model):
    polygon: list[Point] = Field(min_length=3)


class Crosswalk(_Model):
    id: str | None = None
    polygon: list[Point] = Field(min_length=3)


class MapData(_Model):
    lanes: list[Lane] = Field(default_factory=list)
    drivable_areas: list[DrivableArea] = Field(default_factory=list)
    crosswalks: list[Crosswalk] = Field(default_factory=list)

    def polyline_count(self) -> int:
        n = len(self.drivable_areas) + len(self.crosswalks)
        for lane in self.lanes:
            n += 1 + (lane.left_boundary is not None) + (lane.right_boundary is not None)
        return n


def _tracks_schema(schema: dict[str, Any]) -> None:
    """State `_tracks_given` in the JSON schema: every participant's track, or `tracks_block`, not both."""
    block = next(b for b in schema["properties"]["tracks_block"]["anyOf"] if b.get("type") != "null")
    null = {"type": "null"}
    schema["oneOf"] = [
        {
            "title": "tracks per participant",
            "properties": {
                "participants": {"items": {"required": ["track"], "properties": {"track": {"not": null}}}},
                "tracks_block": null,
            },
        },
        {
            "title": "tracks as one block",
            "required": ["tracks_block"],
            "properties": {"participants": {"items": {"properties": {"track": null}}}, "tracks_block": block},
        },
    ]


class Scene(_Model):
    model_config = ConfigDict(json_schema_extra=_tracks_schema)

    scene_id: str | None = None
    ego_id: str = Field(min_length=1)
    participants: list[Participant] = Field(min_length=1)
    map: MapData | None = None
    # Every participant's track in one tensor, in the participants' order (`ids` their ids): instead of `track`.
    tracks_block: TrackBlock | None = None

    @model_validator(mode="after")
    def _ego_present(self) -> Self:
        ids = [p.id for p in self.participants]
        if self.ego_id not in ids:
            raise ValueError(f"ego_id {self.ego_id!r} is not among the participants' ids")
        if len(set(ids)) != len(ids):
            dup = sorted({i for i in ids if ids.count(i) > 1})
            raise ValueError(f"participant ids must be unique; repeated: {dup}")
        self._tracks_given(ids)
        return self

    def _tracks_given(self, ids: list[str]) -> None:
        block = self.tracks_block
        given = [i for i, p in enumerate(self.participants) if p.track is not None]
        if block is None:
            if len(given) < len(ids):
                i = next(i for i, p in enumerate(self.participants) if p.track is None)
                raise ValueError(f"participants[{i}].track: missing; give every track here, or all in tracks_block")
            return
        if given:
            raise ValueError(
                f"participants[{given[0]}].track: the tracks are in tracks_block; give them there or here, not both"
            )
        if block.ids != ids:
            i = next(
                (i for i, (a, b) in enumerate(zip(block.ids, ids, strict=False)) if a != b),
                min(len(ids), len(block.ids)),
            )
            what = (
                f"ids[{i}] is {block.ids[i]!r} where participants[{i}].id is {ids[i]!r}"
                if i < min(len(ids), len(block.ids))
                else f"{len(block.ids)} ids for {len(ids)} participants"
            )
            raise ValueError(f"tracks_block.ids: must be the participants' ids in their order; {what}")
        st = block.states()
        off = state_block.offsets(np.asarray(block.lengths, dtype=np.int64)).tolist()
        for p, a, b in zip(self.participants, off[:-1], off[1:], strict=True):
            object.__setattr__(p, "_rows", st[a:b])  # for code that walks one track's states (`track_states`)

    def in_block_form(self) -> Scene:
        """The same scene with every track in `tracks_block` (itself if they already are)."""
        if self.tracks_block is not None:
            return self
        parts = [p.model_copy(update={"track": None}) for p in self.participants]
        return Scene.model_validate({**dict(self), "participants": parts, "tracks_block": self.track_block()})

    def track_block(self) -> TrackBlock:
        """Every participant's track as one block, whichever form they came in.

        Converted on each call, not kept: a server parses each request once, and an in-process caller
        scoring one request repeatedly (the benchmark's reference) pays what a fresh request pays.
        """
        if self.tracks_block is not None:
            return self.tracks_block
        return _block_of(TrackBlock, [p.id for p in self.participants], [p.track for p in self.participants])

    @property
    def ego(self) -> Participant:
        return next(p for p in self.participants if p.id == self.ego_id)

    @property
    def others(self) -> list[Participant]:
        return [p for p in self.participants if p.id != self.ego_id]

    @property
    def t0(self) -> float:
        """The scene's present: the last timestamp of the ego's track."""
        return self.ego.track_states[-1]["t_s"]


# ----------------------------------------------------------------------------- heatmaps


class Frame(_Model):
    """Maps frame coordinates to the world: rotate by `yaw`, then translate by `origin`."""

    origin_x: Finite = 0.0
    origin_y: Finite = 0.0
    yaw: Finite = 0.0


class GridParams(_Model):
    """Heatmap grid geometry in the ego frame at t0 (SPEC section 5 defaults)."""

    resolution_m: Positive = 0.5
    rows: Count = Field(default=192, gt=0, le=2048)
    cols: Count = Field(default=192, gt=0, le=2048)
    x_min: Finite = -24.0
    y_min: Finite = -48.0


class HeatmapSet(_Model):
    frame: Frame = Field(default_factory=Frame)
    resolution_m: Positive
    rows: Count = Field(gt=0, le=2048)
    cols: Count = Field(gt=0, le=2048)
    x_min: Finite
    y_min: Finite
    times_s: list[Finite] = Field(min_length=1)
    encoding: HeatmapEncoding = "base64-f32"
    # base64 text, or a nested array; absent with a raw encoding (the bytes travel beside the JSON).
    data: str | list[Any] | None = None

    _array: np.ndarray | None = PrivateAttr(default=None)

    @field_validator("times_s")
    @classmethod
    def _times_increase(cls, v: list[float]) -> list[float]:
        _strictly_increasing(v, "times_s")
        return v

    @model_validator(mode="after")
    def _decode_and_check(self, info: ValidationInfo) -> Self:
        raw = info.context.get(RAW_DATA) if isinstance(info.context, dict) else None
        self._array = _decode_heatmaps(self, raw)
        return self

    def array(self) -> np.ndarray:
        """The heatmaps as a float32 array [K, rows, cols] (decoded once, at validation)."""
        assert self._array is not None
        return self._array

    def raw_bytes(self) -> bytes:
        """The values as raw little-endian bytes, row-major [k][row][col]: float16 for `raw-f16`, else float32."""
        dtype = "<f2" if self.encoding in ("raw-f16", "base64-f16") else "<f4"
        return self.array().astype(dtype, copy=False).tobytes()

    def as_raw(self, encoding: HeatmapEncoding | None = None) -> Self:
        """The same set with a raw encoding (float16 if it was base64-f16, else float32) and no `data`."""
        enc = encoding or ("raw-f16" if self.encoding in ("base64-f16", "raw-f16") else "raw-f32")
        if enc not in RAW_ENCODINGS:
            raise ValueError(f"{enc!r} is not a raw encoding: {RAW_ENCODINGS}")
        out = self.model_copy(update={"encoding": enc, "data": None})
        if enc == "raw-f16" and self.encoding not in ("base64-f16", "raw-f16"):
            out._array = self.array().astype("<f2").astype(np.float32)  # what the receiver will decode
        return out

    @classmethod
    def from_array(
        cls,
        array: np.ndarray,
        *,
        times_s: list[float],
        resolution_m: float,
        x_min: float,
        y_min: float,
        frame: Frame | None = None,
        encoding: HeatmapEncoding = "base64-f32",
        **extra: Any,
    ) -> Self:
        arr = np.ascontiguousarray(array, dtype=np.float32)
        if arr.ndim != 3:
            raise ValueError(f"heatmap array must be [K, rows, cols], got shape {arr.shape}")
        _, rows, cols = arr.shape
        data: str | list[Any] | None = None
        if encoding in RAW_ENCODINGS:
            # No text at all: the array is checked as it is (`_decode_heatmaps`) and kept for `raw_bytes`.
            if encoding == "raw-f16":
                arr = arr.astype("<f2").astype(np.float32)  # what a receiver of the bytes decodes
            fields = {"frame": frame or Frame(), "resolution_m": resolution_m, "rows": rows, "cols": cols}
            fields |= {"x_min": x_min, "y_min": y_min, "times_s": list(times_s), "encoding": encoding, **extra}
            return cls.model_validate(fields, context={RAW_DATA: arr})
        if encoding == "nested":
            data = arr.tolist()
        elif encoding == "base64-f16":
            data = base64.b64encode(arr.astype("<f2").tobytes()).decode("ascii")
        else:
            data = base64.b64encode(arr.astype("<f4").tobytes()).decode("ascii")
        obj = cls(
            frame=frame or Frame(),
            resolution_m=resolution_m,
            rows=rows,
            cols=cols,
            x_min=x_min,
            y_min=y_min,
            times_s=list(times_s),
            encoding=encoding,
            data=data,
            **extra,
        )
        return obj


def _decode_heatmaps(h: HeatmapSet, raw_data: bytes | np.ndarray | RawTensors | None = None) -> np.ndarray:
    k = len(h.times_s)
    expected = k * h.rows * h.cols
    if h.encoding in RAW_ENCODINGS:
        if h.data is not None:
            raise ValueError(
                f"data: encoding {h.encoding!r} carries the values as raw bytes beside the JSON, not in it"
            )
        if raw_data is None:
            raise ValueError(
                f"data: encoding {h.encoding!r} needs the values as raw bytes after a JSON header "
                "(REST: Content-Type application/octet-stream with Inference-Header-Content-Length; gRPC: raw_data)"
            )
        if isinstance(raw_data, np.ndarray):  # from_array: the array itself, nothing to decode
            arr = np.asarray(raw_data, dtype=np.float32)
            if arr.shape != (k, h.rows, h.cols):
                raise ValueError(f"data: shape {list(arr.shape)} does not match [{k}, {h.rows}, {h.cols}]")
        else:
            width = 4 if h.encoding == "raw-f32" else 2
            # REST's binary form: this set's share of the bytes after the header; gRPC: raw_data itself.
            buf = raw_data.take(expected * width) if isinstance(raw_data, RawTensors) else raw_data
            if len(buf) != expected * width:
                raise ValueError(
                    f"data: {len(buf)} bytes of binary data, expected K x rows x cols x {width} = "
                    f"{k} x {h.rows} x {h.cols} x {width} = {expected * width}"
                )
            dtype = "<f4" if width == 4 else "<f2"
            # A copy (astype): the bytes may be a read-only view of the request, and torch wants to own its input.
            arr = np.frombuffer(buf, dtype=dtype).astype(np.float32).reshape(k, h.rows, h.cols)
    elif h.encoding == "nested":
        if not isinstance(h.data, list):
            raise ValueError("data: encoding 'nested' needs a [K][rows][cols] JSON array")
        try:
            arr = np.asarray(h.data, dtype=np.float32)
        except (ValueError, TypeError) as exc:
            raise ValueError(f"data: not a rectangular numeric [K][rows][cols] array ({exc})") from None
        if arr.shape != (k, h.rows, h.cols):
            raise ValueError(
                f"data: shape {list(arr.shape)} does not match [K, rows, cols] = [{k}, {h.rows}, {h.cols}]"
            )
    else:
        if not isinstance(h.data, str):
            raise ValueError(f"data: encoding {h.encoding!r} needs a base64 string")
        try:
            raw = base64.b64decode(h.data, validate=True)
        except ValueError:
            raise ValueError("data: not valid base64") from None
        width = 4 if h.encoding == "base64-f32" else 2
        if len(raw) != expected * width:
            raise ValueError(
                f"data: {len(raw) // width if len(raw) % width == 0 else len(raw) / width} values decoded, "
                f"expected K x rows x cols = {k} x {h.rows} x {h.cols} = {expected}"
            )
        dtype = "<f4" if width == 4 else "<f2"
        arr = np.frombuffer(raw, dtype=dtype).astype(np.float32).reshape(k, h.rows, h.cols)
    if not np.isfinite(arr).all():
        bad = int((~np.isfinite(arr)).sum())
        raise ValueError(f"data: {bad} values are not finite (NaN or infinity)")
    if arr.size and (arr.min() < 0.0 or arr.max() > 1.0):
        raise ValueError(
            f"data: occupancy probabilities must lie in [0, 1]; found range [{arr.min():.4g}, {arr.max():.4g}]"
        )
    return arr


# ----------------------------------------------------------------------------- PORA


class AVDimensions(_Model):
    length_m: Positive
    width_m: Positive


class ParticipantDimensions(_Model):
    max_length_m: Positive  # l_max: the surrounding participants' largest length
    min_width_m: Positive  # w_min: their smallest width


@with_config(_STATE_CONFIG)
class CandidateState(TypedDict):
    t_s: Finite
    x: Finite
    y: Finite
    vx: Finite
    vy: Finite
    heading: NotRequired[Finite | None]  # used only while the speed is below 0.1 m/s


CandidateStates = Annotated[
    Annotated[list[CandidateState], Field(min_length=1), Tag("records")] | Annotated[CandidateColumns, Tag("columns")],
    Discriminator(states_form),
]


class Candidate(_Model):
    id: str = Field(min_length=1)
    states: CandidateStates

    @field_validator("states")
    @classmethod
    def _times_increase(cls, v: list[CandidateState] | CandidateColumns) -> list[CandidateState] | CandidateColumns:
        _strictly_increasing(_times(v), "candidate states")
        return v


# The names a request may give for the weighting f: the contract's vocabulary. Each has its
# function in service.risk.collision_probability.WEIGHTINGS (a test keeps the two in step).
WEIGHTING_NAMES = ("cosine", "linear", "quadratic", "uniform")


class PoraParams(_Model):
    # Cox coefficient in [0, 50]: >= 0 keeps the normalised risk in [0, 1]; None: the served model's calibrated one.
    beta: Annotated[float, Field(ge=0, le=50, allow_inf_nan=False, strict=True)] | None = None
    reaction_time_s: NonNegative = 1.0  # r in the AASHTO stopping sight distance
    decel_mps2: Positive = 3.4  # a in the AASHTO stopping sight distance
    # Name of f, the P(C|O) fall-off between phi and Phi; the schema lists the registered names.
    weighting: str = Field(default="linear", json_schema_extra={"enum": list(WEIGHTING_NAMES)})
    abort_threshold: Probability = 0.65
    brake_threshold: Probability = 0.9
    resolution_m: Positive | None = None  # AV-centred sampling; None: the heatmap resolution

    @model_validator(mode="after")
    def _thresholds_ordered(self) -> Self:
        if self.brake_threshold < self.abort_threshold:
            raise ValueError(
                f"brake_threshold ({self.brake_threshold}) must not be below abort_threshold ({self.abort_threshold})"
            )
        if self.weighting not in WEIGHTING_NAMES:
            raise ValueError(f"weighting {self.weighting!r} is unknown; known: {sorted(WEIGHTING_NAMES)}")
        return self


def _one_source_schema(schema: dict[str, Any]) -> None:
    """State `_exactly_one_source` in the JSON schema, so a schema-valid body is one the model accepts.

    Either a scene (and no heatmaps), or heatmaps with `av` and `participants` (and no scene); "no"
    is null or left out. Built from the generated property schemas, so the branches cannot drift.
    """
    props = schema["properties"]

    def present(name: str) -> dict[str, Any]:
        return next(s for s in props[name]["anyOf"] if s.get("type") != "null")

    absent = {"type": "null"}
    source = [
        {
            "title": "scored on a scene",
            "required": ["scene"],
            "properties": {"scene": present("scene"), "heatmaps": absent},
        },
        {
            "title": "scored on precomputed heatmaps",
            "required": ["heatmaps", "av", "participants"],
            "properties": {
                "heatmaps": present("heatmaps"),
                "scene": absent,
                "av": present("av"),
                "participants": present("participants"),
            },
        },
    ]
    schema.pop("oneOf", None)
    schema["allOf"] = [{"oneOf": source}, {"oneOf": _candidates_branches(schema)}]


def _candidates_branches(schema: dict[str, Any]) -> list[dict[str, Any]]:
    """`_candidates_given` in the JSON schema: candidates as a list, or as one block, exactly one of them."""
    props = schema["properties"]
    block = next(b for b in props["candidates_block"]["anyOf"] if b.get("type") != "null")
    return [
        {
            "title": "candidates as a list",
            "required": ["candidates"],
            "properties": {"candidates": {"minItems": 1}, "candidates_block": {"type": "null"}},
        },
        {
            "title": "candidates as one block",
            "required": ["candidates_block"],
            "properties": {"candidates": {"maxItems": 0}, "candidates_block": block},
        },
    ]


def _candidates_schema(schema: dict[str, Any]) -> None:
    schema["oneOf"] = _candidates_branches(schema)


def _candidates_given(req: PoraRequest | SurrogatesRequest) -> None:
    """Exactly one of `candidates` (a list, each with its states) and `candidates_block` (all in one tensor)."""
    if req.candidates_block is None:
        if not req.candidates:
            raise ValueError("candidates: give at least one candidate (or all of them in candidates_block)")
        ids = [c.id for c in req.candidates]
        if len(set(ids)) != len(ids):
            raise ValueError("candidate ids must be unique")
    elif req.candidates:
        raise ValueError("candidates: the candidates are in candidates_block; give them there or here, not both")


def _candidate_block(req: PoraRequest | SurrogatesRequest) -> CandidateBlock:
    """The candidates as one block, whichever form they came in."""
    if req.candidates_block is not None:
        return req.candidates_block
    # Converted on each call, not kept (see `Scene.track_block`).
    return _block_of(CandidateBlock, [c.id for c in req.candidates], [c.states for c in req.candidates])


class PoraRequest(_Model):
    model_config = ConfigDict(json_schema_extra=_one_source_schema)

    request_id: str | None = None
    scene: Scene | None = None
    predictor: str | None = None
    heatmaps: HeatmapSet | None = None
    av: AVDimensions | None = None
    participants: ParticipantDimensions | None = None
    candidates: list[Candidate] = Field(default_factory=list)
    params: PoraParams = Field(default_factory=PoraParams)
    steps: Steps | None = None  # K when heatmaps are predicted
    dt_s: Positive | None = None
    grid: GridParams | None = None
    # Every candidate in one tensor, instead of `candidates` (declared last: in REST's binary form its bytes
    # come after the scene's tracks block and the heatmaps', the order the fields are validated in).
    candidates_block: CandidateBlock | None = None

    @model_validator(mode="after")
    def _exactly_one_source(self) -> Self:
        if (self.scene is None) == (self.heatmaps is None):
            raise ValueError("give exactly one of 'scene' or 'heatmaps'")
        if self.heatmaps is not None:
            missing = [n for n in ("av", "participants") if getattr(self, n) is None]
            if missing:
                raise ValueError(f"with 'heatmaps', {' and '.join(repr(m) for m in missing)} are required")
        _candidates_given(self)
        return self

    def candidate_block(self) -> CandidateBlock:
        return _candidate_block(self)


class Peak(_Model):
    step: int  # k, 1-based
    t_s: float
    x: float  # world position of the peak cell's centre
    y: float


class CandidateResult(_Model):
    id: str
    score: float
    per_step: list[float]
    peak: Peak | None  # None when every step scores 0
    decision: Decision
    coverage: float


class ModelInfo(_Model):
    name: str
    version: str


class PoraResponse(_Model):
    request_id: str | None = None
    model: ModelInfo
    results: list[CandidateResult]
    best: str
    timing_ms: dict[str, float]


# ----------------------------------------------------------------------------- heatmaps endpoint


class HeatmapsRequest(_Model):
    request_id: str | None = None
    scene: Scene
    predictor: str | None = None
    steps: Steps | None = None
    dt_s: Positive | None = None
    grid: GridParams | None = None
    encoding: HeatmapEncoding = "base64-f32"
    # Drawn over the frames when a picture is asked for (Accept: image/png); not scored here.
    candidates: list[Candidate] = Field(default_factory=list)


class HeatmapsResponse(HeatmapSet):
    """A heatmap set (SPEC section 5) with the request id and the model that made it."""

    request_id: str | None = None
    model: ModelInfo | None = None


# ----------------------------------------------------------------------------- encoder endpoint


class EncodeRequest(_Model):
    request_id: str | None = None
    scene: Scene
    predictor: str | None = None


class EncodeResponse(_Model):
    """The encoder's latent for the scene (for controllers that share the frozen encoder)."""

    request_id: str | None = None
    model: ModelInfo
    latent: list[float]


# ----------------------------------------------------------------------------- surrogates


class SurrogatesRequest(_Model):
    model_config = ConfigDict(json_schema_extra=_candidates_schema)

    request_id: str | None = None
    scene: Scene
    candidates: list[Candidate] = Field(default_factory=list)
    metrics: list[SurrogateMetric] = Field(default_factory=lambda: list(ALL_SURROGATES), min_length=1)
    horizon_s: Positive = 5.0
    predictor: str | None = None
    av: AVDimensions | None = None
    candidates_block: CandidateBlock | None = None  # every candidate in one tensor, instead of `candidates`

    @model_validator(mode="after")
    def _unique(self) -> Self:
        _candidates_given(self)
        return self

    def candidate_block(self) -> CandidateBlock:
        return _candidate_block(self)


class TTCValue(_Model):
    ttc_s: float | None  # None when infinite (status 'none') or undefined
    status: TTCStatus
    risk: float  # 1 - min(TTC, T_h) / T_h; 0 when there is no conflict or it is undefined


class DensityValue(_Model):
    value: float


class SurrogateResult(_Model):
    id: str
    ttc1: TTCValue | None = None
    ttc2: TTCValue | None = None
    density: DensityValue | None = None


class SurrogatesResponse(_Model):
    request_id: str | None = None
    model: ModelInfo
    results: list[SurrogateResult]
    timing_ms: dict[str, float]


def ttc_value(ttc: float, status: str, horizon_s: float) -> TTCValue:
    """Turn a raw TTC (inf for none, nan for undefined) into its JSON form."""
    if status == "undefined" or math.isnan(ttc):
        return TTCValue(ttc_s=None, status="undefined", risk=0.0)
    if math.isinf(ttc):
        return TTCValue(ttc_s=None, status="none", risk=0.0)
    st: TTCStatus = "overlapping" if ttc <= 0.0 else "finite"
    risk = 1.0 - min(ttc, horizon_s) / horizon_s
    return TTCValue(ttc_s=float(ttc), status=st, risk=float(risk))


# ----------------------------------------------------------------------------- beta calibration


class CalibrationEpisode(_Model):
    """An episode with a known collision: the heatmaps seen, the AV's trajectory, the collision time."""

    id: str | None = None
    heatmaps: HeatmapSet
    av: AVDimensions
    participants: ParticipantDimensions
    trajectory: list[CandidateState] = Field(min_length=1)
    collision_t_s: Finite

    @field_validator("trajectory")
    @classmethod
    def _times_increase(cls, v: list[CandidateState]) -> list[CandidateState]:
        _strictly_increasing([s["t_s"] for s in v], "trajectory states")
        return v


class CalibrationRequest(_Model):
    episodes: list[CalibrationEpisode] = Field(min_length=1)
    beta_max: Positive = 10.0
    beta_step: Positive = 0.05
    params: PoraParams = Field(default_factory=PoraParams)


class CalibrationResponse(_Model):
    beta: float
    satisfied_share: float  # share of episodes whose PORA peaks at the collision step
    mean_risk_at_collision: float
    episodes: int
    curve: dict[str, list[float]]  # beta, satisfied_share, mean_risk over the search grid


R = TypeVar("R", bound=BaseModel)


def in_block_form(req: R) -> R:
    """The same request with its scene's tracks and its candidates as blocks (the form that costs the server
    least); other requests, and parts already in block form, as they are. The same numbers by construction:
    the server converts the object and column forms into these very blocks."""
    update: dict[str, Any] = {}
    scene = getattr(req, "scene", None)
    if isinstance(scene, Scene) and scene.tracks_block is None:
        update["scene"] = scene.in_block_form()
    if isinstance(req, PoraRequest | SurrogatesRequest) and req.candidates_block is None:
        update["candidates_block"] = req.candidate_block()
        update["candidates"] = []
    return req.model_copy(update=update) if update else req
