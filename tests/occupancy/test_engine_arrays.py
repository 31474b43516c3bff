"""The engine's served path reuses what the prediction already fitted instead of fitting the ego again."""

from __future__ import annotations

from service.contract.schemas import PoraRequest
from service.engine import Engine
from service.occupancy.scene_arrays import ego_frame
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


def test_candidate_states_convert_with_headings_absent_null_and_given() -> None:
    import math

    import numpy as np

    from service.contract.schemas import Candidate, SurrogatesRequest
    from service.engine import _candidate_arrays

    def state(k: int, **heading: float | None) -> dict[str, float | None]:
        return {"t_s": 0.1 * k, "x": float(k), "y": -float(k), "vx": 1.0 + k, "vy": 2.0 * k, **heading}

    given = [state(k, heading=0.5 * k) for k in range(3)]
    absent = [state(k) for k in range(5)]
    for mixed in ([state(0, heading=None), state(1)], [state(0), state(1, heading=1.0)]):
        cands = [Candidate.model_validate({"id": str(i), "states": s}) for i, s in enumerate((given, absent, mixed))]
        scene = {"ego_id": "av", "participants": [{"id": "av", "track": [state(0)]}]}
        padded, ids = _candidate_arrays(SurrogatesRequest(scene=scene, candidates=cands))
        assert ids == ["0", "1", "2"] and padded.lengths.tolist() == [3, 5, 2]
        for i, c in enumerate(cands):
            for j in range(5):
                s = c.states[min(j, len(c.states) - 1)]
                want = [s["t_s"], s["x"], s["y"], s["vx"], s["vy"]]
                h = s.get("heading")
                assert padded.times[i, j] == want[0]
                assert padded.states[i, j, :4].tolist() == want[1:]
                assert (math.isnan(padded.states[i, j, 4]) and h is None) or padded.states[i, j, 4] == h
        assert np.isnan(padded.states[1, :, 4]).all()
