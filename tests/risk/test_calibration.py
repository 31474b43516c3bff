"""beta calibration from labelled episodes: the paper's constrained criterion."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from service.risk.calibration import LabelledEpisode, calibrate_labelled, golden_section, pora_series


def _episode() -> LabelledEpisode:
    # Two cells, K = 4. Cell A: appears at step 2 with h = 0.9 (weight 1), then fades.
    # Cell B: appears at the collision step 4 with h = 1.0 under weight 0.85.
    h = np.array([[0.0, 0.0], [0.9, 0.0], [0.5, 0.0], [0.2, 1.0]])
    w = np.array([1.0, 0.85])
    return LabelledEpisode(p_collision=h * w, h=h, collision_step=3)


def test_series_is_the_peak_of_the_cox_adjusted_probability_per_step() -> None:
    ep = _episode()
    s = pora_series(ep.p_collision, ep.h, np.array([0.0, 1.0]))
    np.testing.assert_allclose(s[0], [0.0, 0.9, 0.5, 0.85])
    np.testing.assert_allclose(s[1], [0.0, 0.9 * math.exp(-0.1), 0.5 * math.exp(-1.4), 0.85])


def test_smallest_beta_that_makes_the_collision_step_the_peak() -> None:
    # Feasible once 0.85 >= 0.9 exp(-0.1 beta): beta >= 10 ln(0.9 / 0.85) = 0.5716
    res = calibrate_labelled([_episode()], beta_max=5.0, beta_step=0.01)
    assert res.beta == pytest.approx(10 * math.log(0.9 / 0.85), abs=0.011)
    assert res.satisfied_share == 1.0
    assert res.mean_risk_at_collision == pytest.approx(0.85)
    assert res.shares[0] == 0.0  # beta = 0 does not explain the collision


def test_golden_section_finds_a_minimum() -> None:
    x, fx = golden_section(lambda b: (b - 2.3) ** 2 + 1.0, 0.0, 10.0, tol=1e-3)
    assert x == pytest.approx(2.3, abs=1e-3) and fx == pytest.approx(1.0, abs=1e-6)


def test_cli_calibrates_from_heatmaps(tmp_path) -> None:
    # A slow AV at the origin of a 40 x 40 grid; something ahead in phi... appearing at the collision step,
    # a parked one inside Phi from step 2.
    k, rows, cols, res = 4, 40, 40, 0.5
    h = np.zeros((k, rows, cols), np.float32)
    x_min, y_min = -10.0, -10.0

    def cell(x: float, y: float) -> tuple[int, int]:
        return int((y - y_min) / res), int((x - x_min) / res)

    r, c = cell(1.0, 0.0)  # inside phi
    h[3, r - 1 : r + 2, c - 1 : c + 2] = 1.0
    r, c = cell(0.0, 2.6)  # beside the AV, inside Phi, outside phi
    h[1:, r - 1 : r + 2, c - 1 : c + 2] = 0.95
    from service.contract.schemas import HeatmapSet

    hm = HeatmapSet.from_array(h, times_s=[0.5, 1.0, 1.5, 2.0], resolution_m=res, x_min=x_min, y_min=y_min)
    traj = [{"t_s": 0.5 * i, "x": 0.0, "y": 0.0, "vx": 0.0, "vy": 0.0, "heading": 0.0} for i in range(1, 5)]
    body = {
        "episodes": [
            {
                "id": "e1",
                "heatmaps": json.loads(hm.model_dump_json()),
                "av": {"length_m": 4.6, "width_m": 1.9},
                "participants": {"max_length_m": 4.6, "min_width_m": 1.9},
                "trajectory": traj,
                "collision_t_s": 2.0,
            }
        ],
        "beta_max": 4.0,
        "beta_step": 0.05,
    }
    f = tmp_path / "episodes.json"
    f.write_text(json.dumps(body))
    out = subprocess.run(
        [sys.executable, "-m", "service.cli.main", "calibrate", str(f), "--plot", str(tmp_path / "c.png")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    resp = json.loads(out.stdout)
    assert resp["satisfied_share"] == 1.0 and resp["episodes"] == 1
    assert len(resp["curve"]["beta"]) == len(resp["curve"]["mean_risk"]) == 81
    assert (tmp_path / "c.png").stat().st_size > 1000
    body["episodes"][0]["collision_t_s"] = 9.0
    f.write_text(json.dumps(body))
    out = subprocess.run(
        [sys.executable, "-m", "service.cli.main", "calibrate", str(f)], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 2 and "episodes[0].collision_t_s" in out.stderr
