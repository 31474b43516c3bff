"""PORA: the fast batched implementation against the reference, and the properties SPEC section 6 implies."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from service.occupancy.grid import GridSpec
from service.risk.pora import PoraConfig, decide, pora
from service.risk.safety_box import BoxGeometry
from service.risk.trajectory import resolve_headings
from tests.risk.reference_pora import reference_pora

RES = 0.5
AV = (4.8, 1.9)
PARTS = (4.6, 1.9)


def fast(
    h,
    frame,
    x_min,
    y_min,
    pos,
    vel,
    init_heading=0.0,
    av=AV,
    parts=PARTS,
    beta=1.0,
    res=RES,
    weighting="linear",
    backend="auto",
    lattice_res=None,
):
    _, rows, cols = h.shape
    geo = GridSpec(res, rows, cols, x_min, y_min, *frame)
    heading = resolve_headings(vel, np.full(pos.shape[0], init_heading))
    return pora(
        torch.as_tensor(h, dtype=torch.float32),
        geo,
        pos,
        vel,
        heading,
        BoxGeometry(*av, *parts),
        PoraConfig(beta=beta, weighting=weighting, resolution_m=lattice_res),
        backend=backend,
    )


def straight(n: int, speed: float, k: int = 6, dt: float = 0.5, y: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    t = (np.arange(k) + 1) * dt
    pos = np.zeros((n, k, 2))
    pos[..., 0] = speed * t
    pos[..., 1] = y
    vel = np.zeros((n, k, 2))
    vel[..., 0] = speed
    return pos, vel


def random_case(rng: np.random.Generator, n: int = 3, k: int = 4, rows: int = 60, cols: int = 70):
    h = rng.random((k, rows, cols)).astype(np.float32) ** 3
    frame = (rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-math.pi, math.pi))
    x_min, y_min = -8.0, -15.0
    # candidates in the world near the frame's origin, random speeds and turns
    pos = np.zeros((n, k, 2))
    vel = np.zeros((n, k, 2))
    for i in range(n):
        theta = frame[2] + rng.uniform(-0.5, 0.5)
        speed = rng.uniform(0.0, 8.0)
        p = np.array(frame[:2]) + rng.normal(0, 2, 2)
        for j in range(k):
            theta += rng.uniform(-0.2, 0.2)
            v = speed * np.array([math.cos(theta), math.sin(theta)])
            if rng.random() < 0.2:
                v = v * 0.001  # a slow step keeps the previous heading
            p = p + v * 0.5
            pos[i, j], vel[i, j] = p, v
    return h, frame, x_min, y_min, pos, vel


@pytest.mark.parametrize("backend", ["fused", "torch"])
@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("beta", [0.0, 1.0, 2.5])
def test_fast_matches_reference(seed: int, beta: float, backend: str) -> None:
    rng = np.random.default_rng(seed)
    h, frame, x_min, y_min, pos, vel = random_case(rng)
    out = fast(h, frame, x_min, y_min, pos, vel, init_heading=0.3, beta=beta, backend=backend)
    ref = reference_pora(h, frame, x_min, y_min, RES, pos, vel, 0.3, AV, PARTS, beta=beta)
    for i, r in enumerate(ref):
        np.testing.assert_allclose(out.per_step[i], r["per_step"], atol=1e-5)
        assert out.score[i] == pytest.approx(r["score"], abs=1e-5)
        assert out.coverage[i] == pytest.approx(r["coverage"], abs=1e-9)
        if r["score"] > 1e-4:
            assert out.peak_step[i] == r["peak_step"] or abs(out.per_step[i][r["peak_step"]] - r["score"]) < 1e-5


def test_zero_heatmaps_score_zero() -> None:
    pos, vel = straight(4, 10.0)
    out = fast(np.zeros((6, 192, 192), np.float32), (0, 0, 0), -24, -48, pos, vel)
    assert np.all(out.score == 0) and np.all(out.per_step == 0)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), beta=st.floats(0.0, 6.0))
def test_scores_stay_in_unit_interval(seed: int, beta: float) -> None:
    rng = np.random.default_rng(seed)
    h, frame, x_min, y_min, pos, vel = random_case(rng, n=4)
    h = np.where(rng.random(h.shape) < 0.3, 1.0, h).astype(np.float32)
    out = fast(h, frame, x_min, y_min, pos, vel, beta=beta)
    assert np.all(out.per_step >= 0) and np.all(out.per_step <= 1 + 1e-6)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_more_occupancy_never_lowers_the_score_without_cox(seed: int) -> None:
    rng = np.random.default_rng(seed)
    h, frame, x_min, y_min, pos, vel = random_case(rng)
    more = np.clip(h + rng.random(h.shape).astype(np.float32) * 0.5, 0, 1)
    base = fast(h, frame, x_min, y_min, pos, vel, beta=0.0).score
    assert np.all(fast(more, frame, x_min, y_min, pos, vel, beta=0.0).score >= base - 1e-6)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), beta=st.floats(0.1, 4.0))
def test_more_occupancy_at_the_last_step_never_lowers_the_score(seed: int, beta: float) -> None:
    # With beta > 0 more occupancy at step k-1 discounts step k by design (a participant that was
    # already there is expected); at the last step nothing follows, so more can only raise the score.
    rng = np.random.default_rng(seed)
    h, frame, x_min, y_min, pos, vel = random_case(rng)
    more = h.copy()
    more[-1] = np.clip(more[-1] + rng.random(more[-1].shape) * 0.5, 0, 1)
    base = fast(h, frame, x_min, y_min, pos, vel, beta=beta).score
    assert np.all(fast(more, frame, x_min, y_min, pos, vel, beta=beta).score >= base - 1e-6)


@settings(max_examples=20, deadline=None)
@given(
    seed=st.integers(0, 10_000), angle=st.floats(-math.pi, math.pi), tx=st.floats(-500, 500), ty=st.floats(-500, 500)
)
def test_rigid_motion_of_the_whole_input_leaves_scores_unchanged(seed: int, angle: float, tx: float, ty: float) -> None:
    rng = np.random.default_rng(seed)
    h, frame, x_min, y_min, pos, vel = random_case(rng)
    c, s = math.cos(angle), math.sin(angle)
    rot = np.array([[c, -s], [s, c]])
    ox, oy, yaw = frame
    new_origin = rot @ np.array([ox, oy]) + np.array([tx, ty])
    new_frame = (float(new_origin[0]), float(new_origin[1]), yaw + angle)
    pos2 = pos @ rot.T + np.array([tx, ty])
    vel2 = vel @ rot.T
    a = fast(h, frame, x_min, y_min, pos, vel, init_heading=0.2)
    b = fast(h, new_frame, x_min, y_min, pos2, vel2, init_heading=0.2 + angle)
    np.testing.assert_allclose(a.per_step, b.per_step, atol=2e-4)
    np.testing.assert_allclose(b.peak_xy[a.score > 1e-3], (a.peak_xy @ rot.T + [tx, ty])[a.score > 1e-3], atol=1e-3)


def test_permuting_candidates_permutes_results() -> None:
    rng = np.random.default_rng(3)
    h, frame, x_min, y_min, pos, vel = random_case(rng, n=6)
    perm = rng.permutation(6)
    a = fast(h, frame, x_min, y_min, pos, vel)
    b = fast(h, frame, x_min, y_min, pos[perm], vel[perm])
    np.testing.assert_allclose(b.per_step, a.per_step[perm], atol=1e-7)
    np.testing.assert_allclose(b.coverage, a.coverage[perm])


def test_beta_zero_is_max_of_collision_probability_times_occupancy() -> None:
    rng = np.random.default_rng(11)
    h, frame, x_min, y_min, pos, vel = random_case(rng)
    out = fast(h, frame, x_min, y_min, pos, vel, beta=0.0)
    ref = reference_pora(h, frame, x_min, y_min, RES, pos, vel, 0.0, AV, PARTS, beta=0.0)
    np.testing.assert_allclose(out.per_step, [r["per_step"] for r in ref], atol=1e-5)


@pytest.mark.parametrize("p", [0.2, 0.5, 0.9])
def test_uniform_occupancy_under_a_slow_av(p: float) -> None:
    pos, vel = straight(1, 0.05)
    out = fast(np.full((6, 192, 192), p, np.float32), (0, 0, 0), -24, -48, pos, vel, beta=1.0)
    np.testing.assert_allclose(out.per_step[0], [p] + [p / math.e] * 5, rtol=1e-5)


def test_occupancy_appearing_in_the_guaranteed_collision_area_brakes() -> None:
    pos, vel = straight(1, 5.0)
    h = np.zeros((6, 192, 192), np.float32)
    # step 2's AV position: x = 5 m/s * 1.0 s; the cells around it (the grid frame is the world here)
    col = int((5.0 + 24) / RES)
    row = int((0.0 + 48) / RES)
    h[1, row - 2 : row + 3, col - 3 : col + 4] = 1.0
    out = fast(h, (0, 0, 0), -24, -48, pos, vel, beta=1.0)
    assert out.per_step[0, 1] == pytest.approx(1.0, abs=1e-6)
    assert decide(float(out.score[0])) == "brake"
    assert out.peak_step[0] == 1


def test_occupancy_beyond_the_lateral_edge_scores_zero() -> None:
    pos, vel = straight(1, 10.0)
    h = np.zeros((6, 192, 192), np.float32)
    s_half = (AV[1] + PARTS[0]) / 2  # 3.25 m
    row_lo = int((s_half + 1.0 + 48) / RES)  # a full metre past the edge, beyond any bilinear blend
    h[:, row_lo:, :] = 1.0
    h[:, : int((-s_half - 1.0 + 48) / RES), :] = 1.0
    out = fast(h, (0, 0, 0), -24, -48, pos, vel)
    assert out.score[0] == 0.0


def test_stopping_sight_distance_extends_the_box_at_speed() -> None:
    # A participant 25 m ahead of the AV's position at every step, on its path.
    def heat(speed: float) -> np.ndarray:
        pos, _ = straight(1, speed)
        h = np.zeros((6, 192, 192), np.float32)
        for k in range(6):
            col = int((pos[0, k, 0] + 25.0 + 24) / RES)
            if col < 190:
                h[k, 94:98, col : col + 3] = 0.8
        return h

    for speed, expect_positive in ((20.0, True), (1.4, False)):
        pos, vel = straight(1, speed)
        out = fast(heat(speed), (0, 0, 0), -24, -48, pos, vel, beta=0.0)
        assert bool(out.score[0] > 0.05) is expect_positive, (speed, out.score)


def test_decision_thresholds() -> None:
    assert decide(0.64) == "continue"
    assert decide(0.65) == "abort"
    assert decide(0.9) == "brake"
    assert decide(0.5, abort_threshold=0.4, brake_threshold=0.45) == "brake"


def test_every_weighting_the_contract_names_has_its_function() -> None:
    from service.contract.schemas import WEIGHTING_NAMES
    from service.risk.collision_probability import WEIGHTINGS

    assert set(WEIGHTINGS) == set(WEIGHTING_NAMES)


@pytest.mark.parametrize("weighting", ["linear", "quadratic", "cosine", "uniform"])
def test_separable_weights_equal_the_general_form(weighting: str) -> None:
    from service.risk.collision_probability import axis_weights, collision_probability

    box = BoxGeometry(*AV, 10.0, 0.7)  # a truck among the others, a cyclist the narrowest
    u = np.arange(-14, 60) * 0.5
    s = np.arange(-13, 14) * 0.5
    front = np.array([30.0])
    w_u, w_s = axis_weights(u, s, front, box, weighting)
    general = collision_probability(u[:, None], s[None, :], front[0], box, weighting)
    inside = (u[:, None] >= box.u_back) & (np.abs(s)[None, :] <= box.s_half)
    np.testing.assert_allclose(np.minimum(w_u[0][:, None], w_s[None, :])[inside], general[inside], atol=1e-6)
    assert general[np.abs(u) <= box.phi_u_half][:, np.abs(s) <= box.phi_s_half].min() == 1.0


def test_a_huge_safety_box_costs_no_more_than_the_heatmap_it_can_see() -> None:
    # 200 m/s gives a 6 km stopping distance; offsets beyond the heatmap read 0, so the lattice stops there.
    from service.risk.pora import collision_terms

    h = np.random.default_rng(0).random((6, 192, 192)).astype(np.float32)
    geo = GridSpec(RES, 192, 192, -24.0, -48.0)
    box = BoxGeometry(*AV, *PARTS)
    for speed in (30.0, 200.0):
        pos, vel = straight(4, speed, dt=0.05)
        heading = resolve_headings(vel, np.zeros(4))
        terms = collision_terms(torch.as_tensor(h), geo, pos, vel, heading, box, PoraConfig())
        assert terms.u.numel() <= (96.0 * math.sqrt(2) + 2 * RES) / RES + 2
        out = fast(h, (0, 0, 0), -24, -48, pos, vel)
        assert np.all(out.coverage < 1.0) and np.all(out.score > 0)


def _fused_vs_torch_tolerance(beta: float) -> float:
    """How far the two PORA backends may differ, from float32 arithmetic alone.

    Both sample the heatmap bilinearly at lattice points whose cell coordinates are computed in
    float32: a rotation and a translation of metre coordinates (|x| < 128 m here: a few roundings
    of at most ulp(128 m) / 2 = 3.8e-6 m = 7.6e-6 cells at 0.5 m) and the division into cells
    (ulp(128 cells) / 2 = 3.8e-6 cells): at most about 1.2e-5 cells each. Heatmap values lie in
    [0, 1], so bilinear interpolation moves by at most the coordinate error (its slope is at most
    one per cell); P(C|O) <= 1 only scales that down. So each backend is within 1.2e-5 of the
    exact value and they are within 2.4e-5 of each other; the Cox factor exp(beta (dP - 1)),
    dP in [-1, 1], has slope at most beta in dP, which takes two such samples: up to
    (1 + 2 beta) times more.
    """
    return 2.5e-5 * (1.0 + 2.0 * beta)


def test_the_backend_tolerance_rejects_a_shifted_lattice() -> None:
    # The counter-test: a lattice off by a millimetre (0.002 cells; an origin or half-cell slip
    # in one backend) moves the scores far more than float32 rounding can.
    rng = np.random.default_rng(5)
    h, frame, x_min, y_min, pos, vel = random_case(rng, n=5, k=5)
    ref = fast(h, frame, x_min, y_min, pos, vel, beta=1.0, backend="torch")
    shifted = fast(h, frame, x_min + 1e-3, y_min, pos, vel, beta=1.0, backend="fused")
    assert np.abs(shifted.per_step - ref.per_step).max() > _fused_vs_torch_tolerance(1.0)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    beta=st.sampled_from([0.0, 0.5, 1.0, 4.0]),
    speed_scale=st.sampled_from([0.2, 1.0, 4.0, 30.0]),
    lattice_res=st.sampled_from([None, 0.35, 0.8]),
    sparse=st.booleans(),
)
def test_fused_kernel_matches_the_batched_torch_form(
    seed: int, beta: float, speed_scale: float, lattice_res: float | None, sparse: bool
) -> None:
    # The CPU kernel (branch and bound over lattice columns) and the device-generic torch form
    # compute the same quantities: every score, step value and coverage agrees, whatever the
    # speed (lattices clipped by the extent), resolution, beta and sparsity.
    rng = np.random.default_rng(seed)
    h, frame, x_min, y_min, pos, vel = random_case(rng, n=5, k=5)
    pos = np.array(frame[:2]) + (pos - np.array(frame[:2])) * speed_scale
    vel = vel * speed_scale
    if sparse:
        h = np.where(rng.random(h.shape) < 0.9, 0.0, h).astype(np.float32)
    args = (h, frame, x_min, y_min, pos, vel)
    kw = {"init_heading": 0.3, "beta": beta, "lattice_res": lattice_res}
    fused = fast(*args, backend="fused", **kw)
    ref = fast(*args, backend="torch", **kw)
    tol = _fused_vs_torch_tolerance(beta)
    np.testing.assert_allclose(fused.per_step, ref.per_step, atol=tol)
    np.testing.assert_allclose(fused.score, ref.score, atol=tol)
    np.testing.assert_allclose(fused.coverage, ref.coverage, atol=1e-12)
    np.testing.assert_array_equal(fused.peak_step[ref.score > 1e-4], ref.peak_step[ref.score > 1e-4])


def test_fused_kernel_breaks_ties_like_torch_argmax() -> None:
    # Uniform occupancy: every cell of phi ties at P(C|O) = 1; both forms report the first cell
    # in the lattice's row-major order, so the explanation does not depend on the backend.
    h = np.ones((4, 80, 80), np.float32)
    pos, vel = straight(3, 2.0, k=4)
    a = fast(h, (0, 0, 0), -20, -20, pos, vel, beta=0.0, backend="fused")
    b = fast(h, (0, 0, 0), -20, -20, pos, vel, beta=0.0, backend="torch")
    np.testing.assert_array_equal(a.peak_step, b.peak_step)
    np.testing.assert_allclose(a.peak_xy, b.peak_xy, atol=1e-9)


def test_unknown_backend_is_refused() -> None:
    pos, vel = straight(1, 5.0)
    with pytest.raises(ValueError, match="backend"):
        fast(np.zeros((6, 40, 40), np.float32), (0, 0, 0), -10, -10, pos, vel, backend="cuda-magic")


def test_fused_kernel_over_many_candidates_matches_torch() -> None:
    # 64 candidates on the benchmark's grid: the CPU path runs them in several cache-sized chunks.
    rng = np.random.default_rng(3)
    h = (rng.random((6, 192, 192)) ** 4).astype(np.float32)
    n = 64
    heading = rng.uniform(-0.6, 0.6, n)[:, None] * np.ones(6)
    speed = rng.uniform(2.0, 20.0, n)[:, None]
    t = (np.arange(6) + 1) * 0.5
    pos = np.stack([speed * t * np.cos(heading), speed * t * np.sin(heading)], -1)
    vel = np.stack([speed * np.cos(heading), speed * np.sin(heading)], -1)
    a = fast(h, (0, 0, 0), -24, -48, pos, vel, backend="fused")
    b = fast(h, (0, 0, 0), -24, -48, pos, vel, backend="torch")
    # The derivation of _fused_vs_torch_tolerance, on a 192-cell grid (ulp(192 cells) / 2 = 7.6e-6).
    np.testing.assert_allclose(a.per_step, b.per_step, atol=_fused_vs_torch_tolerance(1.0))
    np.testing.assert_allclose(a.coverage, b.coverage, atol=1e-12)
    np.testing.assert_allclose(a.peak_xy, b.peak_xy, atol=1e-6)


def test_every_kernel_keeps_one_compiled_signature() -> None:
    # Strided or float32 inputs must not compile a second specialisation (seconds, on a live request).
    from service.risk import pora_fused

    rng = np.random.default_rng(5)
    h = rng.random((4, 60, 70)).astype(np.float32)
    pos, vel = straight(3, 6.0, k=4)
    wide = np.concatenate([pos, vel], axis=-1)  # a [N, K, 4] array whose [..., :2] is a strided view
    fast(h, (0, 0, 0), -8, -15, wide[..., :2], wide[..., 2:].astype(np.float32))
    fast(h, (0, 0, 0), -8, -15, pos, vel)
    for kernel in (pora_fused.lattice_points, pora_fused.lattice_max, pora_fused.summarise):
        assert len(kernel.signatures) == 1, kernel
