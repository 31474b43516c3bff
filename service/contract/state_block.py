"""States as one block (SPEC section 4): every track, or every candidate, of a request in one tensor.

The object and column forms carry a planner request's states as ~100 sets (one per track and
per candidate), each a Python object the validators and the engine walk; a block carries them
as one [N, 6] float64 array, the sets one after another, with their ids and lengths beside it.
It is read with one `numpy.frombuffer` and checked with a few numpy reductions over all sets at
once: no Python object per set and none per state.

The block is also the internal representation: a scene's tracks and a request's candidates in
the object or column form are converted into one (`flat_states`) before the engine reads them,
so all three forms reach the risk core as the very same arrays (identical results by
construction, tested to the bit in tests/api/test_blocks.py).

Columns are in the field order of the state messages (TrackState: t_s, x, y, heading, vx, vy;
CandidateState: t_s, x, y, vx, vy, heading), the layouts `TrackColumns.COLUMNS` and
`CandidateColumns.COLUMNS` already use; NaN in an optional column is "absent at that state".

This module is array machinery only; the contract's models (`TrackBlock`, `CandidateBlock`) are in
`service.contract.schemas`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from itertools import chain
from operator import itemgetter, methodcaller
from typing import Any

import numpy as np

from service.contract.state_columns import StateColumns, stack

__all__ = [
    "BYTES_PER_VALUE",
    "RawTensors",
    "check_states",
    "flat_states",
    "offsets",
    "select_sets",
]

BYTES_PER_VALUE = 8  # little-endian float64


class RawTensors:
    """The raw bytes after a binary body's JSON header, handed out to its raw tensors in turn.

    The Open Inference Protocol's binary-data extension puts the tensors' bytes one after another
    in the order the header lists them; here every raw tensor's size follows from its own header
    fields (`sum(lengths) x 6 x 8`, `K x rows x cols x width`), so no sizes travel: each validator
    takes its share in validation order (the fields' declaration order: `scene.tracks_block`,
    `heatmaps`, `candidates_block`), and the parser refuses bytes nothing took.
    """

    def __init__(self, data: bytes | memoryview):
        self._view = memoryview(data)
        self._pos = 0

    def take(self, n: int) -> memoryview:
        """The next `n` bytes (fewer if fewer are left: the caller reports the wrong size)."""
        out = self._view[self._pos : self._pos + n]
        self._pos += len(out)
        return out

    @property
    def left(self) -> int:
        return len(self._view) - self._pos


def offsets(lengths: np.ndarray) -> np.ndarray:
    """[S + 1] row offsets of the sets: set i is rows offsets[i]:offsets[i + 1]."""
    out = np.zeros(len(lengths) + 1, dtype=np.int64)
    np.cumsum(lengths, out=out[1:])
    return out


def decode(data: Any, width: int, expected_rows: int, raw: RawTensors | None) -> np.ndarray:
    """A block's values -> [rows, width] float64 (a read-only view where they came as bytes).

    `data`: an array (Python callers), raw bytes (gRPC's `raw_data`), or None with the bytes in the
    binary body (`raw`). Raises ValueError("name: reason") naming `data` or `lengths`.
    """
    if isinstance(data, np.ndarray):
        arr = np.asarray(data, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] != width:
            raise ValueError(f"data: an array of shape {list(arr.shape)}; a block is [states, {width}]")
    else:
        if data is None:
            if raw is None:
                raise ValueError(
                    "data: encoding 'raw-f64' needs the values as raw bytes after a JSON header (REST: Content-Type "
                    "application/octet-stream with Inference-Header-Content-Length; gRPC: raw_data)"
                )
            data = raw.take(expected_rows * width * BYTES_PER_VALUE)
        row = width * BYTES_PER_VALUE
        if len(data) % row:
            raise ValueError(f"data: {len(data)} bytes is not a whole number of states ({width} float64 = {row} bytes)")
        arr = np.frombuffer(data, dtype="<f8").reshape(-1, width)
    if arr.shape[0] != expected_rows:
        raise ValueError(
            f"lengths: they sum to {expected_rows} states, but data holds {arr.shape[0]} "
            f"({arr.shape[0] * width * BYTES_PER_VALUE} bytes of {width} float64 each)"
        )
    return arr


def _where(off: np.ndarray, ids: Sequence[str], row: int, kind: str) -> tuple[str, int]:
    s = int(np.searchsorted(off, row, side="right")) - 1
    return f"{kind} {ids[s]!r} (ids[{s}])", row - int(off[s])


def check_states(
    states: np.ndarray,
    lengths: np.ndarray,
    ids: Sequence[str],
    columns: Sequence[str],
    optional: frozenset[str],
    kind: str,
) -> None:
    """The object form's rules for every set at once: required values finite, no infinity in an optional
    column (NaN: absent), t_s strictly increasing within each set. ValueError("data: ...") naming the set."""
    n_req = sum(c not in optional for c in columns)
    if any(c in optional for c in columns[:n_req]):
        raise AssertionError(f"{columns}: the required columns must come first")  # both kinds' layouts do
    off = offsets(lengths)
    # One reduction over the required columns (NaN and inf stay non-finite through x * 0, and a slice of
    # leading columns is a view: no copy), one test over the optional ones.
    with np.errstate(invalid="ignore"):  # inf * 0 is NaN on purpose
        total = float(np.add.reduce(states[:, :n_req] * 0.0, axis=None))
    if not math.isfinite(total) or np.isinf(states[:, n_req:]).any():
        bad = ~np.isfinite(states)
        bad[:, n_req:] &= ~np.isnan(states[:, n_req:])  # NaN in an optional column: absent, not wrong
        row, col = (int(v) for v in np.argwhere(bad)[0])
        where, j = _where(off, ids, row, kind)
        raise ValueError(f"data: {where}, state {j}: {columns[col]} is {states[row, col]}, not a finite number")
    t = states[:, 0]
    step = t[1:] - t[:-1]
    ok = step > 0
    ok[off[1:-1] - 1] = True  # a set's first state follows the previous set's last: no order between sets
    if not ok.all():
        row = int(np.argmin(ok)) + 1
        where, j = _where(off, ids, row, kind)
        raise ValueError(
            f"data: {where}: timestamps must be strictly increasing: "
            f"t_s[{j}]={t[row]} follows t_s[{j - 1}]={t[row - 1]}"
        )


def select_sets(states: np.ndarray, lengths: np.ndarray, order: Sequence[int]) -> np.ndarray:
    """The rows of the sets `order` (indices), one after another."""
    off = offsets(lengths)
    lens = lengths[list(order)]
    starts = off[list(order)]
    # Row r of the output is row starts[set] + (r - out_offset[set]) of the input: one gather.
    base = np.repeat(starts - offsets(lens)[:-1], lens)
    return states[base + np.arange(int(lens.sum()))]


def _records(states: list[dict[str, Any]], columns: Sequence[str], optional: frozenset[str]) -> np.ndarray:
    """State dicts -> [n, len(columns)] float64; an optional value left out (or null) is NaN."""
    n = len(states)
    out = np.empty((n, len(columns)))
    req = [j for j, c in enumerate(columns) if c not in optional]
    # One conversion for every required value of every state (a flat stream of floats converts faster
    # than a row per state), then one per optional column.
    flat = np.fromiter(
        chain.from_iterable(map(itemgetter(*(columns[j] for j in req)), states)), dtype=np.float64, count=n * len(req)
    )
    out[:, req] = flat.reshape(n, len(req))
    for j, name in enumerate(columns):
        if name not in optional:
            continue
        try:
            out[:, j] = np.fromiter(map(methodcaller("get", name, math.nan), states), dtype=np.float64, count=n)
        except TypeError:  # a value given as null: the slower conversion turns None into NaN
            out[:, j] = np.array([s.get(name) for s in states], dtype=np.float64)
    return out


def flat_states(
    sets: Sequence[Sequence[Any] | StateColumns], columns: tuple[str, ...], optional: frozenset[str]
) -> tuple[np.ndarray, np.ndarray]:
    """Sets of states in the object or the column form (mixed freely) -> the block: ([N, 6] float64, lengths)."""
    lengths = np.fromiter(map(len, sets), dtype=np.int64, count=len(sets))
    cols = [s for s in sets if isinstance(s, StateColumns)]
    if len(cols) == len(sets):  # all columns: one conversion per column name over every set
        return stack(cols, columns), lengths
    if not cols:  # all objects: one pass over every state
        return _records([st for s in sets for st in s], columns, optional), lengths
    blocks = [s.matrix() if isinstance(s, StateColumns) else _records(list(s), columns, optional) for s in sets]
    return np.concatenate(blocks), lengths
