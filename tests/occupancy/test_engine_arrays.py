"""The engine's served path reuses what the prediction already fitted instead of fitting the ego again."""

from __future__ import annotations

from service.api.schemas import PoraRequest
from service.engine import Engine
from service.scene_arrays import ego_frame
from tests.occupancy.test_scene_vectorised import _random_scene


def test_the_initial_heading_is_the_prediction_frame() -> None:
    # pora() takes the AV's heading at t0 from the prediction's frame (what ego_frame fits).
    for seed in range(8):
        sc = _random_scene(seed)
        engine = Engine()
        pred = engine.predict([sc])[0]
        assert pred.grid.yaw == ego_frame(sc)[2]
        t0 = sc.t0
        states = [{"t_s": t0 + 0.1 * k, "x": 0.0, "y": 0.0, "vx": 0.0, "vy": 0.0} for k in range(1, 40)]
        req = PoraRequest.model_validate({"scene": sc.model_dump(), "candidates": [{"id": "a", "states": states}]})
        assert engine.pora(req, pred).results[0].score == engine.pora(req).results[0].score
