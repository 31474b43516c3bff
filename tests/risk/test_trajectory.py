"""Heading resolution: the vectorised forward fill against the step-by-step loop it replaced."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from service.risk.trajectory import SLOW_SPEED_MPS, resolve_headings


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
