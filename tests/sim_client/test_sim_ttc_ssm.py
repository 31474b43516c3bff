"""TTC-1 agrees with SUMO's device.ssm follow TTC on a real car-following run."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from service.contract.schemas import SurrogatesRequest
from service.engine import Engine
from sim_client.runner import SessionConfig, SumoSession
from tests.rl.rl_helpers import build_straight_road


def _ssm_ttc(path: Path) -> dict[float, float]:
    """time -> TTC of the follower on its leader, from the ssm output."""
    out: dict[float, float] = {}
    for conflict in ET.parse(path).getroot().iter("conflict"):
        if conflict.get("ego") != "follower":
            continue
        times = [float(t) for t in conflict.find("timeSpan").get("values").split()]  # type: ignore[union-attr]
        ttcs = conflict.find("TTCSpan").get("values").split()  # type: ignore[union-attr]
        for t, v in zip(times, ttcs, strict=True):
            if v not in ("NA", "-1", "-1.00"):
                out[round(t, 1)] = float(v)
    return out


def test_ttc1_matches_device_ssm(tmp_path: Path) -> None:
    road = build_straight_road(tmp_path / "road")
    (road / "follow.rou.xml").write_text(
        '<routes><vType id="slow" length="4.6" width="1.9" maxSpeed="8" sigma="0"/>'
        '<vType id="fast" length="4.6" width="1.9" maxSpeed="20" sigma="0" decel="2.0" tau="0.5"/>'
        '<route id="r" edges="ab"/>'
        '<vehicle id="leader" type="slow" route="r" depart="0" departSpeed="8" departPos="120"/>'
        '<vehicle id="follower" type="fast" route="r" depart="0" departSpeed="20" departPos="0"/></routes>\n'
    )
    ssm = tmp_path / "ssm.xml"
    cfg = SessionConfig(road / "straight.net.xml", [road / "follow.rou.xml"], seed=0, ssm=True, ssm_output=ssm)
    cfg.extra_args = [
        "--device.ssm.range",
        "150",
        "--device.ssm.thresholds",
        "20 0 20",
        "--device.ssm.trajectories",
        "true",
    ]
    history: list[dict[str, dict[str, float]]] = []
    with SumoSession(cfg) as sess:
        for _ in range(200):
            st = sess.step()
            history.append(
                {
                    v: {
                        "t": st.time_s,
                        "x": float(st.xy[i, 0]),
                        "y": float(st.xy[i, 1]),
                        "h": float(st.heading[i]),
                        "v": float(st.speed[i]),
                    }
                    for i, v in enumerate(st.ids)
                }
            )
    sumo_ttc = _ssm_ttc(ssm)
    engine = Engine()
    compared = 0
    for k in range(25, len(history), 15):
        now = history[k]
        t = round(now["follower"]["t"], 1) if "follower" in now else None
        if t is None or t not in sumo_ttc or "leader" not in now:
            continue
        parts = []
        for vid in ("follower", "leader"):
            track = [
                {
                    "t_s": h[vid]["t"],
                    "x": h[vid]["x"],
                    "y": h[vid]["y"],
                    "heading": h[vid]["h"],
                    "vx": h[vid]["v"] * math.cos(h[vid]["h"]),
                    "vy": h[vid]["v"] * math.sin(h[vid]["h"]),
                }
                for h in history[k - 20 : k + 1]
                if vid in h
            ]
            parts.append({"id": vid, "type": "vehicle", "length_m": 4.6, "width_m": 1.9, "track": track})
        f = now["follower"]
        cand = [
            {
                "t_s": f["t"] + 0.1 * j,
                "x": f["x"] + f["v"] * 0.1 * j * math.cos(f["h"]),
                "y": f["y"] + f["v"] * 0.1 * j * math.sin(f["h"]),
                "vx": f["v"] * math.cos(f["h"]),
                "vy": f["v"] * math.sin(f["h"]),
            }
            for j in range(1, 51)
        ]
        req = SurrogatesRequest.model_validate(
            {
                "scene": {"ego_id": "follower", "participants": parts},
                "candidates": [{"id": "c", "states": cand}],
                "metrics": ["ttc1"],
                "horizon_s": 30.0,
            }
        )
        ours = engine.surrogates(req).results[0].ttc1
        assert ours is not None and ours.ttc_s is not None
        assert ours.ttc_s == pytest.approx(sumo_ttc[t], rel=0.02, abs=0.02), t
        compared += 1
    assert compared >= 3
