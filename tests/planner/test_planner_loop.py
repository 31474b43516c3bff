"""The planner in the loop: real SUMO, a real `pora serve` (kinematic predictor) on loopback."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from sim_client.planner.cost import CostWeights
from sim_client.planner.loop import PlannerConfig, run_episode
from tests.rl.rl_helpers import Server


def _cfg(road: Path, server: Server, **kw: object) -> PlannerConfig:
    base = PlannerConfig(
        road, level="low", grpc_target=f"127.0.0.1:{server.grpc_port}", seed=3, warmup_s=5.0, max_episode_s=12.0
    )
    return dataclasses.replace(base, **kw)  # type: ignore[arg-type]


@pytest.mark.parametrize("driver", ["pora", "ttc1", "ttc2", "density"])
def test_every_metric_drives_behind_a_slow_leader_without_hitting_it(road: Path, server: Server, driver: str) -> None:
    # w_risk 3 for every metric: at 1, PORA's risk (which grows smoothly with speed as the
    # stopping-sight box reaches the leader) is outweighed by the progress term until every
    # candidate saturates, and the PORA planner rear-ends the leader (docs/results/planner.md).
    weights = CostWeights(w_risk=3.0)
    run = run_episode(_cfg(road, server, driver=driver, timing="lockstep", weights=weights))
    r = run.result
    assert r.collisions == 0 and not r.off_road
    assert r.decisions == round(r.time_s / 0.1) and r.decisions >= 100  # 10 Hz
    assert r.mean_speed_mps > 3.0  # it drives: the leader does 6 m/s
    # Each metric sees the leader: the AV ends up slower than the lane's 25 m/s and stays on the lane.
    assert run.trace[-1, 3] < 15.0
    assert np.abs(run.trace[:, 2] + 1.6).max() < 1.0  # the lane centre is at y = -1.6


def test_the_av_is_where_the_chosen_plan_puts_it_and_a_miss_keeps_that_plan(road: Path, server: Server) -> None:
    # A budget no server meets: the first (untimed) decision is the only one answered.
    run = run_episode(_cfg(road, server, driver="ttc2", cycle_budget_s=1e-6, keep_decisions=True, max_episode_s=4.0))
    r = run.result
    assert r.decision_misses == r.decisions - 1
    first = run.decisions[0]
    assert first.chosen is not None and all(d.chosen is None for d in run.decisions[1:])
    plan = first.states[first.chosen]
    n = min(len(plan), len(run.trace))
    # SUMO reports the AV where the plan said, step by step (SUMO rounds positions to 1e-3 m or so).
    np.testing.assert_allclose(run.trace[:n, 1:3], plan[:n, 1:3], atol=0.01)
    np.testing.assert_allclose(run.trace[:n, 0], plan[:n, 0], atol=1e-6)


def test_sumo_driver_baseline_repeats_exactly_for_its_seed(road: Path, server: Server) -> None:
    a = run_episode(_cfg(road, server, driver="sumo", max_episode_s=6.0)).result
    b = run_episode(_cfg(road, server, driver="sumo", max_episode_s=6.0)).result
    assert a == dataclasses.replace(b, decision_ms_p50=a.decision_ms_p50, decision_ms_p99=a.decision_ms_p99)
    assert a.decisions == 0 and a.time_s == pytest.approx(6.0) and a.collisions == 0  # SUMO decides itself
    assert a.mean_speed_mps > 3.0


def test_lockstep_episodes_repeat_exactly(road: Path, server: Server) -> None:
    cfg = _cfg(road, server, driver="pora", timing="lockstep", max_episode_s=5.0)
    a, b = run_episode(cfg), run_episode(cfg)
    np.testing.assert_array_equal(a.trace, b.trace)
    assert dataclasses.replace(
        a.result, decision_ms_p50=0, decision_ms_p99=0, decision_overruns=0
    ) == dataclasses.replace(b.result, decision_ms_p50=0, decision_ms_p99=0, decision_overruns=0)


def test_a_stress_family_acts_in_the_planners_traffic_and_names_the_row(road: Path, server: Server) -> None:
    # Braking at frequency 1, severity 1: the only other vehicle (the 6 m/s leader) brakes to a
    # standstill once, 10-60 s after it departs, at 9.5 m/s^2; the episode row names the family.
    from sim_client.env import EnvConfig, PoraDrivingEnv
    from sim_client.stress import StressSpec

    spec = StressSpec(("braking",), severity=1.0, frequency=1.0)
    env = PoraDrivingEnv(
        EnvConfig(
            road,
            level="low",
            server_url="http://127.0.0.1:9",
            metric=None,
            control="sumo",
            observation="state",
            warmup_s=5.0,
            stress=spec,
        )
    )
    try:
        env.reset(seed=3)
        runtime = env._stress_runtime
        assert runtime is not None and [e.vehicle for e in runtime.plan.braking] == ["leader"]
        speeds = []
        for _ in range(700):  # 70 s: past the latest drawn braking time
            env.advance()
            speeds.append(libsumo_speed("leader"))
            if runtime.fired and speeds[-1] == 0.0:
                break
        assert [(kind, v) for _t, kind, v in runtime.fired] == [("braking", "leader")]
        assert speeds[-1] == 0.0  # it stopped, at the run-time event's deceleration
    finally:
        env.close()
    row = run_episode(_cfg(road, server, driver="sumo", max_episode_s=3.0, stress=spec)).result
    assert row.family == "braking"
    with pytest.raises(ValueError, match="one family per episode"):
        PlannerConfig(road, stress=StressSpec(("braking", "cutin")))


def libsumo_speed(vid: str) -> float:
    import libsumo

    return float(libsumo.vehicle.getSpeed(vid)) if vid in libsumo.vehicle.getIDList() else float("nan")


def test_a_planner_that_ignores_risk_rams_the_leader_and_the_row_says_so(road: Path, server: Server) -> None:
    # w_risk 0: progress alone, so the AV drives at the lane's speed into the 6 m/s leader.
    run = run_episode(_cfg(road, server, driver="ttc2", timing="lockstep", weights=CostWeights(w_risk=0.0)))
    r = run.result
    assert r.collisions == 1
    assert r.collision_av_role in ("collider", "overlap") and r.collision_side == "front"
    assert r.collision_party == "vehicle"
    assert r.collision_av_speed_mps > r.collision_other_speed_mps  # it closed on the leader


def test_the_planner_asks_for_the_predictor_it_is_given(road: Path, server: Server) -> None:
    # The test server's default predictor is the kinematic one: naming it gives the same episode,
    # and a name the server does not serve is refused by the server (so the name does reach it).
    cfg = _cfg(road, server, driver="pora", timing="lockstep", max_episode_s=2.0)
    plain, named = run_episode(cfg), run_episode(dataclasses.replace(cfg, predictor="kinematic"))
    np.testing.assert_array_equal(plain.trace, named.trace)
    with pytest.raises(RuntimeError, match="no-such-predictor"):
        run_episode(dataclasses.replace(cfg, predictor="no-such-predictor"))


def _grpc_served(srv: Server, route: str) -> int:
    import re

    import httpx

    text = httpx.get(f"http://127.0.0.1:{srv.http_port}/metrics").text
    pat = rf'pora_requests_total{{route="{re.escape(route)}",status="OK",transport="grpc"}} (\S+)'
    return sum(int(float(m)) for m in re.findall(pat, text))


def test_several_servers_share_an_episodes_calls_and_drive_it_the_same(road: Path, server: Server) -> None:
    from tests.rl.rl_helpers import make_server

    other = make_server().start()
    try:
        cfg = _cfg(road, server, driver="density", timing="lockstep", max_episode_s=2.0)
        one = run_episode(cfg)
        before = (_grpc_served(server, "ScoreSurrogates"), _grpc_served(other, "ScoreSurrogates"))
        both = f"127.0.0.1:{server.grpc_port},127.0.0.1:{other.grpc_port}"
        two = run_episode(dataclasses.replace(cfg, grpc_target=both))
        after = (_grpc_served(server, "ScoreSurrogates"), _grpc_served(other, "ScoreSurrogates"))
        a, b = after[0] - before[0], after[1] - before[1]
        # Each decision's density call and each step's conflict measurement alternate over the two.
        assert a > 10 and b > 10 and abs(a - b) <= 1
        np.testing.assert_array_equal(one.trace, two.trace)  # the same model on both: the same episode
    finally:
        other.kill()
