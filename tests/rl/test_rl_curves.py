"""The learning curves' trailing mean against a loop over the rollouts, and the picture it goes into."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from sim_client.evaluation import learning_curves_png, trailing_mean


def _loop(t: list[float], v: list[float], w: list[float], window: float) -> list[float]:
    out = []
    for ti in t:
        pick = [(vj, wj) for tj, vj, wj in zip(t, v, w, strict=True) if ti - window < tj <= ti]
        tot = sum(wj for _, wj in pick)
        out.append(sum(vj * wj for vj, wj in pick) / tot if tot > 0 else float("nan"))
    return out


def test_trailing_mean_is_the_episode_weighted_mean_over_the_window() -> None:
    rng = np.random.default_rng(0)
    t = np.cumsum(rng.integers(100, 400, 60)).astype(float).tolist()
    v = rng.normal(size=60).tolist()
    w = rng.integers(0, 5, 60).astype(float).tolist()  # a rollout may end no episode
    for window in (1.0, 500.0, 2500.0, 1e9):
        assert np.allclose(trailing_mean(t, v, w, window), _loop(t, v, w, window), equal_nan=True, rtol=1e-12)


def test_the_curves_picture_is_written_from_curves_csv(tmp_path: Path) -> None:
    fields = ["timesteps", "episodes", "mean_return", "min_return", "mean_conflicts", "route_completion"]
    fields += ["mean_speed_mps"]
    runs = {}
    for name in ("pora-seed0", "pora-seed1", "ttc1-seed0"):
        path = tmp_path / name / "curves.csv"
        path.parent.mkdir()
        with path.open("w", newline="") as f:
            out = csv.DictWriter(f, fieldnames=fields)
            out.writeheader()
            for k in range(1, 40):
                out.writerow({"timesteps": 256 * k, "episodes": k % 3, **{x: k * 0.1 for x in fields[2:]}})
        runs[name] = path
    png = learning_curves_png(runs, tmp_path / "curves.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
