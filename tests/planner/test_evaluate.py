"""The Monte Carlo: statistics, the choice of w_risk, resuming, Ray, and the CLI's refusals."""

from __future__ import annotations

import csv
import dataclasses
import math
from pathlib import Path

import pytest
from scipy import stats

from service.cli.main import main as pora
from sim_client.evaluation import mean_ci, wilson
from sim_client.planner.evaluate import EvalPlan, best_w_risk, evaluate, read_rows, task_key, write_table
from sim_client.planner.loop import PlannerConfig
from tests.rl.rl_helpers import Server

TIMING = ("decision_ms_p50", "decision_ms_p99", "decision_overruns")


def test_intervals_match_textbook_values() -> None:
    lo, hi = wilson(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)  # the rule-of-three's Wilson cousin
    lo, hi = wilson(5, 10)
    assert (lo, hi) == (pytest.approx(0.2366, abs=1e-4), pytest.approx(0.7634, abs=1e-4))
    m, half = mean_ci([1.0, 2.0, 3.0, 4.0])
    assert m == 2.5 and half == pytest.approx(stats.t.ppf(0.975, 3) * stats.sem([1, 2, 3, 4]))


def _row(metric: str, w: float, seed: int, collisions: int, conflicts: int, completion: float) -> dict:
    return {
        "metric": metric,
        "w_risk": w,
        "seed": seed,
        "collisions": collisions,
        "conflicts": conflicts,
        "route_completion": completion,
    }


def test_best_w_risk_is_the_safest_weight_that_still_drives() -> None:
    rows = [_row("sumo", 1.0, s, 0, 0, 0.8) for s in (0, 1)]
    rows += [_row("pora", 0.3, s, 1, 2, 0.9) for s in (0, 1)]  # fast and harmful
    rows += [_row("pora", 1.0, s, 0, 1, 0.7) for s in (0, 1)]  # the answer
    rows += [_row("pora", 3.0, s, 0, 0, 0.2) for s in (0, 1)]  # harmless because it barely moves
    rows += [_row("pora", 3.0, 5, 0, 0, 0.9)]  # a test seed: not looked at
    assert best_w_risk(rows, "pora", {0, 1}) == 1.0
    assert best_w_risk(rows, "ttc1", {0, 1}) is None


def _plan(road: Path, server: Server) -> EvalPlan:
    base = PlannerConfig(
        road,
        level="low",
        grpc_target=f"127.0.0.1:{server.grpc_port}",
        warmup_s=5.0,
        max_episode_s=3.0,
        timing="lockstep",
    )
    return EvalPlan(base, (road,), ("low",), (0, 1), ("ttc2",), (0.5, 2.0))


def _strip(rows: list[dict]) -> list[dict]:
    # nan (no collision's speeds) is not equal to itself: compared as None
    def same(v: object) -> object:
        return None if isinstance(v, float) and math.isnan(v) else v

    return [{k: same(v) for k, v in r.items() if k not in TIMING} for r in rows]


def test_evaluate_resumes_and_ray_writes_the_same_rows(road: Path, server: Server, tmp_path: Path) -> None:
    plan = _plan(road, server)
    assert len(plan.tasks()) == 2 * (2 + 1)  # seeds x (w_risks + SUMO's driver)
    local = evaluate(plan, tmp_path / "local")
    assert [(r["metric"], r["seed"], r["w_risk"]) for r in local] == [
        (t.driver, t.seed, t.weights.w_risk) for t in plan.tasks()
    ]
    assert all(r["collisions"] == 0 and r["time_s"] == pytest.approx(3.0) for r in local)
    # Resume: drop two rows, and only those two run again.
    path = tmp_path / "local" / "episodes.csv"
    with path.open() as f:
        lines = f.readlines()
    path.write_text("".join(lines[:-2]))
    seen: list[tuple[int, int]] = []
    again = evaluate(plan, tmp_path / "local", progress=lambda n, total: seen.append((n, total)))
    assert seen[0] == (4, 6) and seen[-1] == (6, 6) and len(seen) == 3
    assert _strip(again) == _strip(local)
    assert _strip(read_rows(path)) == _strip(local)
    # Rows outside the plan (the other phase's) survive the rewrite, after the plan's own.
    other = {**local[0], "seed": 99}
    with path.open("a", newline="") as f:
        csv.DictWriter(f, fieldnames=list(other)).writerow(other)
    assert _strip(evaluate(plan, tmp_path / "local")) == _strip(local)
    assert _strip(read_rows(path)) == _strip([*local, other])
    # A file written before a column existed is rewritten with it before anything is appended.
    with path.open(newline="") as f:
        old = [{k: v for k, v in r.items() if k != "collision_side"} for r in csv.DictReader(f)]
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(old[0]))
        writer.writeheader()
        writer.writerows(old[:-2])  # two of the plan's rows to run again
    assert _strip(evaluate(plan, tmp_path / "local")) == _strip(local)
    with path.open(newline="") as f:
        assert next(csv.reader(f)) == list(local[0])
    # Ray: the same rows (lockstep timing: an episode depends on its seed only).
    on_ray = evaluate(plan, tmp_path / "ray", executor="ray", workers=2)
    assert _strip(on_ray) == _strip(local)
    table, chosen = write_table(local, tmp_path / "results.md", {0}, "t")
    text = table.read_text()
    assert set(chosen) == {"ttc2"} and "## mixed (test seeds)" in text and "| sumo |" in text
    assert "No driver collided on the test seeds." in text  # the who-hit-whom section, empty


def test_stress_families_multiply_the_tasks_and_key_the_rows(road: Path, server: Server, tmp_path: Path) -> None:
    plan = dataclasses.replace(_plan(road, server), w_risks=(1.0,), families=("none", "braking"), severity=1.0)
    tasks = plan.tasks()
    assert len(tasks) == 2 * 2 * (1 + 1)  # seeds x families x (w_risk + SUMO's driver)
    assert len({task_key(t) for t in tasks}) == len(tasks)
    assert {t.family for t in tasks} == {"none", "braking"}
    assert all((t.stress is None) == (t.family == "none") for t in tasks)
    braking = [t for t in tasks if t.stress is not None]
    assert all(t.stress is not None and t.stress.severity == 1.0 for t in braking)
    one = dataclasses.replace(plan, seeds=(0,), metrics=(), families=("braking",))
    rows = evaluate(one, tmp_path / "stressed")
    assert [r["family"] for r in rows] == ["braking"]
    text = write_table(rows, tmp_path / "results.md", set(), "t")[0].read_text()
    assert "## stress family braking (test seeds, mixed)" in text
    # Without calibration seeds a metric run at one weight is still tabled, at that weight.
    fake = [{**rows[0], "metric": "ttc2", "w_risk": 2.0}, *rows]
    path, chosen = write_table(fake, tmp_path / "one-weight.md", set(), "t")
    assert chosen == {"ttc2": 2.0} and "| ttc2 | 2 | 1 |" in path.read_text()


def test_the_test_seeds_run_each_metric_at_its_chosen_weight_only(road: Path, server: Server, tmp_path: Path) -> None:
    plan = dataclasses.replace(_plan(road, server), calibration_seeds=(0,), chosen={"ttc2": 2.0})
    assert [(t.seed, t.driver, t.weights.w_risk) for t in plan.tasks()] == [
        (0, "ttc2", 0.5), (0, "ttc2", 2.0), (0, "sumo", 1.0), (1, "ttc2", 2.0), (1, "sumo", 1.0)
    ]  # fmt: skip
    out = tmp_path / "two-phase"
    args = [
        "plan", "evaluate", "--scenarios", str(road.parent), "--scenario-names", road.name, "--levels", "low",
        "--server", f"127.0.0.1:{server.grpc_port}", "--warmup-s", "5", "--max-episode-s", "3", "--timing",
        "lockstep", "--metrics", "ttc2", "--sweep", "0.5,2", "--episodes", "2", "--calibration-seeds", "1",
        "--out", str(out),
    ]  # fmt: skip
    assert pora(args) == 0
    rows = read_rows(out / "episodes.csv")
    chosen = best_w_risk(rows, "ttc2", {0})
    test = [(r["metric"], float(r["w_risk"])) for r in rows if r["seed"] == 1]
    assert sorted(test) == sorted([("ttc2", chosen), ("sumo", 1.0)])
    assert "## the w_risk sweep (calibration seeds, mixed)" in (out / "results.md").read_text()


def test_resuming_with_other_settings_is_refused_naming_them(
    road: Path, server: Server, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = [
        "plan", "evaluate", "--scenarios", str(road.parent), "--scenario-names", road.name, "--levels", "low",
        "--server", f"127.0.0.1:{server.grpc_port}", "--warmup-s", "5", "--max-episode-s", "2", "--timing",
        "lockstep", "--metrics", "ttc2", "--episodes", "1", "--no-sumo", "--out", str(tmp_path / "run"),
    ]  # fmt: skip
    assert pora(args) == 0
    rows = read_rows(tmp_path / "run" / "episodes.csv")
    assert pora([*args, "--predictor", "kinematic"]) == 2  # another experiment in the same folder
    err = capsys.readouterr().err
    assert "--out" in err and "predictor None then, 'kinematic' now" in err
    assert pora([*args, "--beta", "0.5"]) == 2  # --beta reaches the episodes' shared settings
    assert "pora_beta None then, 0.5 now" in capsys.readouterr().err
    assert _strip(read_rows(tmp_path / "run" / "episodes.csv")) == _strip(rows)  # nothing run, nothing lost
    assert pora(args) == 0  # the same settings resume


def test_bad_input_exits_2_naming_the_field(road: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cat = str(road.parent)
    assert pora(["plan", "run", "--scenarios", cat, "--scenario", "nowhere", "--metric", "pora"]) == 2
    assert "--scenario" in capsys.readouterr().err
    assert (
        pora(["plan", "run", "--scenarios", cat, "--scenario", road.name, "--metric", "pora", "--decision-hz", "3"])
        == 2
    )
    assert "--decision-hz" in capsys.readouterr().err
    args = ["plan", "evaluate", "--scenarios", cat, "--out", "/tmp/x", "--levels", "low"]
    assert pora([*args, "--metrics", "pora,speed"]) == 2
    assert "--metrics" in capsys.readouterr().err
    assert pora([*args, "--episodes", "2", "--calibration-seeds", "2"]) == 2
    assert "--calibration-seeds" in capsys.readouterr().err
    assert pora([*args, "--levels", "free"]) == 2
    assert "--levels" in capsys.readouterr().err
    assert pora([*args, "--stress", "none,brakes"]) == 2
    assert "--stress" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        pora(["plan", "run", "--scenarios", cat, "--scenario", road.name, "--metric", "risk"])
    assert exc.value.code == 2
