"""Monte Carlo evaluation: tables and plots, a server restart mid-run, Ray against local processes."""

from __future__ import annotations

import csv
import threading
import time
from dataclasses import asdict
from pathlib import Path

import pytest
from rl_helpers import make_server

from service.cli.main import main
from sim_client.rl import EpisodeTask, evaluate_episodes


def _tasks(server_url: str, scenario: Path, n: int, controller: str = "sumo") -> list[EpisodeTask]:
    return [
        EpisodeTask(
            controller=controller,
            policy=controller,
            scenario_dir=str(scenario),
            level="free",
            seed=100 + i,
            server_url=server_url,
            observation="state",
            warmup_s=20.0,
            max_episode_s=8.0,
        )
        for i in range(n)
    ]


def test_two_episode_evaluation_writes_the_table_and_the_plots(server, catalogue, tmp_path) -> None:
    out = tmp_path / "eval"
    code = main(
        [
            "rl",
            "evaluate",
            "--controllers",
            "sumo=sumo",
            "cruise=cruise",
            "--scenarios",
            str(catalogue["gen-highway-3lane"]),
            str(catalogue["gen-signalised-4way"]),
            "--episodes",
            "1",
            "--server",
            server.url,
            "--observation",
            "state",
            "--out",
            str(out),
            "--warmup-s",
            "20",
            "--max-episode-s",
            "6",
        ]
    )
    assert code == 0
    md = (out / "results.md").read_text()
    assert "## mixed" in md and "## urban" in md and "## highway" in md and "| sumo |" in md and "| cruise |" in md
    rows = list(csv.DictReader((out / "episodes.csv").open()))
    assert len(rows) == 4 and {r["kind"] for r in rows} == {"urban", "highway"}
    summary = list(csv.DictReader((out / "summary.csv").open()))
    assert {"conflicts_mean", "return_min", "collisions_per_100", "collisions_lo"} <= set(summary[0])
    # Route completion and mean speed beside the conflicts: a stopped controller shows as one.
    assert "route completion | mean speed (m/s)" in md
    for r in rows:
        assert 0.0 <= float(r["route_completion"]) <= 1.0 and float(r["mean_speed_mps"]) >= 0.0
        driven = float(r["route_completion"]) * float(r["route_m"])
        # The odometer covers the route driven (less the last 0.1 s step, in which SUMO removes its driver at the end).
        assert float(r["mean_speed_mps"]) * float(r["time_s"]) >= driven - 5.0
    assert all(float(r["mean_speed_mps"]) > 1.0 for r in rows if r["controller"] == "sumo")
    # learning curves from a run folder's curves.csv
    run = tmp_path / "run"
    run.mkdir()
    (run / "curves.csv").write_text(
        "timesteps,episodes,mean_return,min_return,mean_conflicts,collisions,route_completion,mean_speed_mps,arrived\n"
        "256,3,-10,-12,0.5,1,0.2,3.0,0.0\n512,4,-8,-9,0.25,0,0.5,6.0,0.25\n"
    )
    png = tmp_path / "curves.png"
    assert main(["rl", "curves", str(run), "--out", str(png)]) == 0
    assert png.stat().st_size > 5000


def test_evaluation_under_stress_families_adds_their_table(server, catalogue, tmp_path) -> None:
    out = tmp_path / "stressed"
    args = ["rl", "evaluate", "--controllers", "sumo=sumo", "--scenarios", str(catalogue["gen-highway-3lane"])]
    args += ["--episodes", "1", "--server", server.url, "--observation", "state", "--out", str(out)]
    args += ["--warmup-s", "20", "--max-episode-s", "4", "--stress", "none,braking", "--severity", "0.5", "1"]
    assert main([*args, "--frequency", "0.5"]) == 0
    rows = list(csv.DictReader((out / "episodes.csv").open()))
    assert sorted((r["family"], float(r["severity"])) for r in rows) == [
        ("braking", 0.5),
        ("braking", 1.0),
        ("none", 0.0),
    ]
    md = (out / "results.md").read_text()
    assert "## stress families" in md and "| sumo | braking | 0.5 | 1 |" in md and "| sumo | braking | 1 | 1 |" in md
    assert main([*args[:-5], "--stress", "brakes"]) == 2


def test_a_server_restart_mid_evaluation_loses_no_episode(catalogue) -> None:
    srv = make_server().start()
    tasks = _tasks(srv.url, catalogue["gen-highway-3lane"], 3)
    baseline = evaluate_episodes(tasks)

    def bounce() -> None:
        time.sleep(3.0)
        srv.kill()
        time.sleep(1.5)
        srv.start()

    t = threading.Thread(target=bounce)
    t.start()
    try:
        again = evaluate_episodes(tasks)
    finally:
        t.join()
        srv.kill()
    assert len(again) == len(tasks)
    assert [asdict(r) for r in again] == [asdict(r) for r in baseline]


@pytest.mark.timeout(600)
def test_ray_gives_the_same_numbers_as_local_processes(server, catalogue) -> None:
    tasks = _tasks(server.url, catalogue["gen-signalised-4way"], 2) + _tasks(
        server.url, catalogue["gen-highway-3lane"], 2, controller="cruise"
    )
    local = evaluate_episodes(tasks, executor="local", workers=2)
    ray_out = evaluate_episodes(tasks, executor="ray", workers=2)
    assert [asdict(r) for r in ray_out] == [asdict(r) for r in local]


def test_sim_evaluate_scores_a_scenario_set_with_sumos_driver(server, catalogue, tmp_path) -> None:
    out = tmp_path / "sim-eval"
    code = main(
        [
            "sim",
            "evaluate",
            "--scenarios",
            str(catalogue["gen-signalised-4way"]),
            "--levels",
            "low,free",
            "--episodes",
            "1",
            "--server",
            server.url,
            "--out",
            str(out),
            "--warmup-s",
            "20",
            "--max-episode-s",
            "6",
        ]
    )
    assert code == 0
    rows = list(csv.DictReader((out / "episodes.csv").open()))
    assert [r["level"] for r in rows] == ["low", "free"] and {r["controller"] for r in rows} == {"sumo"}
