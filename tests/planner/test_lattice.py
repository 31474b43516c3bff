"""The lattice and the cost against the slow reference, and the physics they promise."""

from __future__ import annotations

import math
import struct
from typing import Any

import numpy as np
import pytest

from service.contract.grpc_stubs import pora_pb2 as pb
from sim_client.planner import wire
from sim_client.planner.cost import CostWeights, off_road, total_cost
from sim_client.planner.lattice import (
    FrenetState,
    LatticeConfig,
    build_lattice,
    reference_line,
    to_frenet,
)
from tests.planner import reference_planner as ref_impl

CFG = LatticeConfig()


def _road(kind: str):
    if kind == "straight":
        xy = np.array([[0.0, 0.0], [300.0, 0.0]])
    else:  # a right-angle left turn at x = 100
        xy = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 200.0]])
    margins = np.tile([[1.6, 4.8]], (len(xy), 1))  # one lane to the left of the reference lane
    return reference_line(xy, margins)


@pytest.mark.parametrize("kind", ["straight", "turn"])
@pytest.mark.parametrize(
    "start",
    [
        FrenetState(10.0, 12.0, 0.0, 0.0, 0.0, 0.0),
        FrenetState(60.0, 8.0, -1.0, 0.4, 0.3, 0.2),
        FrenetState(5.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    ],
)
def test_lattice_matches_the_slow_reference(kind: str, start: FrenetState) -> None:
    road = _road(kind)
    lat = build_lattice(CFG, road, start, 7.0, 13.89)
    want = ref_impl.lattice(CFG, road, start, 7.0, 13.89, 3.2)
    assert len(lat) == len(want) + 1 and lat.ids[-1] == "stop"
    assert len(lat) >= 45
    for c, (cid, st, fr, jerk, lat_acc, ok) in enumerate(want):
        assert lat.ids[c] == cid
        np.testing.assert_allclose(lat.states[c], st, atol=1e-6)
        np.testing.assert_allclose(lat.frenet[c], fr, atol=1e-6)
        np.testing.assert_allclose(lat.jerk[c], jerk, atol=1e-6)
        np.testing.assert_allclose(lat.lat_accel[c], lat_acc, atol=1e-6)
        assert bool(lat.feasible[c]) == ok, cid


def test_states_are_3_s_at_10_hz_and_kinematically_consistent() -> None:
    road = _road("straight")
    lat = build_lattice(CFG, road, FrenetState(10.0, 10.0, 0.0, 0.0, 0.0, 0.0), 2.0, 13.89)
    assert lat.states.shape == (len(lat), 30, 6)
    np.testing.assert_allclose(lat.states[0, :, 0], 2.0 + 0.1 * np.arange(1, 31))
    # Lane keep at the current speed is a straight line at 10 m/s along +x.
    keep = lat.ids.index("v10.4_d+0.00_T3.0")
    assert abs(lat.states[keep, -1, 2]) < 1e-9 and lat.feasible[keep]
    # Positions agree with the velocities (trapezoidal integration), for every feasible candidate.
    for c in np.flatnonzero(lat.feasible):
        xy = lat.states[c, :, 1:3]
        v = lat.states[c, :, 3:5]
        step = np.diff(xy, axis=0)
        np.testing.assert_allclose(step, 0.05 * (v[1:] + v[:-1]), atol=0.05)


def test_feasible_candidates_respect_the_limits_measured_in_the_plane() -> None:
    road = _road("turn")
    lat = build_lattice(CFG, road, FrenetState(80.0, 10.0, 0.0, 0.0, 0.0, 0.0), 0.0, 13.89)
    assert lat.feasible.sum() >= 5
    for c in np.flatnonzero(lat.feasible[:-1]):
        speed = np.hypot(lat.states[c, :, 3], lat.states[c, :, 4])
        acc = np.diff(speed) / CFG.dt_s
        assert acc.max() <= CFG.max_accel_mps2 + 0.3 and acc.min() >= -CFG.max_decel_mps2 - 0.3
        assert np.abs(lat.lat_accel[c]).max() <= CFG.max_lat_accel_mps2


def test_the_emergency_stop_stops_within_its_braking_distance() -> None:
    road = _road("straight")
    lat = build_lattice(CFG, road, FrenetState(0.0, 12.0, 0.0, 0.5, 0.0, 0.0), 0.0, 13.89)
    stop = lat.states[-1]
    assert np.hypot(stop[-1, 3], stop[-1, 4]) == 0.0
    assert stop[-1, 1] == pytest.approx(12.0**2 / (2 * CFG.max_decel_mps2))
    assert np.allclose(stop[:, 2], 0.5)


def test_adjacent_lanes_only_where_the_road_has_them() -> None:
    xy = np.array([[0.0, 0.0], [300.0, 0.0]])
    one_lane = reference_line(xy, np.tile([[1.6, 1.6]], (2, 1)))
    three = reference_line(xy, np.tile([[4.8, 4.8]], (2, 1)))
    start = FrenetState(10.0, 10.0, 0.0, 0.0, 0.0, 0.0)
    ends = lambda lat: {round(float(d), 2) for d in lat.frenet[:-1, -1, 3]}  # noqa: E731
    assert ends(build_lattice(CFG, one_lane, start, 0.0, 13.89)) == {-0.75, 0.0, 0.75}
    assert ends(build_lattice(CFG, three, start, 0.0, 13.89)) == {-3.2, -0.75, 0.0, 0.75, 3.2}


def test_to_frenet_inverts_the_mapping() -> None:
    road = _road("turn")
    lat = build_lattice(CFG, road, FrenetState(90.0, 8.0, 0.0, 0.3, 0.0, 0.0), 0.0, 13.89)
    # Where the frame does not fold (kappa * d well below 1) the mapping is one-to-one.
    for c in np.flatnonzero(lat.feasible):
        for k in (5, 25):
            s, d, _err = to_frenet(road, *lat.states[c, k, 1:3], float(lat.states[c, k, 5]))
            assert s == pytest.approx(lat.frenet[c, k, 0], abs=0.05)
            assert d == pytest.approx(lat.frenet[c, k, 3], abs=0.05)


def test_cost_matches_the_slow_reference_and_its_constraints() -> None:
    road = _road("straight")
    start = FrenetState(10.0, 10.0, 0.0, 0.0, 0.0, 0.0)
    lat = build_lattice(CFG, road, start, 0.0, 13.89)
    w = CostWeights(w_risk=2.0, w_comfort=0.3)
    rng = np.random.default_rng(3)
    risk = rng.uniform(0, 1, len(lat))
    s, d = lat.frenet[..., 0], lat.frenet[..., 3]
    right, left = road.margins(s)
    road_ok = ~off_road(d, right, left, 1.9, w.road_tolerance_m)
    got = total_cost(w, risk, s[:, -1] - 10.0, 13.89 * 3, lat.jerk, lat.lat_accel, d[:, -1], lat.feasible, road_ok)
    for c in range(len(lat)):
        want = ref_impl.cost(
            w,
            risk[c],
            s[c, -1] - 10.0,
            13.89 * 3,
            lat.jerk[c],
            lat.lat_accel[c],
            d[c, -1],
            bool(lat.feasible[c] and road_ok[c]),
        )
        assert got[c] == pytest.approx(want) if math.isfinite(want) else got[c] == math.inf
    # The road extends 1.6 m right of the reference line: a nudge fits, a whole lane to the right does not.
    assert road_ok[lat.ids.index("v10.4_d-0.75_T3.0")]  # a nudge stays within the 1.6 m
    assert off_road(np.full((1, 30), -1.6), np.full((1, 30), 1.6), np.full((1, 30), 4.8), 1.9, 0.3).all()
    # More risk never makes a candidate cheaper.
    more = total_cost(w, risk + 0.1, s[:, -1] - 10.0, 41.7, lat.jerk, lat.lat_accel, d[:, -1], lat.feasible, road_ok)
    fin = np.isfinite(got)
    assert (more[fin] > got[fin]).all()


def _block_pb(ids: list[str], states: np.ndarray) -> Any:
    """The StateBlock of states [C, T, 6] built the obvious way: the generated class, a double at a time."""
    raw = b"".join(struct.pack("<d", float(v)) for v in states.reshape(-1))
    return pb.StateBlock(ids=ids, lengths=[states.shape[1]] * states.shape[0], raw_data=raw)


def test_wire_bytes_parse_as_the_messages_built_the_obvious_way() -> None:
    rng = np.random.default_rng(0)
    states = rng.normal(size=(7, 30, 6)) * 100
    ids = [f"cand-{i}" for i in range(7)]
    scene = pb.Scene(ego_id="av", participants=[pb.Participant(id="av", track=[pb.TrackState(t_s=0.1, x=1, y=2)])])
    sb = scene.SerializeToString()
    block = _block_pb(ids, states)
    sur = pb.SurrogatesRequest.FromString(
        wire.surrogates_request(sb, wire.candidates_block_field(8, ids, states), ["ttc2", "density"], 5.0)
    )
    assert sur == pb.SurrogatesRequest(scene=scene, candidates_block=block, metrics=["ttc2", "density"], horizon_s=5.0)
    frame = pb.StreamFrame.FromString(
        wire.frame_bytes(2**40 + 3, wire.pora_request(sb, wire.candidates_block_field(12, ids, states)), True)
    )
    assert frame == pb.StreamFrame(
        frame_id=2**40 + 3, latest_only=True, request=pb.PoraRequest(scene=scene, candidates_block=block)
    )
    # With a beta the request carries PoraParams.beta, and nothing else of the params.
    with_beta = pb.PoraRequest.FromString(wire.pora_request(sb, wire.candidates_block_field(12, ids, states), 2.5))
    assert with_beta == pb.PoraRequest(scene=scene, candidates_block=block, params=pb.PoraParams(beta=2.5))
    assert not pb.PoraRequest.FromString(wire.pora_request(sb, b"")).HasField("params")
    # A predictor by name rides in both requests' predictor fields, and only when given.
    named = pb.PoraRequest.FromString(
        wire.pora_request(sb, wire.candidates_block_field(12, ids, states), 2.5, "fitted-prior")
    )
    assert named == pb.PoraRequest(
        scene=scene, predictor="fitted-prior", candidates_block=block, params=pb.PoraParams(beta=2.5)
    )
    sur_named = wire.surrogates_request(sb, b"", ["density"], 5.0, "kinematic")
    assert pb.SurrogatesRequest.FromString(sur_named).predictor == "kinematic"
    assert not pb.SurrogatesRequest.FromString(wire.surrogates_request(sb, b"", [], 5.0)).HasField("predictor")


@pytest.mark.parametrize("v0", [0.0, 6.1, 13.0, 25.0])
def test_a_car_can_always_speed_up_towards_the_limit(v0: float) -> None:
    # On a straight highway at v_ref 25 m/s, from any speed, a feasible candidate goes faster
    # (the lattice once left a car at 6.25 m/s unable to reach its next target of 12.5).
    road = reference_line(np.array([[0.0, 0.0], [900.0, 0.0]]), np.tile([[1.6, 4.8]], (2, 1)))
    lat = build_lattice(CFG, road, FrenetState(10.0, v0, 0.0, 0.0, 0.0, 0.0), 0.0, 33.3)
    end_speed = lat.frenet[:, -1, 1]
    if v0 < 25.0:
        assert (end_speed[lat.feasible] > v0 + 1.0).any()
    else:
        assert (np.abs(end_speed[lat.feasible] - 25.0) < 1e-6).any()


def test_the_planners_block_gives_the_states_the_object_form_gives() -> None:
    """The planner's candidates block reads back into the very states one CandidateState message each would give."""
    from service.contract.proto_convert import request_from_proto
    from service.contract.schemas import PoraRequest

    rng = np.random.default_rng(1)
    states = np.cumsum(np.abs(rng.normal(size=(5, 30, 6))), axis=1)  # increasing t_s in column 0
    ids = [f"c{i}" for i in range(5)]
    track = [pb.TrackState(t_s=0.1 * i, x=float(i), y=0.0) for i in range(3)]
    scene = pb.Scene(ego_id="av", participants=[pb.Participant(id="av", track=track)])
    block = pb.PoraRequest.FromString(
        wire.pora_request(scene.SerializeToString(), wire.candidates_block_field(12, ids, states))
    )
    assert block.HasField("candidates_block") and not block.candidates
    objects = pb.PoraRequest(scene=scene)
    for cid, traj in zip(ids, states.tolist(), strict=True):
        rows = [pb.CandidateState(t_s=s[0], x=s[1], y=s[2], vx=s[3], vy=s[4], heading=s[5]) for s in traj]
        objects.candidates.add(id=cid, states=rows)
    a, b = request_from_proto(block, PoraRequest), request_from_proto(objects, PoraRequest)
    assert a.candidate_block().ids == b.candidate_block().ids
    assert a.candidate_block().raw_bytes() == b.candidate_block().raw_bytes()
