"""A scenario built to collide is caught by SUMO (junction check) and by the footprint overlap."""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from pathlib import Path

import libsumo
import numpy as np

from sim_client.runner import SessionConfig, StepStates, SumoSession, footprint_overlaps, sumo_angle_to_heading
from sim_client.scenarios import Scenario


def _crossing_routes(path: Path) -> Path:
    path.write_text(
        "<routes>\n"
        '  <vType id="reckless" vClass="passenger" length="4.5" width="1.8" sigma="0" jmIgnoreFoeProb="1" '
        'jmIgnoreJunctionFoeProb="1" impatience="1"/>\n'
        '  <vehicle id="east" type="reckless" depart="0" departPos="150" departSpeed="10">'
        '<route edges="w_in e_out"/></vehicle>\n'
        '  <vehicle id="north" type="reckless" depart="0" departPos="150" departSpeed="10">'
        '<route edges="s_in n_out"/></vehicle>\n'
        "</routes>\n"
    )
    return path


def _collision_course(st: StepStates) -> None:
    """ "east" and "north" ignore everyone and drive straight on, timed to reach the crossing point of
    their paths (east's y, north's x) at the same moment."""
    e, n = st.ids.index("east"), st.ids.index("north")
    d_east = st.xy[n, 0] - st.xy[e, 0]
    d_north = st.xy[e, 1] - st.xy[n, 1]
    for vid, speed in (("east", 10.0), ("north", 10.0 * d_north / d_east)):
        libsumo.vehicle.setSpeedMode(vid, 0)
        libsumo.vehicle.setSpeed(vid, speed)


def test_junction_collision_caught_by_sumo_and_overlap(catalogue: dict[str, Scenario], tmp_path: Path) -> None:
    scen = catalogue["gen-priority-4way"]
    routes = _crossing_routes(tmp_path / "crash.rou.xml")
    cfg = SessionConfig(scen.net_file, [routes], seed=0, collision_action="warn", check_junctions=True)
    overlap_pairs: set[frozenset[str]] = set()
    with SumoSession(cfg) as sess:
        for i in range(400):
            st = sess.step()
            if i == 0:
                _collision_course(st)
            overlap_pairs.update(frozenset(p) for p in footprint_overlaps(st))
            if sess.collisions and overlap_pairs:
                break
        collisions = list(sess.collisions)
    assert collisions, "SUMO did not report the collision"
    assert {collisions[0].collider, collisions[0].victim} == {"east", "north"}
    assert collisions[0].kind == "junction"
    assert frozenset(("east", "north")) in overlap_pairs, "footprint overlap missed the collision"


def test_no_overlap_in_ordinary_free_flow(catalogue: dict[str, Scenario]) -> None:
    scen = catalogue["gen-signalised-4way"]
    with SumoSession(SessionConfig(scen.net_file, [scen.route_file("free")], seed=2)) as sess:
        for st in sess.run(300):
            pairs = footprint_overlaps(st, shrink=0.1)
            reported = {frozenset((c.collider, c.victim)) for c in sess.collisions}
            assert all(frozenset(p) in reported for p in pairs)


def test_centre_and_heading_from_sumo_front_bumper(catalogue: dict[str, Scenario], tmp_path: Path) -> None:
    scen = catalogue["gen-priority-4way"]
    routes = tmp_path / "one.rou.xml"
    routes.write_text(
        '<routes><vType id="t" length="10" width="2.5" vClass="truck"/>'
        '<vehicle id="a" type="t" depart="0" departPos="100"><route edges="w_in e_out"/></vehicle>'
        '<vehicle id="b" type="t" depart="0" departPos="100"><route edges="s_in n_out"/></vehicle>'
        "</routes>"
    )
    with SumoSession(SessionConfig(scen.net_file, [routes])) as sess:
        st = sess.step()
        for vid, expected_heading in (("a", 0.0), ("b", math.pi / 2)):
            i = st.ids.index(vid)
            front = np.array(libsumo.vehicle.getPosition(vid))
            h = st.heading[i]
            assert abs(math.remainder(h - expected_heading, 2 * math.pi)) < 1e-3
            assert np.allclose(st.xy[i] + 5.0 * np.array([math.cos(h), math.sin(h)]), front, atol=1e-6)
            assert st.types[i] == "truck" and st.length[i] == 10.0 and st.width[i] == 2.5
    got = sumo_angle_to_heading(np.array([0.0, 90.0, 180.0, 270.0, 45.0]))
    want = np.array([math.pi / 2, 0.0, -math.pi / 2, math.pi, math.pi / 4])
    assert np.allclose(np.remainder(got - want + math.pi, 2 * math.pi) - math.pi, 0.0, atol=1e-12)


def test_ssm_device_writes_conflicts(catalogue: dict[str, Scenario], tmp_path: Path) -> None:
    scen = catalogue["gen-signalised-4way"]
    out = tmp_path / "ssm.xml"
    cfg = SessionConfig(scen.net_file, [scen.route_file("congested")], seed=1, ssm=True, ssm_output=out)
    with SumoSession(cfg) as sess:
        for _ in sess.run(600):
            pass
    text = out.read_text()
    assert "<conflict" in text and "TTC" in text


def test_save_and_load_state_restores_the_vehicles(catalogue: dict[str, Scenario], tmp_path: Path) -> None:
    scen = catalogue["gen-onramp-merge"]
    state = tmp_path / "s.xml.gz"
    with SumoSession(SessionConfig(scen.net_file, [scen.route_file("free")], seed=4)) as sess:
        for _ in sess.run(300):
            pass
        sess.save_state(state)
        saved = {v: libsumo.vehicle.getPosition(v) for v in libsumo.vehicle.getIDList()}
        for _ in sess.run(30):
            pass
        sess.load_state(state)
        assert abs(sess.time - 30.0) < 1e-6
        restored = {v: libsumo.vehicle.getPosition(v) for v in libsumo.vehicle.getIDList()}
        assert saved.keys() == restored.keys() and len(saved) > 5
        assert all(np.allclose(saved[v], restored[v], atol=1e-4) for v in saved)
        # the session keeps yielding every restored vehicle
        st = sess.step()
        assert set(saved) <= set(st.ids) | set(libsumo.simulation.getArrivedIDList())


def test_overlaps_of_one_vehicle_are_its_pairs_among_all(catalogue: dict[str, Scenario], tmp_path: Path) -> None:
    # The environment watches only the AV (`of=`); it must see exactly the pairs the all-pairs check finds.
    scen = catalogue["gen-priority-4way"]
    routes = _crossing_routes(tmp_path / "crash.rou.xml")
    cfg = SessionConfig(scen.net_file, [routes], seed=0, collision_action="warn", check_junctions=True)
    seen = 0
    with SumoSession(cfg) as sess:
        for i in range(400):
            st = sess.step()
            if i == 0:
                _collision_course(st)
            every = footprint_overlaps(st, shrink=0.05)
            for vid in ("east", "north", "absent"):
                mine = footprint_overlaps(st, shrink=0.05, of=vid)
                assert sorted(mine) == sorted(p for p in every if vid in p)
                seen += len(mine)
    assert seen, "no overlap happened: the test checked nothing"
    # and in dense traffic, where most vehicles have neighbours within reach but no overlap
    with SumoSession(SessionConfig(scen.net_file, [scen.route_file("congested")], seed=1)) as sess:
        for st in sess.run(200):
            every = footprint_overlaps(st, shrink=0.05)
            for vid in st.ids[:10]:
                assert sorted(footprint_overlaps(st, shrink=0.05, of=vid)) == sorted(p for p in every if vid in p)


def test_watched_session_reports_the_vehicles_in_range_as_the_full_one_does(catalogue: dict[str, Scenario]) -> None:
    """states_of="watched": after watch(vid, r) the states hold exactly the vehicles whose front
    bumper is within r of vid's (junctions included), with the values every vehicle's
    subscription gives, in the same order; none before watch() and none once vid has left. A
    new range applies from the next step; a wider one already in the states watch() returns."""
    for name in ("gen-signalised-4way", "gen-highway-3lane"):
        scen = catalogue[name]
        cfg = SessionConfig(scen.net_file, [scen.route_file("congested")], seed=5, states_of="watched")
        junction = False
        with SumoSession(cfg) as sess:
            for _ in range(300):
                assert sess.step().ids == []
            ego = sorted(libsumo.vehicle.getIDList())[-1]  # the latest departure: the longest way to go
            sess.watch(ego, 150.0)
            compared = 0
            r, widened = 80.0, False
            for k in range(400):
                st = sess.step()
                if k < 20:
                    continue
                if k == 20:
                    sess.watch(ego, r)  # narrower: from the next step on
                    continue
                if ego not in libsumo.vehicle.getIDList():
                    assert st.ids == []
                    break
                if k == 200:
                    r, widened = 120.0, True
                    st = sess.watch(ego, r)  # wider: already now
                ex, ey = libsumo.vehicle.getPosition(ego)
                every = sorted(libsumo.vehicle.getIDList())
                assert st.ids == [v for v in every if math.dist(libsumo.vehicle.getPosition(v), (ex, ey)) <= r]
                for i, v in enumerate(st.ids):
                    assert st.heading[i] == sumo_angle_to_heading(libsumo.vehicle.getAngle(v))
                    assert st.speed[i] == libsumo.vehicle.getSpeed(v)
                    assert st.accel[i] == libsumo.vehicle.getAcceleration(v)
                    assert st.lane[i] == libsumo.vehicle.getLaneID(v)
                    assert st.lane_pos[i] == libsumo.vehicle.getLanePosition(v)
                    back = 0.5 * libsumo.vehicle.getLength(v) * np.array([np.cos(st.heading[i]), np.sin(st.heading[i])])
                    np.testing.assert_allclose(st.xy[i], np.asarray(libsumo.vehicle.getPosition(v)) - back, atol=1e-9)
                junction |= any(lane.startswith(":") for lane in st.lane)
                compared += len(st.ids)
            assert compared > 400 and widened, name
        if name == "gen-signalised-4way":
            assert junction, "no vehicle on a junction's internal lane was compared"


@contextlib.contextmanager
def _watching_on_the_highway(catalogue: dict[str, Scenario], range_m: float) -> Iterator[tuple[SumoSession, str]]:
    """A watched session on the highway at free demand after 300 steps, watching its latest departure."""
    scen = catalogue["gen-highway-3lane"]
    cfg = SessionConfig(scen.net_file, [scen.route_file("free")], seed=5, states_of="watched")
    with SumoSession(cfg) as sess:
        for _ in range(300):
            sess.step()
        ego = sorted(libsumo.vehicle.getIDList())[-1]
        assert ego in sess.watch(ego, range_m).ids
        yield sess, ego


def test_a_loaded_state_ends_the_watch(catalogue: dict[str, Scenario], tmp_path: Path) -> None:
    """SUMO drops subscriptions on loadState: a watched session then reports nothing (not the
    results from before the load) until watch() again."""
    with _watching_on_the_highway(catalogue, 100.0) as (sess, ego):
        sess.save_state(tmp_path / "state.xml")
        for _ in range(10):
            sess.step()
        sess.load_state(tmp_path / "state.xml")
        assert sess.states().ids == [] and sess.step().ids == []
        assert ego in sess.watch(ego, 100.0).ids and ego in sess.step().ids


def test_a_watched_vehicle_on_no_lane_is_still_in_the_states(catalogue: dict[str, Scenario]) -> None:
    """moveToXY with keepRoute=2 may put a vehicle where no lane is (the RL environment's AV cutting
    a corner); SUMO then leaves it out of its own context results, though it still drives and its
    neighbours are still reported. The states keep it, read directly, so it does not look gone."""
    with _watching_on_the_highway(catalogue, 200.0) as (sess, ego):
        x, y = libsumo.vehicle.getPosition(ego)
        angle = libsumo.vehicle.getAngle(ego)
        off = 0
        for k in range(1, 6):
            # 60 m beside the road, following it: no lane within SUMO's mapping distance.
            libsumo.vehicle.moveToXY(ego, "", -1, x + 2.0 * k, y + 60.0, angle, keepRoute=2)
            st = sess.step()
            assert ego in libsumo.vehicle.getIDList()
            if libsumo.vehicle.getLaneID(ego) == "":
                off += 1
                assert ego in st.ids, "the watched vehicle vanished from the states while still in SUMO"
                i = st.ids.index(ego)
                assert st.lane[i] == "" and st.speed[i] == libsumo.vehicle.getSpeed(ego)
                front = np.asarray(libsumo.vehicle.getPosition(ego))
                assert math.dist(front, (x + 2.0 * k, y + 60.0)) < 1e-6
                assert st.ids == sorted(st.ids)
        assert off > 0, "SUMO mapped every position to a lane: the case was not reached"
