"""A few hundred PPO updates' worth of steps raise the return on a simple scenario (seeded)."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rl_helpers import build_straight_road

from sim_client.env import RewardWeights
from sim_client.rl import NORMALIZER_FILE, TrainConfig, latest_checkpoint, load_normalizer, normalizer_path, train


def _straight_road_config(road: Path, server_url: str, out_dir: Path, **changes: Any) -> TrainConfig:
    """TTC-2 PPO on the straight road behind a slow vehicle, with the state observation."""
    base: dict[str, Any] = {
        "metric": "ttc2",
        "scenarios": [road],
        "level": "low",
        "server_url": server_url,
        "out_dir": out_dir,
        "observation": "state",
        "n_steps": 128,
        "batch_size": 64,
        "warmup_s": 5.0,
        "depart_speed_mps": 15.0,
    }
    return TrainConfig(**(base | changes))


@pytest.mark.timeout(900)
def test_ppo_learns_to_brake_behind_a_slow_vehicle(server, tmp_path) -> None:
    road = build_straight_road(tmp_path / "straight")
    cfg = _straight_road_config(
        road,
        server.url,
        tmp_path / "run",
        timesteps=1024,
        seed=0,
        n_epochs=10,
        learning_rate=1e-3,
        log_std_init=-0.5,
        max_episode_s=15.0,
        checkpoint_every=512,
    )
    final = train(cfg, progress=False)
    assert final.exists()
    rows = list(csv.DictReader((tmp_path / "run" / "curves.csv").open()))
    first, last = rows[0], rows[-2:]
    # Holding 15 m/s rear-ends the 6 m/s leader (the collision, 20, and the route left, 0.1 /m); braking in
    # time pays the route left at the 15 s limit too, but 20 less and more metres driven.
    assert float(first["mean_return"]) < -15.0 and int(first["collisions"]) > 0
    late = sum(float(r["mean_return"]) for r in last) / len(last)
    assert late > float(first["mean_return"]) + 10.0, rows
    assert list((tmp_path / "run" / "logs").glob("events.out.tfevents.*")), "TensorBoard events beside the CSV"
    assert (tmp_path / "run" / "logs" / "progress.csv").exists()
    ckpt = latest_checkpoint(tmp_path / "run" / "checkpoints")
    assert ckpt is not None and ckpt[1] >= 512
    # Resuming: the same command with a larger budget continues from the latest checkpoint.
    resumed = TrainConfig(**{**cfg.__dict__, "timesteps": 1280})
    train(resumed, progress=False)
    more = list(csv.DictReader((tmp_path / "run" / "curves.csv").open()))
    assert len(more) == len(rows) + 2
    assert int(more[-1]["timesteps"]) == 1280
    # The normalisation's statistics travel with the model and each checkpoint, and a run trained with
    # them refuses to resume without (its policy would see raw observations it never saw in training).
    assert (tmp_path / "run" / NORMALIZER_FILE).exists()
    ckpt = latest_checkpoint(tmp_path / "run" / "checkpoints")
    assert ckpt is not None and normalizer_path(ckpt[0]).exists()
    obs = np.array([[0.5] * 38], dtype=np.float32)
    seen = load_normalizer(final)(obs)
    assert seen.shape == obs.shape and not np.allclose(seen, obs)
    assert np.array_equal(load_normalizer(tmp_path / "elsewhere" / "model.zip")(obs), obs)
    with pytest.raises(ValueError, match="trained with normalisation"):
        train(
            TrainConfig(
                **{**cfg.__dict__, "timesteps": 1536, "normalize_observation": False, "normalize_reward": False}
            )
        )
    # Nor does it resume with another reward: its weights are in its config.json.
    with pytest.raises(ValueError, match=r"trained with reward weights speed_cap=None"):
        train(TrainConfig(**{**cfg.__dict__, "timesteps": 1536, "weights": RewardWeights(speed_cap=1.0)}))
    # Nor with another entropy bonus: SB3 would load the checkpoint's and ignore the one asked for.
    with pytest.raises(ValueError, match=r"trained with ent_coef=0.0"):
        train(TrainConfig(**{**cfg.__dict__, "timesteps": 1536, "ent_coef": 0.01}))
    # Nor with other throttle limits: the policy's actions would mean other accelerations.
    with pytest.raises(ValueError, match=r"trained with max_accel_mps2=2.5, max_decel_mps2=5.0"):
        train(TrainConfig(**{**cfg.__dict__, "timesteps": 1536, "max_decel_mps2": 2.5}))


def test_a_checkpoints_statistics_sit_beside_it_under_sb3s_name() -> None:
    assert normalizer_path(Path("r/model.zip")) == Path("r/vecnormalize.pkl")
    assert normalizer_path(Path("r/checkpoints/ppo_2048_steps.zip")) == Path(
        "r/checkpoints/ppo_vecnormalize_2048_steps.pkl"
    )


@pytest.mark.timeout(900)
def test_training_survives_a_server_restart_and_counts_every_episode_once(tmp_path) -> None:
    """The same seeded training with and without the server killed and restarted in the middle:
    the clients retry, so every rollout, episode and update is the same, and none is counted twice."""
    import threading
    import time

    from rl_helpers import make_server

    road = build_straight_road(tmp_path / "straight")

    def run(name: str, server_url: str) -> list[dict[str, str]]:
        cfg = _straight_road_config(
            road,
            server_url,
            tmp_path / name,
            timesteps=512,
            seed=3,
            n_epochs=2,
            max_episode_s=10.0,
            checkpoint_every=256,
        )
        train(cfg, progress=False)
        return list(csv.DictReader((tmp_path / name / "curves.csv").open()))

    srv = make_server().start()
    try:
        calm = run("calm", srv.url)
        kill_at: list[float] = []

        def bounce() -> None:
            # Once the second run's first checkpoint is written (256 of its 512 steps), mid-training.
            while not list((tmp_path / "stormy" / "checkpoints").glob("*.zip")):
                time.sleep(0.05)
            kill_at.append(time.monotonic())
            srv.kill()
            time.sleep(1.5)
            srv.start()

        t = threading.Thread(target=bounce, daemon=True)
        t.start()
        stormy = run("stormy", srv.url)
        done_at = time.monotonic()
        t.join(timeout=180)
    finally:
        srv.kill()
    assert kill_at and kill_at[0] < done_at, "the server went down while the second run was training"
    assert len(calm) == 4 and int(calm[-1]["timesteps"]) == 512
    assert stormy == calm, (calm, stormy)
