"""The candidate samplers against the step-by-step forms they replaced.

Heading resolution (a vectorised forward fill, was a loop over steps) and the padding of ragged
candidates (one gather, was a loop over candidates, as were the span check and the AV path's
cut at t0).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.risk.trajectory import (
    SLOW_SPEED_MPS,
    CandidateSpanError,
    CandidateStates,
    _interp_rows,
    av_path_at,
    resolve_headings,
    sample_candidates,
)


def _loop(velocity: np.ndarray, initial: np.ndarray) -> np.ndarray:
    """The previous form: the heading of v_k, or the previous step's while |v_k| < 0.1 m/s."""
    speed = np.hypot(velocity[..., 0], velocity[..., 1])
    raw = np.arctan2(velocity[..., 1], velocity[..., 0])
    out = np.empty_like(raw)
    prev = np.asarray(initial, dtype=np.float64)
    for k in range(raw.shape[1]):
        prev = np.where(speed[:, k] >= SLOW_SPEED_MPS, raw[:, k], prev)
        out[:, k] = prev
    return out


@settings(max_examples=200, deadline=None)
@given(
    n=st.integers(1, 70),
    k=st.integers(1, 60),
    scale=st.sampled_from([0.01, 0.07, 0.1, 1.0, 10.0]),
    still=st.floats(0.0, 1.0),
    seed=st.integers(0, 2**31),
)
def test_the_forward_fill_equals_the_loop(n: int, k: int, scale: float, still: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, k, 2)) * scale
    v[rng.random((n, k)) < still] = 0.0
    initial = rng.uniform(-np.pi, np.pi, n)
    np.testing.assert_array_equal(resolve_headings(v, initial), _loop(v, initial))


def test_a_candidate_that_never_moves_keeps_its_initial_heading() -> None:
    v = np.zeros((2, 5, 2))
    v[1, 2] = [0.0, 3.0]  # moves north at step 2, then stops again
    got = resolve_headings(v, np.array([0.3, -1.0]))
    np.testing.assert_array_equal(got[0], np.full(5, 0.3))
    np.testing.assert_allclose(got[1], [-1.0, -1.0, np.pi / 2, np.pi / 2, np.pi / 2])


def _pad_loop(rows: list[np.ndarray]) -> np.ndarray:
    """The previous padding: ragged [S_i, F] rows, each padded with its last entry, one at a time."""
    s_max = max(len(r) for r in rows)
    out = np.empty((len(rows), s_max, rows[0].shape[1]), dtype=np.float64)
    for i, r in enumerate(rows):
        out[i, : len(r)] = r
        out[i, len(r) :] = r[-1]
    return out


def _av_path_loop(
    t0: float, start: np.ndarray, times: list[np.ndarray], states: list[np.ndarray], tq: np.ndarray, h0: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The previous `av_path_at`: each candidate cut at t0 and prefixed with the AV's state, one at a time."""
    rows_t, rows_s = [], []
    for t, s in zip(times, states, strict=True):
        keep = t > t0 + 1e-9
        rows_t.append(np.concatenate([[t0], t[keep]])[:, None])
        rows_s.append(np.concatenate([start[None, :], s[keep, :4]]))
    tp, sp = _pad_loop(rows_t)[..., 0], _pad_loop(rows_s)
    vals = _interp_rows(tp, sp, tq)
    t_last = np.array([r[-1, 0] for r in rows_t])
    last = np.stack([r[-1] for r in rows_s])
    extra = np.clip(tq[None, :] - t_last[:, None], 0.0, None)
    beyond = extra > 0
    for c in (0, 1):
        vals[..., c] = np.where(beyond, last[:, None, c] + last[:, None, c + 2] * extra, vals[..., c])
    for c in (2, 3):
        vals[..., c] = np.where(beyond, last[:, None, c], vals[..., c])
    return vals[..., :2], vals[..., 2:4], resolve_headings(vals[..., 2:4], np.full(len(times), h0))


def _ragged(seed: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    rng = np.random.default_rng(seed)
    times, states = [], []
    for _ in range(int(rng.integers(1, 40))):
        s_len = int(rng.integers(1, 30))
        t = np.sort(rng.choice(np.arange(-10, 60), size=s_len, replace=False)) * 0.1
        st_ = rng.normal(0.0, 5.0, (s_len, 5))
        st_[rng.random(s_len) < 0.5, 4] = np.nan  # heading not given
        st_[rng.random(s_len) < 0.2, 2:4] = 0.0  # standing: the heading decides
        times.append(t)
        states.append(st_)
    return times, states


@pytest.mark.parametrize("seed", range(30))
def test_padding_and_the_av_path_equal_the_loops(seed: int) -> None:
    times, states = _ragged(seed)
    cands = CandidateStates.from_rows(times, states)
    np.testing.assert_array_equal(cands.times, _pad_loop([t[:, None] for t in times])[..., 0])
    np.testing.assert_array_equal(cands.states, _pad_loop(states))
    tq = np.linspace(0.0, 7.0, 71)
    start = np.array([1.0, -2.0, 3.0, 0.5])
    got = av_path_at(0.0, start, cands, tq, 0.3)
    want = _av_path_loop(0.0, start, times, states, tq, 0.3)
    for g, w in zip((got.position, got.velocity, got.heading), want, strict=True):
        np.testing.assert_allclose(g, w, rtol=0, atol=1e-12)


def test_the_span_check_names_the_first_short_candidate() -> None:
    t_ok, t_short = np.array([0.0, 1.0, 2.0]), np.array([0.0, 1.0])
    st_ = np.zeros((3, 5))
    cands = CandidateStates.from_rows([t_ok, t_short, t_short], [st_, st_[:2], st_[:2]])
    with pytest.raises(CandidateSpanError, match=r"candidates\[1\] \('b'\) spans t_s \[0, 1\]") as err:
        sample_candidates(cands, np.array([0.5, 2.0]), ["a", "b", "c"])
    assert err.value.index == 1
    sampled = sample_candidates(cands, np.array([0.5, 1.0]), ["a", "b", "c"])
    assert sampled.position.shape == (3, 2, 2)
