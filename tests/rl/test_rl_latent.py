"""The paper's observation: the served model's frozen encoder latent, over the network."""

from __future__ import annotations

import numpy as np
from gymnasium.utils.env_checker import check_env
from rl_helpers import make_server

from service.contract.schemas import Scene
from sim_client.env import AV_ID, EnvConfig, PoraDrivingEnv
from sim_client.penetration import PenetrationSpec, PenetrationWrapper, _scene_json


def test_latent_observation_from_the_served_encoder(catalogue) -> None:
    srv = make_server(model="production").start()
    try:
        cfg = EnvConfig(
            scenario_dir=catalogue["gen-signalised-4way"],
            server_url=srv.url,
            metric="pora",
            observation="latent",
            warmup_s=20.0,
            max_episode_s=5.0,
        )
        env = PoraDrivingEnv(cfg)
        try:
            assert env.latent_dim > 0
            obs, _ = env.reset(seed=2)
            assert obs.shape == (env.latent_dim + 6,) and np.isfinite(obs).all()
            check_env(env, skip_render_check=True)
        finally:
            env.close()
        _penetration_with_latents(catalogue, srv.url)
    finally:
        srv.kill()


def _penetration_with_latents(catalogue, url: str) -> None:
    """AV penetration with the latent observation: each controlled car's scene is a valid scene
    with that car as the ego, and its observation is its own encoder latent."""
    cfg = EnvConfig(
        scenario_dir=catalogue["gen-highway-3lane"],
        server_url=url,
        metric=None,
        observation="latent",
        warmup_s=30.0,
        max_episode_s=4.0,
        sumo_states="all",
    )
    seen: list[np.ndarray] = []

    def policy(obs: np.ndarray) -> np.ndarray:
        seen.append(obs.copy())
        return np.zeros((len(obs), 2))

    env = PenetrationWrapper(PoraDrivingEnv(cfg), policy, PenetrationSpec(1.0, radius_m=100.0))
    try:
        env.reset(seed=4)
        inner = env.unwrapped
        assert isinstance(inner, PoraDrivingEnv)
        for _ in range(3):
            env.step(np.zeros(2, np.float32))
            for vid, car in env.fleet.cars.items():
                scene = Scene.model_validate_json(_scene_json(inner, car))
                ids = {q.id for q in scene.participants}
                assert scene.ego_id == vid and vid in ids and scene.map is not None and scene.map.lanes
                # The AV is one of its participants when it is near (the scene's 60 m).
                st = inner._history[-1]
                i, j = st.ids.index(vid), st.ids.index(AV_ID)
                d = float(np.hypot(*(st.xy[i] - st.xy[j])))
                if abs(d - cfg.radius_m) > 0.5:  # SUMO's position and the bicycle's differ by centimetres
                    assert (AV_ID in ids) == (d < cfg.radius_m)
        assert seen and all(o.shape[1] == inner.latent_dim + 6 and np.isfinite(o).all() for o in seen)
        many = [o for o in seen if len(o) > 1]
        assert many and all(len(np.unique(o[:, : inner.latent_dim], axis=0)) == len(o) for o in many)
    finally:
        env.close()
