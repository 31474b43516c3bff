"""The driving environment on real SUMO with a real server on loopback."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from sim_client.env import EnvConfig, PoraDrivingEnv


def _env(server, scenario: Path, **kw) -> PoraDrivingEnv:
    base = {"level": "free", "observation": "state", "warmup_s": 20.0, "max_episode_s": 10.0}
    return PoraDrivingEnv(EnvConfig(scenario_dir=scenario, server_url=server.url, **(base | kw)))


def test_check_env_passes(server, catalogue) -> None:
    env = _env(server, catalogue["gen-highway-3lane"], metric="pora")
    try:
        check_env(env, skip_render_check=True)
    finally:
        env.close()


def test_seeded_episodes_reproduce(server, catalogue) -> None:
    def rollout() -> tuple[list[np.ndarray], list[float]]:
        env = _env(server, catalogue["gen-signalised-4way"], metric="ttc2")
        try:
            obs, _ = env.reset(seed=42)
            out, rewards = [obs], []
            rng = np.random.default_rng(0)
            for _ in range(8):
                obs, r, term, trunc, _ = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
                out.append(obs)
                rewards.append(r)
                if term or trunc:
                    break
            return out, rewards
        finally:
            env.close()

    a, b = rollout(), rollout()
    assert len(a[0]) == len(b[0])
    for x, y in zip(a[0], b[0], strict=True):
        np.testing.assert_allclose(x, y, atol=1e-6)
    np.testing.assert_allclose(a[1], b[1], atol=1e-6)


def test_reward_terms_come_from_the_server(server, catalogue) -> None:
    env = _env(server, catalogue["gen-highway-3lane"], metric="pora")
    try:
        env.reset(seed=3)
        _, r, _, _, info = env.step(np.zeros(2, np.float32))
        w = env.cfg.weights
        terms = info["reward_terms"]
        assert terms["time"] == -w.alpha * env.cfg.decision_dt_s
        assert terms["conflict"] == -w.delta * info["conflict"]
        assert terms["risk"] == -w.gamma * info["risk"]
        assert terms["progress"] == w.progress * info["progress_m"] and info["progress_m"] > 0.0  # it entered moving
        assert terms["collision"] == (-w.collision if info["collision"] or info["off_road"] else 0.0)
        assert 0.0 <= info["risk"] <= 1.0
        assert r == sum(terms.values())
    finally:
        env.close()


def test_sumo_driver_as_a_fixed_policy(server, catalogue) -> None:
    env = _env(server, catalogue["gen-highway-3lane"], metric=None, control="sumo")
    try:
        env.reset(seed=1)
        total, steps = 0.0, 0
        while True:
            _, r, term, trunc, info = env.step(np.zeros(2, np.float32))
            total += r
            steps += 1
            if term or trunc:
                break
        assert info["pora_episode"]["steps"] == steps and not info["collision"]
        assert total == info["pora_episode"]["return"]
    finally:
        env.close()


def test_states_around_the_av_give_the_same_episodes_as_every_vehicles(server, catalogue) -> None:
    """sumo_states="around_av" (SUMO reports only the vehicles within the watch range of the AV)
    against "all" (every vehicle): the same seeds give bit-identical observations, rewards,
    infos and scene bytes sent to the server, on an urban junction and on the highway."""

    def rollout(scenario: Path, mode: str, seed: int, control: str) -> list[tuple]:
        env = _env(server, scenario, metric="ttc2", sumo_states=mode, control=control)
        try:
            obs, _ = env.reset(seed=seed)
            out: list[tuple] = [(obs.tobytes(), env._scene_json())]
            rng = np.random.default_rng(seed)
            while True:
                obs, r, term, trunc, info = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
                scene = env._scene_json() if "av" in env._history[-1].ids else b""
                out.append((obs.tobytes(), r, term, trunc, sorted(info.items(), key=str), scene))
                if term or trunc:
                    return out
        finally:
            env.close()

    for name, seed, control in (
        ("gen-signalised-4way", 7, "agent"),
        ("gen-highway-3lane", 8, "agent"),
        ("gen-highway-3lane", 9, "sumo"),
    ):
        every = rollout(catalogue[name], "all", seed, control)
        around = rollout(catalogue[name], "around_av", seed, control)
        assert len(every) > 5 and around == every, (name, seed, control)


def test_watch_range_widens_when_faster_vehicles_enter(server, catalogue, tmp_path) -> None:
    """Only slow trucks when the AV enters, fast cars from 25 s on: the watch range grows at
    their departure, and the episode is still the one every vehicle's states give."""
    scen = tmp_path / "slow-then-fast"
    scen.mkdir()
    net = next(catalogue["gen-highway-3lane"].glob("*.net.xml"))
    shutil.copyfile(net, scen / net.name)
    vehicles = []
    for i in range(60):
        t = 0.8 * i
        kind = "slow" if t < 25.0 else "fast"
        edges = "hw1 hw2" if i % 2 == 0 else "hw2r hw1r"
        vehicles.append(
            f'  <vehicle id="{kind}{i}" type="{kind}" depart="{t:.1f}" departLane="best" departSpeed="max">'
            f'<route edges="{edges}"/></vehicle>'
        )
    (scen / "free.rou.xml").write_text(
        "<routes>\n"
        '  <vType id="slow" vClass="truck" length="10.0" width="2.5" maxSpeed="15"/>\n'
        '  <vType id="fast" vClass="passenger" length="4.5" width="1.8" maxSpeed="50"/>\n'
        + "\n".join(vehicles)
        + "\n</routes>\n"
    )

    def rollout(mode: str) -> tuple[list[tuple], list[float]]:
        env = _env(server, scen, metric="ttc2", sumo_states=mode)
        try:
            obs, _ = env.reset(seed=4)
            out: list[tuple] = [(obs.tobytes(), env._scene_json())]
            ranges = [env._watch_m]
            while True:
                obs, r, term, trunc, info = env.step(np.full(2, 0.2, np.float32))
                scene = env._scene_json() if "av" in env._history[-1].ids else b""
                out.append((obs.tobytes(), r, term, trunc, sorted(info.items(), key=str), scene))
                ranges.append(env._watch_m)
                if term or trunc:
                    return out, ranges
        finally:
            env.close()

    every, _ = rollout("all")
    around, ranges = rollout("around_av")
    assert ranges[0] < ranges[-1], ranges
    assert len(every) > 5 and around == every


def test_the_route_observation_gives_the_route_ahead_in_the_av_frame(server, catalogue) -> None:
    """`+route`: the own state ends with the route 10, 25 and 50 m ahead in the AV's frame, as a
    direct computation over the route's polyline (np.interp, a rotation) gives it; on the urban
    route, which turns at the junction, the points ahead swing left or right before the turn."""
    from sim_client.cli_common import OBSERVATION_CHOICES
    from sim_client.env import OBSERVATIONS, ROUTE_PREVIEW_M

    assert OBSERVATION_CHOICES == OBSERVATIONS
    env = _env(server, catalogue["gen-signalised-4way"], metric=None, observation="state+route", max_episode_s=40.0)
    try:
        obs, _ = env.reset(seed=3)
        assert obs.shape == env.observation_space.shape == (4 * 8 + 6 + 2 * len(ROUTE_PREVIEW_M),)
        most_left = 0.0
        for _ in range(60):
            s = env._route_progress(env.x, env.y)[0]
            c, sn = np.cos(env.heading), np.sin(env.heading)
            want = []
            for ahead in ROUTE_PREVIEW_M:
                at = min(max(s + ahead, 0.0), env.route_s[-1])
                dx = np.interp(at, env.route_s, env._route_x) - env.x
                dy = np.interp(at, env.route_s, env._route_y) - env.y
                want += [(c * dx + sn * dy) / 50.0, (-sn * dx + c * dy) / 10.0]
            np.testing.assert_allclose(obs[-6:], want, atol=1e-5)  # float32 of values within ~5
            most_left = max(most_left, abs(float(obs[-1])))
            obs, _r, term, trunc, _ = env.step(np.array([0.3, 0.0], dtype=np.float32))
            if term or trunc:
                break
        assert most_left > 0.5, "the 50 m point never left the AV's heading by 5 m: no turn ahead seen"
    finally:
        env.close()
    with pytest.raises(ValueError, match="observation: 'lidar'"):
        _env(server, catalogue["gen-signalised-4way"], observation="lidar")


def _reference_leader(env: PoraDrivingEnv) -> tuple[float, float] | None:
    """`route_leader` the slow, obvious way: every vehicle projected onto the route resampled every
    2 cm (nearest sample: s, and the left offset from the local direction), the nearest ahead within
    1.8 m of it and 100 m; None when none is (the observation then reads 100 m and 0 m/s)."""
    from sim_client.env import AV_ID

    grid = np.arange(0.0, env.route_s[-1], 0.02)
    gx, gy = np.interp(grid, env.route_s, env._route_x), np.interp(grid, env.route_s, env._route_y)

    def project(x: float, y: float) -> tuple[float, float, float]:
        k = int(np.argmin(np.hypot(gx - x, gy - y)))
        j = min(k, len(grid) - 2)
        d = np.array([gx[j + 1] - gx[j], gy[j + 1] - gy[j]])
        left = float(d[0] * (y - gy[k]) - d[1] * (x - gx[k])) / float(np.hypot(*d))
        return float(grid[k]), left, float(np.arctan2(d[1], d[0]))

    st = env._history[-1]
    s_av = project(env.x, env.y)[0]
    best: tuple[float, float] | None = None
    for i, vid in enumerate(st.ids):
        if vid == AV_ID:
            continue
        s, left, direction = project(float(st.xy[i, 0]), float(st.xy[i, 1]))
        gap = s - s_av - 0.5 * (env.cfg.av_length_m + float(st.length[i]))
        if s > s_av and abs(left) <= 1.8 and gap < 100.0 and (best is None or gap < best[0]):
            best = (gap, env.speed - float(st.speed[i]) * float(np.cos(st.heading[i] - direction)))
    return best


def test_the_lead_observation_gives_the_speed_limit_and_the_vehicle_ahead_along_the_route(server, catalogue) -> None:
    """`+route+lead`: the own state ends with the lane's speed limit and the gap to and closing speed on
    the nearest vehicle ahead along the route, as a brute-force projection over the resampled route
    gives them (2 cm samples: the gap to within a few cm), on highway traffic where leaders come and go."""
    from sim_client.env import LEAD_RANGE_M, ROUTE_PREVIEW_M

    env = _env(server, catalogue["gen-highway-3lane"], metric=None, observation="state+route+lead", max_episode_s=40.0)
    try:
        obs, _ = env.reset(seed=3)
        assert obs.shape == env.observation_space.shape == (4 * 8 + 6 + 2 * len(ROUTE_PREVIEW_M) + 3,)
        seen = 0
        for _ in range(60):
            lane_limit = env.net.getLane(libsumo_lane(env)).getSpeed() if libsumo_lane(env) else None
            limit, gap, closing = float(obs[-3]) * 20.0, float(obs[-2]) * LEAD_RANGE_M, float(obs[-1]) * 20.0
            assert limit == pytest.approx(env._limit_at(env._route_progress(env.x, env.y)[0]), abs=1e-5)
            if lane_limit is not None:
                assert limit == pytest.approx(lane_limit, abs=1e-5)
            want = _reference_leader(env)
            if want is None:
                assert (gap, closing) == (pytest.approx(LEAD_RANGE_M), 0.0)
            else:
                seen += 1
                assert gap == pytest.approx(max(want[0], 0.0), abs=0.05)
                assert closing == pytest.approx(want[1], abs=1e-3)
            obs, _r, term, trunc, _ = env.step(np.array([0.6, 0.0], dtype=np.float32))
            if term or trunc:
                break
        assert seen > 5, "no vehicle ahead along the route in the episode: the comparison did not run"
    finally:
        env.close()


def libsumo_lane(env: PoraDrivingEnv) -> str:
    """The lane SUMO has the AV on ("" inside a junction): its speed limit is the observation's."""
    import libsumo

    from sim_client.env import AV_ID

    lane = libsumo.vehicle.getLaneID(AV_ID)
    return "" if lane.startswith(":") else lane


def test_the_speed_cap_pays_progress_up_to_the_lanes_limit(server, catalogue) -> None:
    """RewardWeights.speed_cap: at full throttle on the urban road (13.9 m/s), the progress paid is the
    metres gained until the AV passes the limit and cap x limit x 0.5 s after; the motion is the same."""
    from sim_client.env import RewardWeights

    env = _env(
        server,
        catalogue["gen-signalised-4way"],
        metric=None,
        max_episode_s=20.0,
        weights=RewardWeights(speed_cap=1.0),
    )
    try:
        env.reset(seed=3)
        capped = 0
        for _ in range(30):
            limit = env._limit_at(env.s_best)
            _obs, _r, term, trunc, info = env.step(np.array([1.0, 0.0], dtype=np.float32))
            paid = info["reward_terms"]["progress"] / env.cfg.weights.progress
            assert paid == pytest.approx(min(info["progress_m"], limit * env.cfg.decision_dt_s), rel=1e-12)
            capped += info["progress_m"] > limit * env.cfg.decision_dt_s + 0.01
            if term or trunc:
                break
        assert capped >= 3, "the AV never drove faster than the limit: the cap was not exercised"
    finally:
        env.close()


def test_choosing_scenarios_by_steps_gives_each_the_same_share_of_the_experience(server, catalogue) -> None:
    """MultiScenarioEnv(choice="steps"): each episode in the scenario with the fewest decision steps so
    far, so a scenario whose episodes are 4x longer (here 20 s against 5 s limits) is drawn about a
    quarter as often and the steps stay within one episode of even; "episodes" draws both alike."""
    from sim_client.rl import MultiScenarioEnv

    cfgs = [
        EnvConfig(
            scenario_dir=catalogue[name],
            server_url=server.url,
            level="free",
            observation="state",
            metric=None,
            warmup_s=10.0,
            max_episode_s=limit_s,
        )
        for name, limit_s in (("gen-highway-3lane", 20.0), ("gen-signalised-4way", 5.0))
    ]
    env = MultiScenarioEnv(cfgs, choice="steps")
    try:
        env.reset(seed=7)
        picks, longest = [], 0
        for _ in range(10):
            picks.append(env.index)
            before = list(env.steps_in)
            assert env.steps_in[env.index] == min(before)  # the scenario behind is the one chosen
            n = 0
            while True:
                _o, _r, term, trunc, _ = env.step(np.array([0.2, 0.0], dtype=np.float32))
                n += 1
                if term or trunc:
                    break
            longest = max(longest, n)
            assert env.steps_in[picks[-1]] == before[picks[-1]] + n
            env.reset()
        assert abs(env.steps_in[0] - env.steps_in[1]) <= longest
        assert picks.count(1) >= 2 * picks.count(0), picks  # the short-episode scenario, more often
    finally:
        env.close()
    with pytest.raises(ValueError, match="scenario choice: 'rounds'"):
        MultiScenarioEnv(cfgs, choice="rounds")  # type: ignore[arg-type]


def test_the_clis_scenario_choices_are_the_environments() -> None:
    """cli_common spells the choices out (a fast --help imports no SUMO); they must be ScenarioChoice's."""
    from typing import get_args

    from sim_client.cli_common import SCENARIO_CHOICES
    from sim_client.rl import MultiScenarioEnv, ScenarioChoice

    assert get_args(ScenarioChoice) == SCENARIO_CHOICES
    with pytest.raises(ValueError, match="scenario choice: 'laps'"):
        MultiScenarioEnv([EnvConfig(scenario_dir=Path("unused"))], choice="laps")  # type: ignore[arg-type]


def test_the_throttle_maps_to_the_configured_limits(server, tmp_path) -> None:
    """action[0] = +-1 held for a 0.5 s decision step changes the AV's speed by max_accel_mps2 x 0.5 s
    and -max_decel_mps2 x 0.5 s, linear in between; the cars a policy drives use the same mapping."""
    from rl_helpers import build_straight_road

    from sim_client.env import throttle_accel

    assert throttle_accel(0.5, 4.0, 3.0) == 2.0 and throttle_accel(-0.5, 4.0, 3.0) == -1.5
    assert throttle_accel(0.0, 4.0, 3.0) == 0.0
    # The CLIs spell the defaults out (no SUMO import for --help); they must be the environment's.
    from service.cli.main import build_parser

    for argv in (["rl", "train", "--metric", "pora", "--scenarios", "x"], ["rl", "study", "out"]):
        args = build_parser(argv).parse_args(argv)
        assert (args.max_accel, args.max_decel) == (EnvConfig.max_accel_mps2, EnvConfig.max_decel_mps2)
    road = build_straight_road(tmp_path / "straight")
    for accel, decel in ((2.5, 5.0), (4.0, 4.0)):
        env = _env(server, road, level="low", warmup_s=5.0, max_accel_mps2=accel, max_decel_mps2=decel)
        try:
            env.reset(seed=0)
            v0 = env.speed
            env.step(np.array([1.0, 0.0], dtype=np.float32))
            assert env.speed == pytest.approx(v0 + accel * env.cfg.decision_dt_s, abs=1e-9)
            env.step(np.array([-0.5, 0.0], dtype=np.float32))
            assert env.speed == pytest.approx(v0 + (accel - 0.5 * decel) * env.cfg.decision_dt_s, abs=1e-9)
        finally:
            env.close()


def test_an_episode_can_be_given_its_route(server, catalogue) -> None:
    """reset(options={"route": k}) drives the scenario's k-th OD pair (sorted, modulo their number) on
    the seed's traffic, and reset's info names the route; without it the seed draws one; a bad
    index is refused naming the option."""
    import libsumo

    from sim_client.env import AV_ID

    env = _env(server, catalogue["gen-signalised-4way"], metric=None, warmup_s=5.0)
    try:
        n = len(env._od)
        assert n == 12  # four approaches x three exits
        for k in (0, 7, 7 + n):
            _obs, info = env.reset(seed=1, options={"route": k})
            src, dst = env._od[k % n]
            edges = libsumo.vehicle.getRoute(AV_ID)
            assert (edges[0], edges[-1]) == (src, dst) and info["route"] == f"{src}>{dst}"
        _obs, info = env.reset(seed=1)
        again = env.reset(seed=1)[1]
        assert info["route"] == again["route"] and tuple(info["route"].split(">")) in env._od
        with pytest.raises(ValueError, match=r'options\["route"\]'):
            env.reset(seed=1, options={"route": -1})
    finally:
        env.close()


def test_an_av_that_could_not_enter_is_replaced_on_the_next_attempt(server, tmp_path) -> None:
    """Where the AV's lane has no room for 10 s, _insert gives up and reset tries again; the AV of
    the failed attempt is still pending (SUMO's insertion queue, not getIDList) and must go first,
    or SUMO refuses the new one ("The vehicle 'av' to add already exists"; seen on downtown Austin).
    Here a car stands 25 s where the AV enters: the third attempt gets in."""
    import libsumo
    from rl_helpers import build_straight_road

    from sim_client.env import AV_ID

    road = build_straight_road(tmp_path / "straight")
    (road / "low.rou.xml").write_text(
        '<routes><route id="r" edges="ab"/><vehicle id="blocker" route="r" depart="0" departPos="0">'
        '<stop lane="ab_0" startPos="0" endPos="6" duration="25"/></vehicle></routes>\n'
    )
    env = _env(server, road, level="low", warmup_s=1.0, metric=None)
    try:
        _obs, info = env.reset(seed=0)
        assert AV_ID in libsumo.vehicle.getIDList() and info["route"] == "ab>ab"
        assert env.session is not None and env.session.time > 20.0  # it waited behind the standing car
    finally:
        env.close()


def test_a_stressed_episode_is_the_plain_one_on_its_seed_but_for_the_family(server, catalogue) -> None:
    """The stress family's draws have a stream of their own: on one seed the stressed episode's AV
    takes the plain episode's route, in traffic started from the same SUMO seed (the first vehicles
    in the network are the same ones, at the same places), so a stress table can be read as the
    difference from the plain table on the same seeds. The violation family changes vehicle types
    only, not who departs when."""
    import libsumo

    from sim_client.stress import StressSpec

    def first_state(env: PoraDrivingEnv, seed: int) -> tuple[str, list[tuple[str, tuple[float, float]]]]:
        info = env.reset(seed=seed)[1]
        cars = sorted(libsumo.vehicle.getIDList())[:5]
        return info["route"], [(v, libsumo.vehicle.getPosition(v)) for v in cars]

    scen = catalogue["gen-signalised-4way"]
    plain = _env(server, scen, metric=None, warmup_s=5.0)
    try:
        want = [first_state(plain, s) for s in range(6)]
    finally:
        plain.close()
    stressed = _env(server, scen, metric=None, warmup_s=5.0, stress=StressSpec(("violation",), 0.9, 0.1))
    try:
        got = [first_state(stressed, s) for s in range(6)]
    finally:
        stressed.close()
    assert [r for r, _ in got] == [r for r, _ in want]
    assert len({r for r, _ in want}) > 1  # the seeds draw different routes: the pairing is not a coincidence
    for (_, g), (_, w) in zip(got, want, strict=True):
        assert [v for v, _ in g] == [v for v, _ in w]
        np.testing.assert_allclose([p for _, p in g], [p for _, p in w], atol=1.0)
