"""TTC-1 and TTC-2 against closed forms and a brute-force search; statuses; density."""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.contract.schemas import SurrogatesRequest
from service.engine import Engine
from service.occupancy.rectangles import corners, overlap
from tests.scenes import constant_candidate, participant, scene

ENGINE = Engine()
L_AV, W_AV = 4.6, 1.9


def run(body_scene: dict, cands: list[dict], metrics=("ttc1", "ttc2", "density"), horizon: float = 5.0):
    req = SurrogatesRequest.model_validate(
        {"scene": body_scene, "candidates": cands, "metrics": list(metrics), "horizon_s": horizon}
    )
    return {r.id: r for r in ENGINE.surrogates(req).results}


def test_rear_end_twenty_metres_at_twenty_versus_ten() -> None:
    gap = 20.0
    lead_x = L_AV / 2 + gap + 4.6 / 2
    sc = scene(participant("av", 0, 0, 0, 20.0, length=L_AV, width=W_AV), participant("lead", lead_x, 0, 0, 10.0))
    res = run(sc, [constant_candidate("keep", 0, 0, 0, 20.0)])["keep"]
    assert res.ttc1.status == "finite" and res.ttc1.ttc_s == pytest.approx(2.0, abs=1e-9)
    assert res.ttc2.status == "finite" and res.ttc2.ttc_s == pytest.approx(2.0, abs=1e-3)
    assert res.ttc2.risk == pytest.approx(1 - 2.0 / 5.0, abs=1e-3)


def test_ttc1_extrapolates_a_braking_leader_at_constant_velocity() -> None:
    # Issue 16: leader 24.5 m ahead centre to centre (4.5 m cars), 10 m/s braking at -2 m/s^2, AV at 20 m/s.
    # Hayward: gap / closing speed = (24.5 - 4.5) / (20 - 10) = 2.0 s; with the braking propagated it would be 1.708 s.
    sc = scene(
        participant("av", 0, 0, 0, 20.0, length=4.5, width=W_AV),
        participant("lead", 24.5, 0, 0, 10.0, length=4.5, width=1.9, accel=-2.0),
    )
    res = run(sc, [constant_candidate("keep", 0, 0, 0, 20.0)], metrics=("ttc1", "ttc2"))["keep"]
    assert res.ttc1.status == "finite" and res.ttc1.ttc_s == pytest.approx(2.0, abs=1e-6)
    # TTC-2 keeps the deceleration: gap(t) = 20 - 10 t - t^2 -> t = -5 + sqrt(45).
    assert res.ttc2.ttc_s == pytest.approx(-5.0 + math.sqrt(45.0), abs=2e-3)


def test_braking_leader_closed_form() -> None:
    # Leader at 15 m/s braking at 4 m/s^2 (stops at 3.75 s after 28.125 m); AV at 15 m/s constant.
    gap, v, b = 12.0, 15.0, 4.0
    lead_x = L_AV / 2 + gap + 4.6 / 2
    sc = scene(participant("av", 0, 0, 0, v, length=L_AV, width=W_AV), participant("lead", lead_x, 0, 0, v, accel=-b))
    res = run(sc, [constant_candidate("keep", 0, 0, 0, v)], metrics=("ttc2",))["keep"]
    # gap(t) = gap - v t + (v t - b t^2 / 2) = gap - b t^2 / 2 -> t = sqrt(2 gap / b) (before the leader stops)
    expected = math.sqrt(2 * gap / b)
    assert expected < v / b
    assert res.ttc2.ttc_s == pytest.approx(expected, abs=2e-3)


def test_crossing_vehicle() -> None:
    # A vehicle heading north crosses the AV's lane 30 m ahead; the AV drives east at 10 m/s.
    v_av, v_x = 10.0, 8.0
    sc = scene(
        participant("av", 0, 0, 0, v_av, length=L_AV, width=W_AV),
        participant("cross", 30.0, -20.0, math.pi / 2, v_x),
    )
    res = run(sc, [constant_candidate("keep", 0, 0, 0, v_av)], metrics=("ttc2", "ttc1"))["keep"]
    # Brute force on a 1 ms clock with corner-in-polygon checks, independent of the SAT code.
    t_hit = None
    for i in range(5001):
        t = i * 1e-3
        a = corners(np.array(v_av * t), np.array(0.0), np.array(0.0), np.array(L_AV), np.array(W_AV))
        b = corners(np.array(30.0), np.array(-20.0 + v_x * t), np.array(math.pi / 2), np.array(4.6), np.array(1.9))
        if _polygons_intersect(a, b):
            t_hit = t
            break
    assert t_hit is not None
    assert res.ttc2.ttc_s == pytest.approx(t_hit, abs=2e-3)


def test_cut_in_against_brute_force() -> None:
    # A vehicle in the left lane, slower, turning into the AV's lane.
    sc = scene(
        participant("av", 0, 0, 0, 16.0, length=L_AV, width=W_AV),
        participant("cut", 14.0, 3.5, -0.12, 11.0, yaw_rate=0.0),
    )
    res = run(sc, [constant_candidate("keep", 0, 0, 0, 16.0)], metrics=("ttc2",))["keep"]
    t_hit = None
    for i in range(5001):
        t = i * 1e-3
        a = corners(np.array(16.0 * t), np.array(0.0), np.array(0.0), np.array(L_AV), np.array(W_AV))
        bx, by = 14.0 + 11.0 * math.cos(-0.12) * t, 3.5 + 11.0 * math.sin(-0.12) * t
        b = corners(np.array(bx), np.array(by), np.array(-0.12), np.array(4.6), np.array(1.9))
        if _polygons_intersect(a, b):
            t_hit = t
            break
    assert t_hit is not None and res.ttc2.status == "finite"
    assert res.ttc2.ttc_s == pytest.approx(t_hit, abs=2e-3)


def test_standstill_is_no_conflict() -> None:
    sc = scene(participant("av", 0, 0, 0, 0.0, length=L_AV, width=W_AV), participant("lead", 8.0, 0, 0, 0.0))
    res = run(sc, [constant_candidate("stay", 0, 0, 0, 0.0)])["stay"]
    assert res.ttc1.status == "none" and res.ttc1.ttc_s is None and res.ttc1.risk == 0.0
    assert res.ttc2.status == "none" and res.ttc2.ttc_s is None


def test_overlapping_now_and_undefined() -> None:
    sc = scene(participant("av", 0, 0, 0, 5.0, length=L_AV, width=W_AV), participant("on", 1.0, 0.5, 0.3, 5.0))
    res = run(sc, [constant_candidate("keep", 0, 0, 0, 5.0)])["keep"]
    assert res.ttc1.status == "overlapping" and res.ttc1.ttc_s == 0.0 and res.ttc1.risk == 1.0
    assert res.ttc2.status == "overlapping" and res.ttc2.ttc_s == 0.0
    alone = scene(participant("av", 0, 0, 0, 5.0))
    res = run(alone, [constant_candidate("keep", 0, 0, 0, 5.0)], metrics=("ttc1", "ttc2"))["keep"]
    assert res.ttc1.status == "undefined" and res.ttc2.status == "undefined"


def test_braking_candidate_avoids_the_two_dimensional_conflict() -> None:
    gap = 20.0
    sc = scene(
        participant("av", 0, 0, 0, 20.0, length=L_AV, width=W_AV), participant("lead", L_AV / 2 + gap + 2.3, 0, 0, 10.0)
    )
    res = run(sc, [constant_candidate("keep", 0, 0, 0, 20.0), constant_candidate("brake", 0, 0, 0, 20.0, accel=-6.0)])
    assert res["keep"].ttc2.ttc_s == pytest.approx(2.0, abs=1e-3)
    assert res["brake"].ttc2.status == "none"
    # Hayward's TTC-1 is instantaneous: at t0 both candidates close at 10 m/s.
    assert res["brake"].ttc1.ttc_s == pytest.approx(2.0, abs=1e-9)


def test_ttc1_ignores_vehicles_outside_the_corridor() -> None:
    sc = scene(participant("av", 0, 0, 0, 20.0, length=L_AV, width=W_AV), participant("side", 20.0, 3.5, 0, 5.0))
    res = run(sc, [constant_candidate("keep", 0, 0, 0, 20.0)], metrics=("ttc1", "ttc2"))["keep"]
    assert res.ttc1.status == "none"
    assert res.ttc2.status == "none"


def test_density_is_the_largest_occupancy_under_the_footprint() -> None:
    # A stopped vehicle 25 m ahead: keeping 10 m/s runs into it within the heatmap horizon.
    sc = scene(participant("av", 0, 0, 0, 10.0, length=L_AV, width=W_AV), participant("stopped", 25.0, 0, 0, 0.0))
    res = run(
        sc,
        [constant_candidate("keep", 0, 0, 0, 10.0), constant_candidate("swerve", 0, 0, 0.6, 10.0)],
        metrics=("density",),
    )
    assert 0.15 < res["keep"].density.value <= 1.0
    assert res["swerve"].density.value < res["keep"].density.value


def test_sat_overlap_matches_brute_force() -> None:
    rng = np.random.default_rng(0)
    for _ in range(400):
        a = rng.uniform(-3, 3, 2), rng.uniform(-math.pi, math.pi), rng.uniform(0.5, 5), rng.uniform(0.5, 3)
        b = rng.uniform(-3, 3, 2), rng.uniform(-math.pi, math.pi), rng.uniform(0.5, 5), rng.uniform(0.5, 3)
        fast_hit = bool(overlap(a[0][0], a[0][1], a[1], a[2], a[3], b[0][0], b[0][1], b[1], b[2], b[3]))
        ca = corners(np.array(a[0][0]), np.array(a[0][1]), np.array(a[1]), np.array(a[2]), np.array(a[3]))
        cb = corners(np.array(b[0][0]), np.array(b[0][1]), np.array(b[1]), np.array(b[2]), np.array(b[3]))
        assert fast_hit == _polygons_intersect(ca, cb)


def _inside(p: np.ndarray, poly: np.ndarray) -> bool:
    sign = None
    for i in range(4):
        a, b = poly[i], poly[(i + 1) % 4]
        cross = (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])
        if abs(cross) < 1e-12:
            continue
        if sign is None:
            sign = cross > 0
        elif (cross > 0) != sign:
            return False
    return True


def _segments_cross(p1, p2, q1, q2) -> bool:
    def orient(a, b, c):
        return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])

    d1, d2 = orient(q1, q2, p1), orient(q1, q2, p2)
    d3, d4 = orient(p1, p2, q1), orient(p1, p2, q2)
    return (d1 * d2 <= 0) and (d3 * d4 <= 0)


def _polygons_intersect(a: np.ndarray, b: np.ndarray) -> bool:
    if any(_inside(p, b) for p in a) or any(_inside(p, a) for p in b):
        return True
    return any(_segments_cross(a[i], a[(i + 1) % 4], b[j], b[(j + 1) % 4]) for i in range(4) for j in range(4))
