"""The block form's array machinery against slow, obviously correct references: a loop per state."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from service.contract import state_block
from service.contract.schemas import CandidateBlock, Participant, TrackBlock
from service.contract.state_columns import TrackColumns

TRACK = TrackColumns.COLUMNS
OPTIONAL = TrackColumns.OPTIONAL


def _reference_rows(sets: list[Any], columns: tuple[str, ...]) -> np.ndarray:
    """One row per state, one value per column, in a plain loop: NaN where a value is absent or null."""
    rows = []
    for states in sets:
        for st in states:  # a list of dicts, or columns read as dicts (their own reference, state_columns)
            rows.append([math.nan if st.get(c) is None else float(st[c]) for c in columns])
    return np.array(rows, dtype=np.float64).reshape(-1, len(columns))


def _random_sets(rng: np.random.Generator, n: int) -> list[list[dict[str, float | None]]]:
    out = []
    for _ in range(n):
        m = int(rng.integers(1, 9))
        t = np.cumsum(rng.uniform(0.05, 0.2, m))
        states: list[dict[str, float | None]] = []
        for k in range(m):
            s: dict[str, float | None] = {"t_s": float(t[k]), "x": float(rng.normal()), "y": float(rng.normal())}
            for c in ("heading", "vx", "vy"):
                r = rng.uniform()
                if r < 0.6:
                    s[c] = float(rng.normal())
                elif r < 0.8:
                    s[c] = None  # null: absent
                # else left out: absent
            states.append(s)
        out.append(states)
    return out


def _as_columns(states: list[dict[str, float | None]]) -> TrackColumns:
    cols: dict[str, Any] = {c: [s.get(c) for s in states] for c in TRACK}
    return TrackColumns.model_validate({c: v for c, v in cols.items() if any(x is not None for x in v)})


def _as_arrays(states: list[dict[str, float | None]]) -> TrackColumns:
    """As gRPC's packed columns arrive: float64 arrays, NaN where an optional value is absent, a column no state
    has left out."""
    cols = {c: [s.get(c) for s in states] for c in TRACK}
    given = {c: v for c, v in cols.items() if any(x is not None for x in v)}
    return TrackColumns.trusted({c: np.array([math.nan if x is None else x for x in v]) for c, v in given.items()})


@pytest.mark.parametrize("form", ["objects", "columns", "mixed", "arrays", "arrays and lists"])
def test_flat_states_is_the_loop_per_state(form: str) -> None:
    rng = np.random.default_rng(1)
    sets: list[Any] = _random_sets(rng, 12)
    if form in ("columns", "mixed"):
        sets = [_as_columns(s) if form == "columns" or i % 2 else s for i, s in enumerate(sets)]
    elif form != "objects":  # every set as arrays, or every other one (the column fast path, then the slow one)
        sets = [_as_arrays(s) if form == "arrays" or i % 2 else _as_columns(s) for i, s in enumerate(sets)]
    flat, lengths = state_block.flat_states(sets, TRACK, OPTIONAL)
    assert lengths.tolist() == [len(s) for s in sets]
    assert np.array_equal(flat, _reference_rows(sets, TRACK), equal_nan=True)


def test_select_sets_is_the_sets_one_after_another() -> None:
    rng = np.random.default_rng(2)
    lengths = rng.integers(1, 6, 9)
    states = rng.normal(size=(int(lengths.sum()), 6))
    order = [4, 0, 8, 2, 2, 7]
    off = np.concatenate([[0], np.cumsum(lengths)])
    want = np.concatenate([states[off[i] : off[i + 1]] for i in order])
    assert np.array_equal(state_block.select_sets(states, lengths, order), want)


def _reference_fault(states: np.ndarray, lengths: list[int], optional_cols: set[int]) -> tuple[int, int] | None:
    """(set, state) of the first fault, by a loop: first a non-finite required value or an infinite optional one
    (in row order), then a timestamp not above the one before it in the same set (the block's rule order)."""
    where = [(i, j) for i, n in enumerate(lengths) for j in range(n)]
    for row, vals in enumerate(states):
        for c, v in enumerate(vals):
            if (c in optional_cols and math.isinf(v)) or (c not in optional_cols and not math.isfinite(v)):
                return where[row]
    for row in range(1, len(states)):
        if where[row][1] > 0 and not states[row][0] > states[row - 1][0]:
            return where[row]
    return None


def test_check_states_finds_the_fault_the_loop_finds() -> None:
    rng = np.random.default_rng(3)
    for trial in range(300):
        lengths = [int(n) for n in rng.integers(1, 6, int(rng.integers(1, 6)))]
        n = sum(lengths)
        states = rng.normal(size=(n, 6))
        states[:, 0] = np.concatenate([np.cumsum(rng.uniform(0.1, 1.0, m)) for m in lengths])
        for _ in range(int(rng.integers(0, 3))):  # a few faults, or none
            r, c = int(rng.integers(n)), int(rng.integers(6))
            states[r, c] = rng.choice([math.nan, math.inf, -math.inf, states[max(r - 1, 0), 0]])
        ids = [f"s{i}" for i in range(len(lengths))]
        want = _reference_fault(states, lengths, {3, 4, 5})
        try:
            state_block.check_states(states, np.array(lengths), ids, TRACK, OPTIONAL, "track")
        except ValueError as exc:
            assert want is not None, (trial, str(exc))
            assert f"track 's{want[0]}' (ids[{want[0]}])" in str(exc) and str(exc).startswith("data: "), str(exc)
            assert f"state {want[1]}:" in str(exc) or f"t_s[{want[1]}]=" in str(exc), (want, str(exc))
        else:
            assert want is None, (trial, want)


def test_a_block_reads_as_its_states_and_its_views_as_the_object_form() -> None:
    rng = np.random.default_rng(4)
    sets = _random_sets(rng, 5)
    flat, lengths = state_block.flat_states(sets, TRACK, OPTIONAL)
    block = TrackBlock.of([f"p{i}" for i in range(5)], lengths, flat)
    assert np.array_equal(block.states(), flat, equal_nan=True)
    b64 = TrackBlock.model_validate_json(block.as_base64().model_dump_json())
    assert np.array_equal(b64.states(), flat, equal_nan=True) and b64.encoding == "base64-f64"
    # A participant whose track is in the block reads its own rows as the object form's state dicts.
    p = Participant(id="p2")
    object.__setattr__(p, "_rows", block.states()[int(lengths[:2].sum()) : int(lengths[:3].sum())])
    want = [{k: v for k, v in s.items() if v is not None} for s in sets[2]]
    assert list(p.track_states) == want
    with pytest.raises(ValueError, match="ids: candidate ids must be unique"):
        CandidateBlock.of(["a", "a"], [1, 1], np.array([[0.0, 0, 0, 1, 0, math.nan], [0.1, 0, 0, 1, 0, math.nan]]))
