"""States as columns (SPEC section 4): `{"t_s": [...], "x": [...], "y": [...], ...}` for a track or a candidate.

A planner request carries thousands of states; as objects each one is a dict to parse, validate
and free, as columns a state is one float per column. Both forms are valid wherever states are
and give identical results: the column models read as a sequence of state dicts (`len`, index,
iteration), exactly the dicts the object form parses into, so code that walks states needs no
change, and the hot paths (`scene_tracks`, the engine's candidate arrays) take `matrix()` instead:
the columns as one float64 array, NaN where an optional value is absent, as they do for objects.

A column is held as a float64 numpy array, not a list: JSON is parsed as a list of numbers (so
errors name the index) and turned into one array; Python callers may pass arrays (the gRPC path
reads packed doubles straight into them, `proto_convert`), which are checked whole, in C. In an
optional column null (JSON) or NaN (an array) means "absent at that state".
"""

from __future__ import annotations

import operator
from collections.abc import Iterator
from typing import Annotated, Any, ClassVar, Self, SupportsIndex

import numpy as np
from pydantic import BaseModel, ConfigDict, GetCoreSchemaHandler, PrivateAttr, SerializationInfo, model_validator
from pydantic_core import core_schema as cs

__all__ = ["CandidateColumns", "StateColumns", "TrackColumns", "is_columns", "states_form"]


def _array_from_python(v: Any, optional: bool) -> np.ndarray:
    """A column from Python: an array (checked whole) or a list of numbers (each checked, as JSON's are)."""
    if isinstance(v, np.ndarray):
        if v.ndim != 1 or v.dtype.kind not in "fiu":
            raise ValueError(f"must be a 1-D array of numbers, got shape {list(v.shape)} of {v.dtype}")
        arr = v.astype(np.float64, copy=False)
    elif isinstance(v, list | tuple):
        for i, x in enumerate(v):
            if not (isinstance(x, float | int) and not isinstance(x, bool)) and not (optional and x is None):
                raise ValueError(f"[{i}]: {x!r} is not a number")
        arr = np.array(v, dtype=np.float64)  # None -> NaN: absent
    else:
        raise ValueError("must be an array of numbers")
    return _checked(arr, optional)


def _checked(arr: np.ndarray, optional: bool) -> np.ndarray:
    if arr.size == 0:
        raise ValueError("must have at least one value")
    bad = ~np.isfinite(arr)
    if optional:
        bad &= ~np.isnan(arr)  # NaN in an optional column (a JSON null): absent there; infinity never a number
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(f"[{i}]: {arr[i]} is not a finite number")
    return arr


class _ColumnType:
    """A float64 array in Python, a JSON array of numbers on the wire (`optional`: numbers or nulls)."""

    optional = False

    @classmethod
    def __get_pydantic_core_schema__(cls, source: Any, handler: GetCoreSchemaHandler) -> cs.CoreSchema:
        item: cs.CoreSchema = cs.float_schema(strict=True, allow_inf_nan=False)
        if cls.optional:
            item = cs.nullable_schema(item)
        opt = cls.optional
        from_json = cs.chain_schema(
            [
                cs.list_schema(item, min_length=1),
                cs.no_info_plain_validator_function(lambda v: _checked(np.array(v, dtype=np.float64), opt)),
            ]
        )
        return cs.json_or_python_schema(
            json_schema=from_json,
            python_schema=cs.no_info_plain_validator_function(lambda v: _array_from_python(v, opt)),
            serialization=cs.plain_serializer_function_ser_schema(_serialise, info_arg=True),
        )

    @classmethod
    def __get_pydantic_json_schema__(cls, core: cs.CoreSchema, handler: Any) -> dict[str, Any]:
        item: dict[str, Any] = {"type": "number"}
        if cls.optional:
            item = {"anyOf": [item, {"type": "null"}]}
        return {"type": "array", "items": item, "minItems": 1}


class _OptionalColumnType(_ColumnType):
    optional = True


def _serialise(arr: np.ndarray, info: SerializationInfo) -> Any:
    # `context={"arrays": True}` keeps the arrays (proto_convert packs them as they are); else JSON's list.
    if isinstance(info.context, dict) and info.context.get("arrays"):
        return arr
    return [None if np.isnan(x) else x for x in arr.tolist()] if np.isnan(arr).any() else arr.tolist()


_Column = Annotated[np.ndarray, _ColumnType]
_OptionalColumn = Annotated[np.ndarray, _OptionalColumnType]


class StateColumns(BaseModel):
    """Equal-length columns; reads as a sequence of state dicts (an optional value left out: no key)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, populate_by_name=True)

    # The columns in the order `matrix()` lays them out; the optional ones may be left out or hold nulls.
    COLUMNS: ClassVar[tuple[str, ...]] = ()
    OPTIONAL: ClassVar[frozenset[str]] = frozenset()

    _matrix: np.ndarray | None = PrivateAttr(default=None)

    @model_validator(mode="after")
    def _equal_lengths(self) -> Self:
        n = len(self.t_s)  # type: ignore[attr-defined]
        for name in self.COLUMNS:
            col = getattr(self, name)
            if col is not None and len(col) != n:
                # "name: reason": the error reporting folds the column into the field's path.
                raise ValueError(f"{name}: {len(col)} values where t_s has {n}; columns must have equal lengths")
        return self

    def matrix(self) -> np.ndarray:
        """[n, len(COLUMNS)] float64 in `COLUMNS` order; NaN where an optional value is absent (computed once)."""
        if self._matrix is None:
            n = len(self)
            cols = []
            for name in self.COLUMNS:
                col = getattr(self, name)
                cols.append(np.full(n, np.nan) if col is None else col)
            self._matrix = np.column_stack(cols) if cols else np.empty((n, 0))
        return self._matrix

    def times(self) -> list[float]:
        t: list[float] = self.t_s.tolist()  # type: ignore[attr-defined]
        return t

    # ------------------------------------------------------------------ the object form's view

    def __len__(self) -> int:
        return len(self.t_s)  # type: ignore[attr-defined]

    def __getitem__(self, index: SupportsIndex) -> dict[str, Any]:
        i = operator.index(index)  # an int or a numpy integer (the features index with arrays' items)
        n = len(self)
        if not -n <= i < n:
            raise IndexError(i)
        state: dict[str, Any] = {}
        for name in self.COLUMNS:
            col = getattr(self, name)
            if col is not None:
                v = float(col[i])
                if v == v:  # NaN: absent at this state, as a key left out of an object
                    state[name] = v
        return state

    # pydantic's BaseModel iterates (field, value) pairs; states iterate as states, like the list form.
    def __iter__(self) -> Iterator[dict[str, Any]]:  # type: ignore[override]
        for i in range(len(self)):
            yield self[i]


class TrackColumns(StateColumns):
    """A participant's track as columns; `heading`, `vx`, `vy` optional (derived from positions when absent)."""

    COLUMNS: ClassVar[tuple[str, ...]] = ("t_s", "x", "y", "heading", "vx", "vy")
    OPTIONAL: ClassVar[frozenset[str]] = frozenset({"heading", "vx", "vy"})

    t_s: _Column
    x: _Column
    y: _Column
    heading: _OptionalColumn | None = None
    vx: _OptionalColumn | None = None
    vy: _OptionalColumn | None = None


class CandidateColumns(StateColumns):
    """A candidate's states as columns; `heading` optional (used only below 0.1 m/s)."""

    COLUMNS: ClassVar[tuple[str, ...]] = ("t_s", "x", "y", "vx", "vy", "heading")
    OPTIONAL: ClassVar[frozenset[str]] = frozenset({"heading"})

    t_s: _Column
    x: _Column
    y: _Column
    vx: _Column
    vy: _Column
    heading: _OptionalColumn | None = None


def is_columns(states: object) -> bool:
    return isinstance(states, StateColumns)


def states_form(value: object) -> str:
    """The discriminator of `records | columns`: a JSON array is records, anything else is taken as columns."""
    return "records" if isinstance(value, list | tuple) else "columns"
