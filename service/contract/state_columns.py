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

import math
import operator
from collections.abc import Iterator, Sequence
from itertools import chain, repeat
from typing import Annotated, Any, ClassVar, Self, SupportsIndex

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    GetCoreSchemaHandler,
    SerializationInfo,
    ValidationInfo,
    model_validator,
)
from pydantic_core import core_schema as cs

__all__ = [
    "CHECKED",
    "CandidateColumns",
    "Column",
    "StateColumns",
    "TrackColumns",
    "is_columns",
    "stack",
    "states_form",
]


Column = list[float | None] | np.ndarray
# A validation context key: every column set in the body is already a checked model (proto_convert builds
# them so, for all sets at once), so their own validators need not check them again one by one.
CHECKED = "pora.columns_checked"


def _python_column(v: Any, handler: cs.ValidatorFunctionWrapHandler) -> Column:
    """An array as it is (the gRPC path's views; checked once per set of columns, `StateColumns._check`),
    anything else through the list schema JSON uses (so errors name the index)."""
    if isinstance(v, np.ndarray):
        if v.ndim != 1 or v.dtype.kind not in "fiu" or v.size == 0:
            raise ValueError(f"must be a non-empty 1-D array of numbers, got shape {list(v.shape)} of {v.dtype}")
        return v.astype(np.float64, copy=False)
    out: list[float | None] = handler(v)
    return out


class _ColumnType:
    """A column: from JSON a list of numbers (`optional`: or nulls), kept as the list pydantic-core built;
    from Python that or a float64 array. No numpy per column here: at 35 states a column, numpy's
    per-call cost is more than the list costs, so arrays are made once for all columns (`stack`)."""

    optional = False

    @classmethod
    def __get_pydantic_core_schema__(cls, source: Any, handler: GetCoreSchemaHandler) -> cs.CoreSchema:
        item: cs.CoreSchema = cs.float_schema(strict=True, allow_inf_nan=False)
        if cls.optional:
            item = cs.nullable_schema(item)
        as_list = cs.list_schema(item, min_length=1)
        return cs.json_or_python_schema(
            json_schema=as_list,
            python_schema=cs.no_info_wrap_validator_function(_python_column, as_list),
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


def _serialise(col: Column, info: SerializationInfo) -> Any:
    # `context={"arrays": True}` hands columns out as arrays (proto_convert packs their bytes); else JSON's list.
    if isinstance(info.context, dict) and info.context.get("arrays"):
        return np.asarray(col, dtype=np.float64)  # a null becomes NaN: absent there, as on the wire
    if isinstance(col, np.ndarray):
        return [None if x != x else x for x in col.tolist()]  # NaN: absent, null in JSON
    return col


_Column = Annotated[Column, _ColumnType]
_OptionalColumn = Annotated[Column, _OptionalColumnType]


def stack(models: Sequence[StateColumns], names: Sequence[str]) -> np.ndarray:
    """The states of several column sets, one after another, as [total, len(names)] float64; NaN: absent.

    One conversion per column name over all the sets (not one per set and column): a planner
    request has 64 candidates of 5 columns, and a numpy call per column would cost more than
    the whole conversion.
    """
    n = sum(len(m) for m in models)
    out = np.empty((n, len(names)))
    for j, name in enumerate(names):
        cols = [getattr(m, name) for m in models]
        if cols and all(c is None or isinstance(c, np.ndarray) for c in cols):
            # Arrays (packed gRPC columns, frombuffer views): one copy of each; `fromiter` would walk them
            # element by element as numpy scalars, 1.6 ms of a packed planner request's conversion.
            parts = [c if c is not None else np.full(len(m), math.nan) for c, m in zip(cols, models, strict=True)]
            np.concatenate(parts, out=out[:, j])
            continue
        values = chain.from_iterable(
            c if c is not None else repeat(math.nan, len(m)) for c, m in zip(cols, models, strict=True)
        )
        try:
            out[:, j] = np.fromiter(values, dtype=np.float64, count=n)
        except TypeError:  # a null inside a column: the slower conversion turns None into NaN
            out[:, j] = np.array(
                list(
                    chain.from_iterable(
                        c if c is not None else repeat(None, len(m)) for c, m in zip(cols, models, strict=True)
                    )
                ),
                dtype=np.float64,
            )
    return out


class StateColumns(BaseModel):
    """Equal-length columns; reads as a sequence of state dicts (an optional value left out: no key)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, populate_by_name=True)

    # The columns in the order `matrix()` lays them out; the optional ones may be left out or hold nulls.
    COLUMNS: ClassVar[tuple[str, ...]] = ()
    OPTIONAL: ClassVar[frozenset[str]] = frozenset()

    # No private attributes (a cached matrix was one): pydantic initialises them per instance, a cost paid
    # by each of a planner request's ~100 column sets (docs/server.md, Measurements).

    @model_validator(mode="after")
    def _check(self, info: ValidationInfo) -> Self:
        if isinstance(info.context, dict) and info.context.get(CHECKED):
            return self  # built by `model_construct` after these very checks, made over all sets at once
        d = self.__dict__
        n = len(d["t_s"])
        arrays = False
        for name in self.COLUMNS:
            col = d[name]
            if col is None:
                continue
            if len(col) != n:
                # "name: reason": the error reporting folds the column into the field's path.
                raise ValueError(f"{name}: {len(col)} values where t_s has {n}; columns must have equal lengths")
            arrays = arrays or isinstance(col, np.ndarray)
        # Lists passed the schema's finite-number check item by item; arrays are checked here, whole.
        if arrays:
            self._check_finite()
        return self

    def _check_finite(self) -> None:
        d = self.__dict__
        # One reduction over the required columns (inf - inf and NaN stay NaN) and one test per optional
        # column (NaN is "absent" there, only an infinity is wrong): a column set costs a few numpy calls.
        required = [d[c] for c in self.COLUMNS if c not in self.OPTIONAL and isinstance(d[c], np.ndarray)]
        optional = [d[c] for c in self.COLUMNS if c in self.OPTIONAL and isinstance(d[c], np.ndarray)]
        if (required and not math.isfinite(float(np.add.reduce(np.concatenate(required) * 0.0)))) or any(
            np.isinf(c).any() for c in optional
        ):
            for name in self.COLUMNS:
                col = d[name]
                if not isinstance(col, np.ndarray):
                    continue
                bad = ~np.isfinite(col)
                if name in self.OPTIONAL:
                    bad &= ~np.isnan(col)  # NaN in an optional column: absent at that state
                if bad.any():
                    i = int(np.argmax(bad))
                    raise ValueError(f"{name}: [{i}] {col[i]} is not a finite number")

    @classmethod
    def trusted(cls, columns: dict[str, np.ndarray]) -> Self:
        """An instance of columns already checked (float64 arrays, `_check`'s rules), built without validation.

        What `model_construct` builds (tests/contract/test_proto_convert.py compares the two), for a
        fraction of its cost: it resolves each field's default through pydantic's machinery, which at
        ~100 column sets a request was a sizeable share of the gRPC conversion.
        """
        values: dict[str, Any] = dict.fromkeys(cls.COLUMNS)  # the optional columns' default: None
        values.update(columns)
        m = cls.__new__(cls)
        object.__setattr__(m, "__dict__", values)
        object.__setattr__(m, "__pydantic_fields_set__", set(columns))
        object.__setattr__(m, "__pydantic_extra__", None)
        object.__setattr__(m, "__pydantic_private__", None)
        return m

    def matrix(self) -> np.ndarray:
        """[n, len(COLUMNS)] float64 in `COLUMNS` order; NaN where an optional value is absent."""
        return stack([self], self.COLUMNS)

    def times(self) -> list[float]:
        t = self.t_s  # type: ignore[attr-defined]
        out: list[float] = t.tolist() if isinstance(t, np.ndarray) else t
        return out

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
            if col is not None and (v := col[i]) is not None:
                v = float(v)
                if v == v:  # NaN (an array's "absent"), as a key left out of an object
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
