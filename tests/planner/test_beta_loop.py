"""The closed-loop beta calibration: the golden-section search, the argmin's interval, and
`pora study beta-loop` end to end (real SUMO, a real `pora serve` on loopback)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from service.cli.main import main as pora
from sim_client.study.beta_loop import BetaLoopConfig, argmin_interval, episode_costs, search
from tests.rl.rl_helpers import Server


def test_search_finds_the_minimum_of_a_unimodal_cost() -> None:
    calls: list[float] = []

    def f(x: float) -> float:
        calls.append(x)
        return (x - 3.3) ** 2

    hist = search(f, 0.0, 10.0, 14)
    assert len(hist) == len(calls) == 2 + 14  # both ends, then one new point per step
    best = min(hist, key=lambda h: h[1])[0]
    # After n golden-section steps the bracket is 10 * 0.618^(n - 1) wide.
    assert abs(best - 3.3) < 10 * 0.618**13
    assert hist[0][0] == 0.0 and hist[1][0] == 10.0
    # A cost falling all the way to the end is answered with the end itself (evaluated first).
    hist = search(lambda x: -x, 0.0, 10.0, 3)
    assert min(hist, key=lambda h: h[1])[0] == 10.0


def test_argmin_interval_is_paired_over_episodes() -> None:
    keys = [("s", "low", "none", i) for i in range(20)]
    rng = np.random.default_rng(0)
    base = rng.poisson(2.0, size=20).astype(float)
    # beta 2 is better by one conflict on every episode: every resample picks it.
    costs = {
        0.0: dict(zip(keys, base + 1, strict=True)),
        2.0: dict(zip(keys, base, strict=True)),
        5.0: dict(zip(keys, base + 2, strict=True)),
    }
    best, (lo, hi) = argmin_interval(costs, 200, 0)
    assert best == 2.0 and lo == hi == 2.0
    # Equal costs but one episode: ties to the smaller beta, and the interval sees the noise.
    noisy = {0.0: dict(zip(keys, base, strict=True)), 2.0: dict(zip(keys, base[::-1], strict=True))}
    best, (lo, hi) = argmin_interval(noisy, 200, 0)
    assert best == 0.0 and (lo, hi) == (0.0, 2.0)
    rows = [{"scenario": "s", "level": "low", "family": "none", "seed": 1, "collisions": 1, "conflicts": 2}]
    assert episode_costs(rows, 5.0) == {("s", "low", "none", 1): 7.0}
    with pytest.raises(ValueError, match="--evaluations"):
        BetaLoopConfig(evaluations=1)
    with pytest.raises(ValueError, match="--beta-range"):
        BetaLoopConfig(lo=3.0, hi=1.0)


def test_beta_loop_runs_the_planner_per_beta_and_resumes(road: Path, server: Server, tmp_path: Path) -> None:
    out = tmp_path / "loop"
    args = [
        "study", "beta-loop", "--scenarios", str(road.parent), "--scenario-names", road.name, "--levels", "low",
        "--server", f"127.0.0.1:{server.grpc_port}", "--warmup-s", "5", "--max-episode-s", "3",
        "--calibration-seeds", "1", "--test-seeds", "1", "--evaluations", "2", "--candidates", "labelled=0",
        "--bootstrap", "50", "--out", str(out), "--quiet",
    ]  # fmt: skip
    assert pora(args) == 0
    res = json.loads((out / "beta_loop.json").read_text())
    betas = [e["beta"] for e in res["evaluations"]]
    assert betas == sorted(betas) and len(betas) == 4 and betas[0] == 0.0 and betas[-1] == 10.0
    assert all(e["episodes"] == 1 for e in res["evaluations"])
    assert res["chosen"]["beta"] in betas and res["chosen"]["ci95"][0] <= res["chosen"]["beta"]
    assert set(res["test"]) == {"labelled", "closed_loop"} and res["test"]["labelled"]["beta"] == 0.0
    assert (out / "beta_loop.png").stat().st_size > 0
    assert {p.name for p in (out / "calibration").iterdir()} == {f"beta-{b:.4f}" for b in betas}
    # A rerun finds every episode done and writes the same figures.
    assert pora(args) == 0
    again = json.loads((out / "beta_loop.json").read_text())
    assert again["evaluations"] == res["evaluations"] and again["test"] == res["test"]
    assert pora([*args[:-3], "--candidates", "labelled", "--out", str(out)]) == 2
