"""Leaving the road: the lane margins along the route, and the junctions it crosses (where the route
is a chord, not SUMO's curve). The point-in-polygon distance is checked against a slow reference."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from sim_client.env import EnvConfig, PoraDrivingEnv, distance_outside, leaves_road

SQUARE = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
# An L: concave, so a point in its notch is outside although inside its bounding box.
ELL = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 4.0], [4.0, 4.0], [4.0, 10.0], [0.0, 10.0]])


def _reference(polygon: np.ndarray, x: float, y: float) -> float:
    """Slow and plain: matplotlib's point-in-polygon, and the distance to 2,000 points per side."""
    from matplotlib.path import Path as MPath

    if MPath(polygon).contains_point((x, y)):
        return 0.0
    t = np.linspace(0.0, 1.0, 2001)[:, None]
    pts = np.concatenate([a + t * (b - a) for a, b in zip(polygon, np.roll(polygon, -1, axis=0), strict=True)])
    return float(np.hypot(pts[:, 0] - x, pts[:, 1] - y).min())


@pytest.mark.parametrize("polygon", [SQUARE, ELL])
def test_the_distance_outside_a_polygon_is_the_slow_references(polygon: np.ndarray) -> None:
    rng = np.random.default_rng(0)
    for x, y in rng.uniform(-5.0, 15.0, size=(400, 2)):
        # The reference samples each side every 1/2000 of its length (10 m): within 2.5 mm.
        assert distance_outside(polygon, float(x), float(y)) == pytest.approx(_reference(polygon, x, y), abs=3e-3)
    assert distance_outside(ELL, 7.0, 7.0) == pytest.approx(3.0)  # the notch: nearest the inner corner's sides


def test_beyond_the_lane_margins_but_on_a_junction_is_on_the_road() -> None:
    j = [SQUARE]
    assert not leaves_road(-2.0, 1.6, 1.6, 50.0, 50.0, j, 1.0)  # within margin + 1 m: on the road anywhere
    assert leaves_road(-2.7, 1.6, 1.6, 50.0, 50.0, j, 1.0)  # beyond it, away from any junction
    assert not leaves_road(-2.7, 1.6, 1.6, 5.0, 5.0, j, 1.0)  # beyond it, on the junction
    assert not leaves_road(-2.7, 1.6, 1.6, 10.8, 5.0, j, 1.0)  # within 1 m of the junction's outline
    assert leaves_road(-2.7, 1.6, 1.6, 11.2, 5.0, j, 1.0)
    assert leaves_road(3.0, 1.6, 1.6, 50.0, 50.0, [], 1.0)  # a route that crosses no junction


def _wide_junction(out: Path) -> Path:
    """A four-arm junction with a 20 m corner radius: a right turn's curve runs up to about 0.3 x 20 m
    inside the chord from one arm's lane to the next."""
    import sumo

    out.mkdir(parents=True, exist_ok=True)
    nodes = {"c": (0, 0), "n": (0, 200), "s": (0, -200), "e": (200, 0), "w": (-200, 0)}
    (out / "x.nod.xml").write_text(
        "<nodes>"
        + "".join(
            f'<node id="{k}" x="{x}" y="{y}" type="{"priority" if k == "c" else "dead_end"}"/>'
            for k, (x, y) in nodes.items()
        )
        + "</nodes>\n"
    )
    arms = "".join(
        f'<edge id="{k}_in" from="{k}" to="c" numLanes="1" speed="13.9"/>'
        f'<edge id="{k}_out" from="c" to="{k}" numLanes="1" speed="13.9"/>'
        for k in ("n", "s", "e", "w")
    )
    (out / "x.edg.xml").write_text(f"<edges>{arms}</edges>\n")
    netconvert = os.path.join(sumo.SUMO_HOME, "bin", "netconvert")
    subprocess.run(
        [
            netconvert,
            "-n",
            str(out / "x.nod.xml"),
            "-e",
            str(out / "x.edg.xml"),
            "-o",
            str(out / "x.net.xml"),
            "--no-turnarounds",
            "--default.junctions.radius",
            "20",
        ],
        check=True,
        capture_output=True,
    )
    (out / "low.rou.xml").write_text("<routes/>\n")
    (out / "scenario.json").write_text('{"name": "wide", "kind": "urban", "holdout": false, "net_file": "x.net.xml"}\n')
    return out


def test_sumos_driver_turning_on_a_wide_junction_stays_on_the_road(server, tmp_path: Path) -> None:
    """SUMO's own driver takes each right turn of a junction with 20 m corners: beyond the lane
    margins of the route's chord (the rule before junctions counted), yet on the road by the
    junction rule at every decision step, and it arrives (SUMO's driver is never ruled off the road:
    SUMO keeps it on its lanes)."""
    scen = _wide_junction(tmp_path / "wide")
    env = PoraDrivingEnv(
        EnvConfig(
            scenario_dir=scen,
            level="low",
            server_url=server.url,
            metric=None,
            control="sumo",
            observation="state",
            warmup_s=1.0,
        )
    )
    try:
        right_turns = {"n_in>w_out", "w_in>s_out", "s_in>e_out", "e_in>n_out"}
        seen, beyond = set(), 0.0
        for k in range(len(env._od)):
            _obs, info = env.reset(seed=0, options={"route": k})
            if info["route"] not in right_turns:
                continue
            seen.add(info["route"])
            assert len(env.route_junctions) == 1  # the one junction the turn crosses
            while True:
                _obs, _r, term, trunc, info = env.step(np.zeros(2, dtype=np.float32))
                if term or trunc:
                    break
                s, lat, _ = env._route_progress(env.x, env.y)
                right, left = env._margins_at(s)
                beyond = max(beyond, -lat - (right + env.cfg.off_road_m), lat - (left + env.cfg.off_road_m))
                assert not leaves_road(lat, right, left, env.x, env.y, env.route_junctions, env.cfg.off_road_m)
            assert info["pora_episode"]["end"] == "arrived", info["route"]
        assert seen == right_turns
        assert beyond > 0.5, "no turn left the chord's margins: the junction case was not exercised"
    finally:
        env.close()


def test_the_route_keeps_to_a_car_lane_where_a_sidewalk_appears(server, tmp_path: Path) -> None:
    """Entering on lane 0 of a road without a sidewalk, the route continues on the next edge's first
    car lane (index 1, beside its sidewalk), not on the sidewalk that has index 0 there."""
    import sumo

    out = tmp_path / "walk"
    out.mkdir()
    (out / "w.nod.xml").write_text(
        '<nodes><node id="a" x="0" y="0"/><node id="b" x="200" y="0"/><node id="c" x="400" y="0"/></nodes>\n'
    )
    (out / "w.edg.xml").write_text(
        '<edges><edge id="ab" from="a" to="b" numLanes="1" speed="13.9"/>'
        '<edge id="bc" from="b" to="c" numLanes="2" speed="13.9"><lane index="0" allow="pedestrian" width="2"/></edge>'
        "</edges>\n"
    )
    netconvert = os.path.join(sumo.SUMO_HOME, "bin", "netconvert")
    cmd = [netconvert, "-n", str(out / "w.nod.xml"), "-e", str(out / "w.edg.xml"), "-o", str(out / "w.net.xml")]
    subprocess.run(cmd, check=True, capture_output=True)
    (out / "low.rou.xml").write_text("<routes/>\n")
    (out / "scenario.json").write_text('{"name": "walk", "kind": "urban", "holdout": false, "net_file": "w.net.xml"}\n')
    env = PoraDrivingEnv(
        EnvConfig(scenario_dir=out, level="low", server_url=server.url, metric=None, observation="state", warmup_s=1.0)
    )
    try:
        env.reset(seed=0)
        route, margins, _limits = env._route_polyline(["ab", "bc"], 0)
        car_lane = np.asarray(env.net.getLane("bc_1").getShape())
        on_bc = route[:, 0] > 200.5
        assert on_bc.any()
        assert np.allclose(route[on_bc, 1], car_lane[0, 1], atol=1e-6)  # bc_1's centreline, not bc_0's
        assert np.allclose(
            margins[on_bc, 0], 2.0 + 0.5 * env.net.getLane("bc_1").getWidth()
        )  # the sidewalk is right of it
    finally:
        env.close()
