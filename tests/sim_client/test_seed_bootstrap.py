"""The crossed bootstrap over seeds and tasks against a slow replay of its own draws, and what it
must show: the seeds' spread, the pairing on tasks, the tasks every seed drove."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from sim_client.rl import EpisodeRecord
from sim_client.rl_study_tables import counting_seeds, stress_excess
from sim_client.seed_bootstrap import _draws, crossed_bootstrap


def _replay(values: dict[str, np.ndarray], n_boot: int, seed: int) -> dict[str, np.ndarray]:
    """theta_b per metric, one replicate at a time by plain indexing."""
    tasks, seeds = _draws(values, n_boot, seed)
    out = {m: np.empty(n_boot) for m in values}
    for b in range(n_boot):
        for m, v in values.items():
            out[m][b] = np.mean([v[s, t] for s in seeds[m][b] for t in tasks[b]])
    return out


def test_matches_a_replay_of_its_draws() -> None:
    rng = np.random.default_rng(3)
    values = {"pora": rng.poisson(1.5, (3, 17)).astype(float), "ttc1": rng.poisson(2.0, (2, 17)).astype(float)}
    one, pairs = crossed_bootstrap(values, n_boot=300, seed=5)
    ref = _replay(values, 300, 5)
    # Sums of at most 51 small integers over counts: the two orders agree to a few ulps of the mean.
    for m in values:
        lo, hi = np.percentile(ref[m], [2.5, 97.5])
        assert one[m].lo == pytest.approx(lo, abs=1e-12) and one[m].hi == pytest.approx(hi, abs=1e-12)
        assert one[m].mean == pytest.approx(values[m].mean(), abs=1e-12)
    lo, hi = np.percentile(ref["pora"] - ref["ttc1"], [2.5, 97.5])
    d = pairs[("pora", "ttc1")]
    assert d.lo == pytest.approx(lo, abs=1e-12) and d.hi == pytest.approx(hi, abs=1e-12)
    assert pairs[("ttc1", "pora")].mean == pytest.approx(-d.mean, abs=1e-12)


def test_the_seeds_spread_is_in_the_interval() -> None:
    # Two seeds of one metric that disagree completely: every task 0 under one, 2 under the other.
    # Pooled as 60 independent episodes the mean is 1 +- 0.26; counting the seeds, both seeds
    # drawn twice (1 in 4 replicates each) put 0 and 2 inside the 95 % range.
    values = {"ttc2": np.stack([np.zeros(30), np.full(30, 2.0)])}
    one, _ = crossed_bootstrap(values, n_boot=2000, seed=0)
    # Weights of 1/30 summed over 30 tasks: exact to a few ulps.
    assert (one["ttc2"].mean, one["ttc2"].lo, one["ttc2"].hi) == pytest.approx((1.0, 0.0, 2.0), abs=1e-12)


def test_identical_seeds_give_the_task_bootstrap() -> None:
    rng = np.random.default_rng(1)
    row = rng.poisson(1.0, 25).astype(float)
    single, _ = crossed_bootstrap({"a": row[None]}, n_boot=500, seed=2)
    triple, _ = crossed_bootstrap({"a": np.stack([row, row, row])}, n_boot=500, seed=2)
    assert (single["a"].lo, single["a"].hi) == pytest.approx((triple["a"].lo, triple["a"].hi), abs=1e-12)
    assert single["a"].hi > single["a"].lo


def test_differences_are_paired_on_tasks() -> None:
    # b is a plus one on every task, whatever the task: paired, the difference is exactly -1,
    # though each metric's own interval is wide.
    rng = np.random.default_rng(4)
    a = rng.poisson(3.0, (1, 40)).astype(float)
    one, pairs = crossed_bootstrap({"a": a, "b": a + 1.0}, n_boot=500, seed=0)
    d = pairs[("a", "b")]
    assert (d.mean, d.lo, d.hi) == pytest.approx((-1.0, -1.0, -1.0), abs=1e-12)
    assert one["a"].hi - one["a"].lo > 0.5


@pytest.mark.parametrize(
    ("values", "match"),
    [
        ({"a": np.zeros((2, 5)), "b": np.zeros((2, 6))}, "same tasks"),
        ({"a": np.zeros(5)}, "seeds >= 1"),
        ({"a": np.zeros((0, 5))}, "seeds >= 1"),
        ({"a": np.zeros((2, 0))}, "no tasks"),
    ],
)
def test_refuses_shapes_it_cannot_read(values: dict[str, np.ndarray], match: str) -> None:
    with pytest.raises(ValueError, match=f"values: .*{match}|values: {match}"):
        crossed_bootstrap(values)


def _rec(controller: str, seed: int, conflicts: int, collision: bool = False) -> EpisodeRecord:
    return EpisodeRecord(
        controller=controller, scenario="gen-highway-3lane", kind="highway", level="free", seed=seed,
        episode_return=0.0, conflicts=conflicts, collision=collision, steps=10, arrived=not collision,
        route_completion=0.5, mean_speed_mps=10.0, route_m=100.0, time_s=10.0,
    )  # fmt: skip


def test_counting_seeds_uses_the_tasks_every_seed_drove() -> None:
    recs = [_rec(c, s, k) for c, k in (("pora/seed0", 1), ("pora/seed1", 3), ("ttc1/seed0", 2)) for s in (1, 2, 3)]
    recs.append(_rec("pora/seed0", 4, 50, collision=True))  # a task no other seed drove: left out
    rows, n_tasks = counting_seeds(recs, n_boot=200)
    assert n_tasks == 3
    cell = {(r["figure"], r["controller"]): r for r in rows}
    pora = cell[("conflicts", "pora")]
    assert pora["seeds"] == "2" and not pora["difference"] and cell[("conflicts", "pora - ttc1")]["difference"]
    assert (pora["mean"], pora["lo"], pora["hi"]) == pytest.approx((2.0, 1.0, 3.0), abs=1e-12)
    assert cell[("conflicts", "pora - ttc1")]["mean"] == pytest.approx(0.0, abs=1e-12)
    assert cell[("collisions_per_100", "pora")]["hi"] == 0.0
    # The same records under other seeds' names but the same tasks give the same figures.
    renamed = [replace(r, controller=r.controller.replace("seed", "s")) for r in recs]
    assert counting_seeds(renamed, n_boot=200)[0] == rows


def test_stress_excess_is_paired_on_the_plain_episode_of_the_same_seed() -> None:
    # pora/seed0 collides on task 1 whatever the traffic: the family adds nothing there. It collides
    # on task 2 only under braking: +50 per 100 over two tasks. A stressed episode without its plain
    # one (task 3) is left out.
    def rec(seed: int, family: str, collision: bool, conflicts: int = 0) -> EpisodeRecord:
        r = _rec("pora/seed0", seed, conflicts, collision)
        return replace(r, family=family, severity=0.0 if family == "none" else 0.9)

    recs = [
        rec(1, "none", True), rec(1, "braking", True, 2),
        rec(2, "none", False), rec(2, "braking", True, 4),
        rec(3, "braking", True),
    ]  # fmt: skip
    rows = stress_excess(recs, n_boot=300)
    cell = {r["figure"]: r for r in rows}
    assert set(cell) == {"collisions_per_100", "conflicts"}
    assert cell["collisions_per_100"]["tasks"] == 2 and cell["collisions_per_100"]["family"] == "braking"
    assert cell["collisions_per_100"]["excess"] == pytest.approx(50.0, abs=1e-9)
    assert (cell["collisions_per_100"]["lo"], cell["collisions_per_100"]["hi"]) == pytest.approx((0.0, 100.0), abs=1e-9)
    assert cell["conflicts"]["excess"] == pytest.approx(3.0, abs=1e-9)
