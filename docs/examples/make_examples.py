"""Regenerate the example requests in docs/examples/ from the real Argoverse 2 sample.

    .venv/bin/python docs/examples/make_examples.py

Scene at the last observed step (t0 = 4.9 s) with 2 s of history; four candidates for the AV:
its recorded future, keeping its speed, braking at 4 m/s^2, and a gentle left curve.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from service.occupancy.av2_format import read_scenario
from service.occupancy.ground_truth import find_sample_files, load_sample

HERE = Path(__file__).parent
SAMPLE = Path(__file__).resolve().parents[3] / "shared" / "data" / "av2" / "austin-0a1e6f0a"


def main() -> None:
    scene, _, _ = load_sample(SAMPLE, history_steps=20)
    parquet, _ = find_sample_files(SAMPLE)
    tracks = read_scenario(parquet)
    av = next(t for t in tracks.tracks if t.track_id == "AV")
    st = scene.ego.track[-1]
    t0, x0, y0 = st["t_s"], st["x"], st["y"]
    vx, vy, given = st.get("vx") or 0.0, st.get("vy") or 0.0, st.get("heading")
    speed = math.hypot(vx, vy)
    heading = given if given is not None else math.atan2(vy, vx)

    def states(fn) -> list[dict[str, float]]:
        return [fn(i * 0.1) for i in range(1, 61)]

    def along(tau: float, accel: float = 0.0, yaw_rate: float = 0.0) -> dict[str, float]:
        n = 40
        x, y, th, v = x0, y0, heading, speed
        for _ in range(n):
            dt = tau / n
            v = max(v + accel * dt, 0.0)
            th += yaw_rate * dt
            x += v * math.cos(th) * dt
            y += v * math.sin(th) * dt
        return {"t_s": round(t0 + tau, 6), "x": x, "y": y, "vx": v * math.cos(th), "vy": v * math.sin(th)}

    fut = np.asarray(av.timestep)
    recorded = []
    for i, ts in enumerate(av.timestep):
        if ts > 49:
            recorded.append(
                {
                    "t_s": round(ts * 0.1, 6),
                    "x": float(av.x[i]),
                    "y": float(av.y[i]),
                    "vx": float(av.vx[i]),
                    "vy": float(av.vy[i]),
                }
            )
    assert fut.max() >= 109
    candidates = [
        {"id": "recorded", "states": recorded},
        {"id": "keep-speed", "states": states(lambda t: along(t))},
        {"id": "brake", "states": states(lambda t: along(t, accel=-4.0))},
        {"id": "curve-left", "states": states(lambda t: along(t, yaw_rate=0.15))},
    ]
    body = json.loads(scene.model_dump_json(exclude_none=True))
    (HERE / "scene.json").write_text(json.dumps(body, indent=1) + "\n")
    pora = {
        "request_id": "austin-0a1e6f0a",
        "scene": body,
        "predictor": "kinematic",
        "candidates": candidates,
        "params": {
            "beta": 1.0,
            "reaction_time_s": 1.0,
            "decel_mps2": 3.4,
            "weighting": "linear",
            "abort_threshold": 0.65,
            "brake_threshold": 0.9,
        },
    }
    (HERE / "pora_request.json").write_text(json.dumps(pora, indent=1) + "\n")
    sur = {
        "request_id": "austin-0a1e6f0a",
        "scene": body,
        "candidates": candidates,
        "metrics": ["ttc1", "ttc2", "density"],
        "horizon_s": 5.0,
        "predictor": "kinematic",
    }
    (HERE / "surrogates_request.json").write_text(json.dumps(sur, indent=1) + "\n")
    print(f"{len(scene.participants)} participants, {len(candidates)} candidates, t0 = {t0:g} s")


if __name__ == "__main__":
    main()
