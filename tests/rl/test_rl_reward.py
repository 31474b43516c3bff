"""The reward pays progress: standing still loses to SUMO's driver on every default training scenario.

Real SUMO and a real `pora serve` on loopback. The episodes run under the default time limit
(twice SUMO's driver's expected travel time for the route); only the warm-up is shortened to
20 s (traffic enters from the network's edges during it) to keep the suite fast.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rl_helpers import build_straight_road

from sim_client.env import METRICS, REWARD_TERMS, EnvConfig, PoraDrivingEnv, _red_intervals
from sim_client.rl import DEFAULT_TRAINING_SCENARIOS

STAND = np.array([-1.0, 0.0], np.float32)  # full brake, on the route: stopped within a second, and stays
FOLLOW = np.zeros(2, np.float32)  # SUMO's driver ignores the action (control="sumo")


def _episode(
    server, scenario: Path, control: str, action: np.ndarray, seed: int, level: str = "free", **kw: Any
) -> dict[str, Any]:
    env = PoraDrivingEnv(
        EnvConfig(
            scenario_dir=scenario,
            level=level,
            server_url=server.url,
            observation="state",
            control=control,  # type: ignore[arg-type]
            warmup_s=20.0,
            **kw,
        )
    )
    try:
        _, start = env.reset(seed=seed)
        total = 0.0
        while True:
            _, r, term, trunc, info = env.step(action)
            assert math.isclose(r, sum(info["reward_terms"][k] for k in REWARD_TERMS), abs_tol=1e-9)
            total += r
            if term or trunc:
                break
        ep = dict(info["pora_episode"])
        assert math.isclose(total, ep["return"], abs_tol=1e-6)
        ep.update(
            start=start, terminated=term, truncated=trunc, gamma=env.cfg.weights.gamma, w_p=env.cfg.weights.progress
        )
        return ep
    finally:
        env.close()


def test_red_intervals_of_a_signal_program() -> None:
    # The catalogue's signalised junction: 45 s of green (with 3 s yellow counted as stop) in 90.
    prog = [(37.0, "G"), (5.0, "G"), (3.0, "y"), (37.0, "r"), (5.0, "r"), (3.0, "r")]
    assert _red_intervals(prog, 0) == ([48.0], 90.0)
    # A red that wraps around the cycle's end is one interval, not two.
    assert _red_intervals([(10.0, "r"), (20.0, "G"), (5.0, "r")], 0) == ([15.0], 35.0)
    # Two reds apart are two waits (sum of squares), not one long one.
    assert _red_intervals([(10.0, "r"), (20.0, "G"), (5.0, "r"), (5.0, "g")], 0) == ([5.0, 10.0], 40.0)
    assert _red_intervals([(10.0, "G")], 0) == ([], 10.0)


@pytest.mark.parametrize("name", DEFAULT_TRAINING_SCENARIOS)
def test_standing_still_earns_less_than_sumo_driver(server, catalogue, name: str) -> None:
    """Same seed, so the same route and the same traffic until the AV's behaviour differs. One
    episode each gives every metric's training reward: the metric never changes the motion, so
    the env logs all four risks beside the metric-free reward and each metric's return is the
    metric-free return minus gamma times that metric's summed risk."""
    scenario = catalogue[name]  # a KeyError if the default training set grows beyond the test catalogue
    sumo = _episode(server, scenario, "sumo", FOLLOW, seed=11, metric=None, log_risks=METRICS)
    stand = _episode(server, scenario, "agent", STAND, seed=11, metric=None, log_risks=METRICS)
    assert sumo["route_m"] == pytest.approx(stand["route_m"], abs=5.0), "the same seed drives the same route"
    # The time limit is long enough to arrive at SUMO's driver's pace, and it did.
    assert sumo["arrived"] and sumo["terminated"] and sumo["time_s"] < sumo["time_limit_s"], sumo
    assert sumo["time_limit_s"] == pytest.approx(2.0 * sumo["expected_travel_time_s"])
    assert sumo["route_completion"] == 1.0 and sumo["terms"]["route_left"] == 0.0
    # Standing waits out the clock and is charged the route it left.
    assert stand["truncated"] and not stand["arrived"] and stand["time_s"] >= stand["time_limit_s"], stand
    assert stand["mean_speed_mps"] < 0.2 and stand["route_completion"] < 0.02, stand
    left_m = stand["route_m"] * (1.0 - stand["route_completion"])
    assert stand["terms"]["route_left"] == pytest.approx(-stand["w_p"] * left_m, rel=1e-6)
    assert stand["terms"]["risk"] == 0.0 and sumo["terms"]["risk"] == 0.0  # metric None: logged, not rewarded
    assert stand["return"] < sumo["return"], (stand, sumo)  # the metric-free (evaluation) reward
    for m in METRICS:
        sumo_m = sumo["return"] - sumo["gamma"] * sumo["risk_totals"][m]
        stand_m = stand["return"] - stand["gamma"] * stand["risk_totals"][m]
        assert stand_m < sumo_m, (m, stand_m, sumo_m)


def test_a_crash_does_not_dodge_the_route_left(server, tmp_path) -> None:
    """Holding 15 m/s behind the 6 m/s leader rear-ends it: the episode ends there and pays the
    collision and the route not driven; the time limit comes from the road (800 m at 25 m/s)."""
    road = build_straight_road(tmp_path / "straight")
    ep = _episode(server, road, "agent", FOLLOW, seed=0, level="low", metric="ttc2", depart_speed_mps=15.0)
    assert ep["start"]["expected_travel_time_s"] == pytest.approx(800.0 / 25.0)
    assert ep["collision"] and ep["terminated"] and not ep["arrived"], ep
    left_m = ep["route_m"] * (1.0 - ep["route_completion"])
    assert left_m > 100.0
    assert ep["terms"]["route_left"] == pytest.approx(-ep["w_p"] * left_m, rel=1e-6)
    assert ep["terms"]["collision"] < 0.0


def test_train_prints_a_check_episode_with_completion_and_speed(server, tmp_path, capsys) -> None:
    """`pora rl train` ends with a check episode per scenario: route completion and mean speed
    beside the conflicts, printed and kept in check.json; its reward options reach the run."""
    import json

    from service.cli.main import main

    road = build_straight_road(tmp_path / "straight")
    out = tmp_path / "run"
    code = main(
        [
            "rl",
            "train",
            "--metric",
            "ttc2",
            "--scenarios",
            str(road),
            "--level",
            "low",
            "--timesteps",
            "64",
            "--n-steps",
            "64",
            "--server",
            server.url,
            "--observation",
            "state",
            "--out",
            str(out),
            "--warmup-s",
            "5",
            "--max-episode-s",
            "10",
            "--speed-cap",
            "1.2",
            "--risk-weight",
            "0.5",
            "--ent-coef",
            "0.005",
            "--max-accel",
            "4",
            "--max-decel",
            "3.5",
            "--checkpoint-every",
            "64",
        ]
    )
    assert code == 0
    # The reward options reach the run (and its config.json, which a resume is checked against).
    saved = json.loads((out / "config.json").read_text())
    assert saved["weights"]["speed_cap"] == 1.2 and saved["weights"]["gamma"] == 0.5
    assert saved["ent_coef"] == 0.005
    from stable_baselines3 import PPO

    assert PPO.load(out / "model.zip", device="cpu").ent_coef == 0.005  # it reached PPO itself
    # The throttle limits too, and the controller's evaluation reads them back, final model or checkpoint.
    from sim_client.rl import action_limits, latest_checkpoint

    assert (saved["max_accel_mps2"], saved["max_decel_mps2"]) == (4.0, 3.5)
    ckpt = latest_checkpoint(out / "checkpoints")
    assert ckpt is not None and action_limits(ckpt[0]) == action_limits(out / "model.zip") == (4.0, 3.5)
    assert action_limits(tmp_path / "elsewhere" / "model.zip") == (2.5, 5.0)
    # ... and drives with them: the same policy without its run's config.json (the defaults) drives otherwise.
    import shutil

    from sim_client.rl import NORMALIZER_FILE, EpisodeTask, run_episode

    bare = tmp_path / "bare"
    bare.mkdir()
    for name in ("model.zip", NORMALIZER_FILE):
        shutil.copy(out / name, bare / name)
    task = EpisodeTask(
        "c", str(out / "model.zip"), str(road), "low", 0, server.url, "state", warmup_s=5.0, max_episode_s=10.0
    )
    own, defaults = run_episode(task), run_episode(replace(task, policy=str(bare / "model.zip")))
    assert own.mean_speed_mps != defaults.mean_speed_mps
    assert own.route == defaults.route and ">" in own.route  # the record names the AV's route
    assert own == run_episode(task)  # and the difference is the limits', not chance's
    checks = json.loads((out / "check.json").read_text())
    assert len(checks) == 1 and checks[0]["scenario"] == "straight"
    c = checks[0]
    assert 0.0 <= c["route_completion"] <= 1.0 and c["mean_speed_mps"] >= 0.0
    assert c["time_s"] > 0.0 and c["mean_speed_mps"] * c["time_s"] >= c["route_completion"] * c["route_m"] - 5.0
    err = capsys.readouterr().err
    assert f"route completion {c['route_completion']:.2f}, mean speed {c['mean_speed_mps']:.2f} m/s" in err
