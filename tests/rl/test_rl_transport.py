"""The environment's requests: the scene it writes as JSON is the scene the schema builds, and
the pipelined client path answers, refuses and retries as the retrying client does."""

from __future__ import annotations

import math
from typing import cast

import numpy as np
import pytest
from rl_helpers import make_server

from service.contract.schemas import (
    Participant,
    ParticipantType,
    PoraRequest,
    PoraResponse,
    Scene,
    SurrogatesRequest,
    SurrogatesResponse,
    TrackState,
)
from sim_client.clients import PoraClient, PoraError, Retry
from sim_client.env import AV_ID, EnvConfig, PoraDrivingEnv


def _reference_scene(env: PoraDrivingEnv) -> Scene:
    """The scene built the schema's way (pydantic objects per state), as the environment first did."""
    last = env._history[-1]
    centre = np.array([env.x, env.y])
    near = {
        vid
        for vid, xy in zip(last.ids, last.xy, strict=True)
        if vid == AV_ID or float(np.hypot(*(xy - centre))) <= env.cfg.radius_m
    }
    tracks: dict[str, list[TrackState]] = {}
    meta: dict[str, tuple[str, float, float]] = {}
    for st in env._history:
        vel = np.stack([st.speed * np.cos(st.heading), st.speed * np.sin(st.heading)], axis=-1)
        for i, vid in enumerate(st.ids):
            if vid not in near:
                continue
            tracks.setdefault(vid, []).append(
                TrackState(
                    t_s=round(st.time_s, 3),
                    x=float(st.xy[i, 0]),
                    y=float(st.xy[i, 1]),
                    heading=float(st.heading[i]),
                    vx=float(vel[i, 0]),
                    vy=float(vel[i, 1]),
                )
            )
            meta[vid] = (st.types[i], float(st.length[i]), float(st.width[i]))
    parts = [
        Participant(
            id=vid, type=cast(ParticipantType, meta[vid][0]), length_m=meta[vid][1], width_m=meta[vid][2], track=tr
        )
        for vid, tr in tracks.items()
    ]
    r = env.cfg.radius_m
    bbox = np.array([centre[0] - r, centre[1] - r, centre[0] + r, centre[1] + r])
    return Scene(
        scene_id=f"{env.cfg.scenario_dir.name}@{last.time_s:.1f}",
        ego_id=AV_ID,
        participants=parts,
        map=env.netmap.spec_map(bbox),
    )


def test_scene_json_is_the_schema_scene(server, catalogue) -> None:
    cfg = EnvConfig(
        scenario_dir=catalogue["gen-signalised-4way"],
        level="congested",
        server_url=server.url,
        metric="ttc2",
        observation="state",
        warmup_s=30.0,
        max_episode_s=8.0,
    )
    env = PoraDrivingEnv(cfg)
    try:
        env.reset(seed=4)
        rng = np.random.default_rng(1)
        crowded = 0
        for _ in range(12):
            sc = env.scene()
            assert sc == _reference_scene(env)
            crowded += len(sc.participants) > 1
            _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
            if term or trunc:
                break
        assert crowded, "every scene had the AV alone: the comparison saw no other vehicle"
    finally:
        env.close()


def _body() -> bytes:
    track = [{"t_s": 0.1 * i, "x": 1.0 * i, "y": 0.0, "vx": 10.0, "vy": 0.0} for i in range(11)]
    plan = [{"t_s": 1.0 + 0.5 * k, "x": 10.0 + 5.0 * k, "y": 0.0, "vx": 10.0, "vy": 0.0} for k in range(1, 8)]
    other = [{"t_s": 0.1 * i, "x": 30.0 + 0.5 * i, "y": 0.0, "vx": 5.0, "vy": 0.0} for i in range(11)]
    req = {
        "scene": {"ego_id": "av", "participants": [{"id": "av", "track": track}, {"id": "o", "track": other}]},
        "candidates": [{"id": "c", "states": plan}],
    }
    return PoraRequest.model_validate(req).model_dump_json(exclude_none=True).encode()


def test_pipelined_calls_answer_as_the_client_does(server) -> None:
    with PoraClient(server.url) as client:
        body = _body()
        pending = [client.start_json("/pora", body, PoraResponse) for _ in range(3)]  # three in flight at once
        answers = [p.result() for p in pending]
        direct = client.pora(PoraRequest.model_validate_json(body))
        assert all(a.results == direct.results for a in answers)
        assert client.idle_connections == 3  # each connection kept alive for the next call
        req = PoraRequest.model_validate_json(body)
        sur = SurrogatesRequest(scene=req.scene, candidates=req.candidates, metrics=["ttc2"])
        again = client.post_json("/surrogates", sur.model_dump_json(exclude_none=True).encode(), SurrogatesResponse)
        assert again.results[0].ttc2 is not None


def test_pipelined_call_raises_a_refusal_at_once(server) -> None:
    with PoraClient(server.url) as client:
        bad = _body().replace(b'"ego_id":"av"', b'"ego_id":"nobody"')
        with pytest.raises(PoraError) as err:
            client.post_json("/pora", bad, PoraResponse)
        assert err.value.status == 422 and "nobody" in err.value.message


def test_pipelined_call_survives_a_server_restart() -> None:
    srv = make_server().start()
    try:
        with PoraClient(srv.url, retry=Retry(retries=12, base_s=0.25, max_s=2.0)) as client:
            body = _body()
            first = client.post_json("/pora", body, PoraResponse)  # leaves a keep-alive connection to a dead server
            srv.kill()
            srv.start()  # the same ports
            again = client.post_json("/pora", body, PoraResponse)
            assert again.results == first.results and math.isfinite(again.results[0].score)
    finally:
        srv.kill()
