"""AV penetration on real SUMO and a real `pora serve`: the policy drives a share of the cars.

Share 0 is the single-AV episode, record for record; share 0.5 has the policy drive about half
of the passenger cars, each placed where its own bicycle puts it, with its own observation.
"""

from __future__ import annotations

from dataclasses import asdict, replace
from pathlib import Path

import libsumo
import numpy as np
from rl_helpers import Server

from sim_client.env import AV_ID, EnvConfig, PoraDrivingEnv
from sim_client.penetration import SUMO_SPEED_MODE, PenetrationSpec, PenetrationWrapper, controlled
from sim_client.rl import EpisodeTask, run_episode


def test_draw_is_seeded_order_free_and_nested() -> None:
    ids = [f"v{i}" for i in range(400)]
    quarter = {v for v in ids if controlled(7, v, 0.25)}
    half = {v for v in ids if controlled(7, v, 0.5)}
    assert quarter < half  # every car driven at 25 % is driven at 50 %
    assert 0.18 < len(quarter) / 400 < 0.32 and 0.42 < len(half) / 400 < 0.58
    assert {v for v in reversed(ids) if controlled(7, v, 0.5)} == half
    assert {v for v in ids if controlled(8, v, 0.5)} != half  # another episode, another draw
    assert not any(controlled(7, v, 0.0) for v in ids)


def test_penetration_zero_is_the_single_av_episode(server: Server, catalogue: dict[str, Path]) -> None:
    task = EpisodeTask(
        controller="cruise",
        policy="cruise",
        scenario_dir=str(catalogue["gen-signalised-4way"]),
        level="free",
        seed=1003,
        server_url=server.url,
        observation="state",
        warmup_s=20.0,
        max_episode_s=12.0,
    )
    alone = asdict(run_episode(task))
    zero = asdict(run_episode(replace(task, penetration=0.0)))
    assert zero.pop("penetration") == 0.0 and alone.pop("penetration") == -1.0
    assert zero.pop("controlled") == 0 and alone.pop("controlled") == 0
    assert zero.pop("candidates") > 0  # there were cars to decide, and none was taken
    alone.pop("candidates")
    assert zero == alone


def test_half_penetration_drives_about_half_the_cars(server: Server, catalogue: dict[str, Path]) -> None:
    cfg = EnvConfig(
        scenario_dir=catalogue["gen-highway-3lane"],
        level="free",
        server_url=server.url,
        metric=None,
        # each car's own state with its own route ahead, speed limit and leader, in the AV's layout
        observation="state+route+lead",
        warmup_s=30.0,
        max_episode_s=10.0,
        sumo_states="all",
    )
    calls: list[np.ndarray] = []

    def policy(obs: np.ndarray) -> np.ndarray:
        calls.append(obs.copy())
        return np.tile([0.4, 0.0], (len(obs), 1))

    env = PenetrationWrapper(PoraDrivingEnv(cfg), policy, PenetrationSpec(0.5))
    try:
        env.reset(seed=11)
        fleet = env.fleet
        checked_positions = 0
        info: dict = {}
        for _ in range(40):  # the 10 s limit ends it at 20
            _obs, _r, term, trunc, info = env.step(np.array([0.2, 0.0], np.float32))
            st = env.unwrapped._history[-1]
            for vid, car in fleet.cars.items():
                assert libsumo.vehicle.getSpeedMode(vid) == 0
                i = st.ids.index(vid)
                # SUMO has the car where the policy's bicycle put it (moveToXY every substep).
                assert np.hypot(st.xy[i, 0] - car.x, st.xy[i, 1] - car.y) < 0.2
                checked_positions += 1
            for vid in st.ids:
                if vid != AV_ID and vid not in fleet.cars and vid not in fleet.counts.controlled_ids:
                    assert libsumo.vehicle.getSpeedMode(vid) == SUMO_SPEED_MODE  # SUMO's own driver
            if term or trunc:
                break
        counts = fleet.counts
        expected = sorted(v for v in fleet.decided if controlled(11, v, 0.5))
        assert sorted(counts.controlled_ids) == expected
        assert counts.candidates == len(fleet.decided) >= 20
        assert 0.3 <= counts.controlled / counts.candidates <= 0.7
        assert checked_positions > 0 and calls
        # One policy call a decision step for every controlled car, each with its own observation.
        assert all(c.shape == (len(c), env.observation_space.shape[0]) for c in calls)
        assert sum(len(c) for c in calls) == counts.decisions
        assert any(len(np.unique(c, axis=0)) == len(c) > 1 for c in calls)
        # Each car reads its own leader along its own route: some had one within range, at different gaps.
        gaps = np.concatenate([c[:, -2] for c in calls])
        assert (gaps < 1.0).any() and len(np.unique(gaps)) > 2
        assert trunc and info["penetration"]["controlled"] == counts.controlled
    finally:
        env.close()
