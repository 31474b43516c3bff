"""BatchedVecEnv (one wave of server calls for every environment) gives what each environment
alone gives: a real `pora serve` with the learned model on loopback, real SUMO, the latent
observation, auto-resets inside the window."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from rl_helpers import make_server

from sim_client.batched_vec_env import BatchedVecEnv
from sim_client.env import EnvConfig
from sim_client.rl import make_env
from tests.float_bounds import as_float64, modelled_rounding_std, paths_tolerance

N_ENVS = 2
STEPS = 24  # with 5 s episodes (10 decision steps) each environment resets twice in the window


def _configs(catalogue: dict[str, Path], url: str) -> list[EnvConfig]:
    return [
        EnvConfig(
            scenario_dir=catalogue[name],
            server_url=url,
            metric="ttc2",
            log_risks=("ttc1",),
            observation="latent",
            warmup_s=20.0,
            max_episode_s=5.0,
        )
        for name in ("gen-signalised-4way", "gen-highway-3lane")
    ]


def _alone(configs: list[EnvConfig], i: int, actions: np.ndarray) -> dict[str, Any]:
    """Environment i by itself in this process, its own client calling the server one request at
    a time, with SubprocVecEnv's auto-reset; and the scene behind every observation."""
    env = make_env(configs, 1000 + i)()
    inner = env.unwrapped
    try:
        obs, _ = env.reset(seed=7 + i)
        out: dict[str, Any] = {"obs": [obs], "scenes": [inner.current.scene()], "rewards": [], "dones": [], "infos": []}
        for t in range(len(actions)):
            obs, reward, term, trunc, info = env.step(actions[t, i])
            out["rewards"].append(reward)
            out["dones"].append(term or trunc)
            out["infos"].append(info)
            if term or trunc:
                obs, _ = env.reset()
            out["obs"].append(obs)
            out["scenes"].append(inner.current.scene())
        return out
    finally:
        env.close()


def _latent_tolerance(scenes: list[Any]) -> np.ndarray:
    """Per scene and latent element: the served encoder's float32 rounding as modelled in
    tests/float_bounds.py (batched or alone, the encoder's sums only run in another order)."""
    from service.occupancy.features import scene_features
    from service.occupancy.stored import load_predictor

    pred = load_predictor("production")
    rows = []
    for sc in scenes:  # one scene at a time: each row's padding is its own, as the server's batch of one
        inputs = as_float64(pred._tensors([scene_features(sc, pred.cfg.features)]))
        _, (std,) = modelled_rounding_std(pred.net, lambda net, inputs=inputs: [net.latents(inputs)[1]], samples=32)
        rows.append(paths_tolerance(std**2)[0])
    return torch.stack(rows).numpy()


@pytest.mark.timeout(900)
def test_batched_calls_give_each_environment_what_it_gets_alone(catalogue) -> None:
    srv = make_server(model="production").start()
    try:
        configs = _configs(catalogue, srv.url)
        actions = np.random.default_rng(3).uniform(-0.6, 0.6, size=(STEPS, N_ENVS, 2)).astype(np.float32)
        vec = BatchedVecEnv([make_env(configs, 1000 + i) for i in range(N_ENVS)], srv.url)
        try:
            vec.seed(7)
            got_obs = [vec.reset()]
            got_rewards, got_dones, got_infos = [], [], []
            waves_before = vec.waves
            for t in range(STEPS):
                obs, rewards, dones, infos = vec.step(actions[t])
                got_obs.append(obs)
                got_rewards.append(rewards)
                got_dones.append(dones)
                got_infos.append(infos)
            waves, calls = vec.waves - waves_before, vec.calls
        finally:
            vec.close()
        # Each decision step is one wave of reward calls and one of encodes, every environment's
        # calls in each: far fewer waves than calls (an episode start adds its encode to a wave).
        assert STEPS * 2 <= waves < STEPS * 2 + 2 * N_ENVS and calls >= STEPS * 2 * N_ENVS
        dim = vec.observation_space.shape[0] - 6  # the latent, then the AV's own state
        for i in range(N_ENVS):
            ref = _alone(configs, i, actions)
            # The motion never depends on the server: the same actions give the same SUMO runs,
            # scenes and TTC answers, so rewards, endings and infos are exactly the same.
            assert [bool(d[i]) for d in got_dones] == ref["dones"]
            assert [float(r[i]) for r in got_rewards] == [float(np.float32(r)) for r in ref["rewards"]]
            assert any(ref["dones"])
            for got, want in zip((infos[i] for infos in got_infos), ref["infos"], strict=True):
                for key in ("reward_terms", "risks", "conflict", "collision", "arrived", "progress_m"):
                    assert got[key] == want[key], key
                assert got.get("pora_episode") == want.get("pora_episode")
            got_i = np.stack([o[i] for o in got_obs])
            want_i = np.stack(ref["obs"])
            assert np.array_equal(got_i[:, dim:], want_i[:, dim:])
            tol = _latent_tolerance(ref["scenes"])
            diff = np.abs(got_i[:, :dim].astype(np.float64) - want_i[:, :dim].astype(np.float64))
            # float32 observations: the answers' own rounding to float32 on top of the encoder's.
            bound = tol + np.abs(want_i[:, :dim]).astype(np.float64) * 2.0**-23
            assert bool((diff <= bound).all()), float((diff - bound).max())
            # Not trivially so: the other environment's latents are not within it.
            other = np.stack([o[1 - i] for o in got_obs])[:, :dim]
            assert bool((np.abs(other.astype(np.float64) - want_i[:, :dim]) > bound).any())
    finally:
        srv.kill()
