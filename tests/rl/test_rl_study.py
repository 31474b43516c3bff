"""`pora rl study` end to end on real SUMO and a real `pora serve`: a tiny study (2 metrics x 1
seed x 128 steps, one episode per cell) trains, evaluates and writes every table; killed in its
evaluation and rerun, it keeps what was finished, skips the trainings and gives the same tables.
Zero-shot runs only on holdout cities, and training refuses them."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest
from rl_helpers import ROOT, Server

from service.cli.main import main
from sim_client.env import EPISODE_ENDS, episode_end
from sim_client.rl import TrainConfig, train
from sim_client.rl_study import (
    StudyConfig,
    is_holdout,
    load_records,
    plan_episodes,
    plan_trainings,
    prepare_catalogues,
    run_study,
    task_key,
)
from sim_client.scenarios import build_holdout_catalogue, default_data_dir

CITIES = {"sumo-i210-pasadena", "osm-west-oakland"}


@pytest.fixture(scope="module")
def holdout_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The product's data folder with two of the holdout cities (the study imports them itself)."""
    src = default_data_dir() / "holdout"
    data = tmp_path_factory.mktemp("holdout-data")
    (data / "holdout" / "sumo").mkdir(parents=True)
    (data / "holdout" / "osm").mkdir()
    (data / "holdout" / "sumo" / "i210-pasadena").symlink_to(src / "sumo" / "i210-pasadena")
    (data / "holdout" / "osm" / "west-oakland.osm").symlink_to(src / "osm" / "west-oakland.osm")
    return data


def tiny(out: Path, server: Server, catalogue: dict[str, Path], holdout_data: Path) -> StudyConfig:
    return StudyConfig(
        out=out,
        server_url=server.url,
        catalogue=catalogue["gen-signalised-4way"].parent,
        holdout_data=holdout_data,
        scenarios=("gen-signalised-4way",),
        metrics=("ttc2", "ttc1"),
        seeds=1,
        timesteps=128,
        observation="state",
        n_steps=64,
        checkpoint_every=64,
        levels=("free",),
        episodes=1,
        zero_shot_episodes=1,
        stress=("braking",),
        severities=(0.9,),
        stress_episodes=1,
        penetration=(0.0, 0.5),
        penetration_radius_m=None,
        penetration_episodes=1,
        warmup_s=20.0,
        max_episode_s=10.0,
        catalogue_duration_s=300.0,
    )


def test_tiny_study_end_to_end_then_killed_and_resumed(
    server: Server, catalogue: dict[str, Path], holdout_data: Path, tmp_path: Path
) -> None:
    cfg = tiny(tmp_path / "study", server, catalogue, holdout_data)
    first = run_study(cfg, progress=False, log=lambda _m: None)
    assert first.trained == ["ttc2-seed0", "ttc1-seed0"] and first.episodes_kept == 0
    # check 3 + main 3 + zero-shot 3 x 2 cities + stress 3 and its plain traffic 3 + penetration 2 x 2
    assert first.episodes_run == 3 + 3 + 6 + 3 + 3 + 4
    out = cfg.out
    text = (out / "results.md").read_text()
    for heading in (
        "Reading it honestly",
        "Main table: mixed",
        "Main table: urban",
        "Each seed",
        "Counting the seeds",
        "Cross-city zero-shot",
        "Stress families",
        "Stress against the plain traffic",
        "AV penetration",
        "Learning curves",
    ):
        assert heading in text
    assert "Incomplete" not in text
    assert (out / "learning_curves.png").stat().st_size > 1000 and (out / "seeds.png").stat().st_size > 1000
    doc = json.loads((out / "results.json").read_text())
    assert doc["missing_episodes"] == 0
    for name in (
        "check",
        "main",
        "main_counting_seeds",
        "zero_shot",
        "stress",
        "stress_excess",
        "penetration",
    ):
        assert (out / f"{name}.csv").exists() and doc["tables"][name]

    # Zero-shot ran on the holdout cities only, split by city; nothing else touched them.
    rows = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    # Every episode says why it ended, consistently with its flags; a policy's actions are summarised,
    # SUMO's driver has none; the check table says whether each controller reacts.
    for r in rows:
        rec = r["record"]
        assert rec["end"] in EPISODE_ENDS
        assert rec["arrived"] == (rec["end"] == "arrived")
        assert rec["collision"] == (rec["end"] in ("collision", "off_road"))
        policy = rec["controller"] != "sumo"
        assert (rec["throttle_std"] is not None) == policy and (rec["offset_std"] is not None) == policy
        if policy:
            assert -1.0 <= rec["throttle_mean"] <= 1.0 and rec["throttle_std"] >= 0.0
    assert "reacts?" in text and "How the main table's episodes ended" in text
    for row in doc["tables"]["main"]:
        assert sum(row[f"end_{e}"] for e in EPISODE_ENDS) == pytest.approx(1.0)
    zero_shot = [r["record"] for r in rows if r["section"] == "zero_shot"]
    assert {r["scenario"] for r in zero_shot} == CITIES
    assert all(is_holdout(out / "holdout" / r["scenario"]) for r in zero_shot)
    assert all(r["record"]["scenario"] == "gen-signalised-4way" for r in rows if r["section"] != "zero_shot")
    assert {r["scenario"] for r in doc["tables"]["zero_shot"]} == CITIES | {"all cities"}
    # Penetration 0 % is the single-AV episode of the same seed; 50 % drove cars.
    pen = {
        (r["record"]["controller"], r["record"]["penetration"]): r["record"]
        for r in rows
        if r["section"] == "penetration"
    }
    main_ep = {r["record"]["controller"]: r["record"] for r in rows if r["section"] == "main"}
    for c in ("ttc2/seed0", "ttc1/seed0"):
        assert pen[(c, 0.0)]["episode_return"] == main_ep[c]["episode_return"]
        assert pen[(c, 0.0)]["controlled"] == 0 and pen[(c, 0.5)]["controlled"] > 0

    # A later sitting killed in its evaluation: the last 5 episodes lost, a torn line left behind.
    lines = (out / "episodes.jsonl").read_text().splitlines(keepends=True)
    (out / "episodes.jsonl").write_text("".join(lines[:-5]) + lines[-5][: len(lines[-5]) // 2])
    (out / "results.md").unlink()
    models = {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*/model.zip")}
    cmd = [
        sys.executable, "-m", "service.cli.main", "rl", "study", str(out), "--server", server.url,
        "--catalogue", str(cfg.catalogue), "--holdout", str(out / "holdout"), "--scenarios", "gen-signalised-4way",
        "--metrics", "ttc2,ttc1", "--seeds", "1", "--timesteps", "128", "--observation", "state",
        "--n-steps", "64", "--checkpoint-every", "64", "--levels", "free", "--episodes", "1",
        "--zero-shot-episodes", "1", "--stress", "braking", "--severity", "0.9", "--stress-episodes", "1",
        "--penetration", "0,50%", "--all-cars", "--penetration-episodes", "1", "--warmup-s", "20",
        "--max-episode-s", "10", "--quiet",
    ]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 240
    while len(load_records(out / "episodes.jsonl")) < len(lines) - 4 and time.monotonic() < deadline:
        assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
        time.sleep(0.2)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    assert not (out / "results.md").exists()
    kept = len(load_records(out / "episodes.jsonl"))
    assert len(lines) - 4 <= kept < len(lines)
    partial = run_study(cfg, progress=False, tables_only=True, log=lambda _m: None)
    assert partial.episodes_run == 0 and partial.trained == []
    assert f"Incomplete: {len(lines) - kept} planned episodes" in (out / "results.md").read_text()

    again = run_study(cfg, progress=False, log=lambda _m: None)
    assert again.trained == [] and again.skipped == ["ttc2-seed0", "ttc1-seed0"]
    assert again.episodes_kept == kept and again.episodes_run == len(lines) - kept
    assert {p: p.stat().st_mtime_ns for p in models} == models  # nothing retrained
    assert (out / "results.md").read_text() == text  # the same tables
    # Killed between saving a final model and writing its done.json: the model is kept, not retrained.
    (out / "runs" / "ttc1-seed0" / "done.json").unlink()
    done = run_study(cfg, progress=False, log=lambda _m: None)
    assert done.trained == [] and done.episodes_run == 0 and (out / "results.md").read_text() == text
    assert {p: p.stat().st_mtime_ns for p in models} == models
    assert (out / "runs" / "ttc1-seed0" / "done.json").exists()


def test_training_refuses_holdout_scenarios(catalogue: dict[str, Path], holdout_data: Path, tmp_path: Path) -> None:
    hold = tmp_path / "holdout"
    build_holdout_catalogue(hold, seed=0, data_dir=holdout_data, duration_s=300.0)
    city = hold / "osm-west-oakland"
    study = StudyConfig(out=tmp_path / "s", catalogue=hold, holdout=hold, scenarios=("osm-west-oakland",))
    with pytest.raises(ValueError, match=r"holdout scenarios \(evaluation only\): refusing to train"):
        prepare_catalogues(study)
    with pytest.raises(ValueError, match="refusing to train on holdout"):
        train(TrainConfig(metric="ttc2", scenarios=[city], out_dir=tmp_path / "run", observation="state"))
    assert not (tmp_path / "run").exists()
    # Nor does zero-shot take training scenarios for holdout cities.
    train_root = catalogue["gen-signalised-4way"].parent
    mixed = StudyConfig(
        out=tmp_path / "m", catalogue=train_root, holdout=train_root, scenarios=("gen-signalised-4way",)
    )
    with pytest.raises(ValueError, match="are not holdout scenarios"):
        prepare_catalogues(mixed)


def test_study_errors_name_the_bad_option(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    for argv, option in (
        (["--penetration", "0,1.5"], "--penetration"),
        (["--metrics", "pora,speed"], "--metrics"),
        (["--stress", "hail"], "--stress"),
        (["--seeds", "0"], "--seeds"),
    ):
        with pytest.raises(SystemExit) as exc:
            main(["rl", "study", str(tmp_path / "s"), *argv])
        assert exc.value.code == 2
        assert option in capsys.readouterr().err
    assert main(["rl", "study", str(tmp_path / "s"), "--levels", "free,rush"]) == 2
    assert "--levels" in capsys.readouterr().err
    assert main(["rl", "study", str(tmp_path / "s"), "--holdout", str(tmp_path / "none")]) == 2
    assert "--holdout" in capsys.readouterr().err


def test_evaluate_only_runs_the_finished_controllers_of_the_chosen_tables(
    server: Server, catalogue: dict[str, Path], holdout_data: Path, tmp_path: Path
) -> None:
    """Beside a sitting still training: nothing is trained, only SUMO's driver (the one finished
    controller) plays, and only the tables asked for; the full run later keeps those episodes."""
    cfg = tiny(tmp_path / "study", server, catalogue, holdout_data)
    cfg = StudyConfig(**{**cfg.__dict__, "metrics": ("ttc2",), "sections": ("check", "main")})
    early = run_study(cfg, progress=False, log=lambda _m: None, train_missing=False)
    assert early.trained == [] and not (cfg.out / "runs" / "ttc2-seed0" / "model.zip").exists()
    rows = [json.loads(line) for line in (cfg.out / "episodes.jsonl").read_text().splitlines()]
    assert {(r["section"], r["record"]["controller"]) for r in rows} == {("check", "sumo"), ("main", "sumo")}
    assert "Incomplete" in (cfg.out / "results.md").read_text()
    full = run_study(cfg, progress=False, log=lambda _m: None)
    assert full.trained == ["ttc2-seed0"] and full.episodes_kept == 2 and full.episodes_run == 2
    with pytest.raises(ValueError, match="--sections: mian"):
        run_study(StudyConfig(**{**cfg.__dict__, "sections": ("mian",)}), progress=False, log=lambda _m: None)


def test_an_episode_has_one_ending_and_an_open_loop_policy_is_named() -> None:
    from sim_client.rl_study_tables import reacts

    assert episode_end(arrived=True, collided=False, off_road=False, removed=False) == "arrived"
    assert episode_end(arrived=False, collided=True, off_road=True, removed=False) == "collision"
    assert episode_end(arrived=False, collided=False, off_road=True, removed=False) == "off_road"
    assert episode_end(arrived=False, collided=False, off_road=False, removed=True) == "removed"
    assert episode_end(arrived=False, collided=False, off_road=False, removed=False) == "time_limit"
    assert reacts({"throttle_std": 0.01, "offset_std": 0.02}) is False
    assert reacts({"throttle_std": 0.01, "offset_std": 0.3}) is True
    assert reacts({"throttle_std": math.nan, "offset_std": math.nan}) is None


def test_every_training_of_a_study_gets_its_settings(tmp_path: Path) -> None:
    """The settings a study holds the same for every metric reach every TrainConfig (and the gammas theirs)."""
    cfg = StudyConfig(
        out=tmp_path / "s",
        metrics=("pora", "ttc2"),
        seeds=2,
        speed_cap=1.0,
        scenario_choice="steps",
        ent_coef=0.01,
        max_accel_mps2=4.0,
        max_decel_mps2=3.5,
    )
    plans = plan_trainings(cfg, [tmp_path / "a", tmp_path / "b"], {"pora": 0.3, "ttc2": 3.8})
    assert [(p.metric, p.seed) for p in plans] == [("pora", 0), ("pora", 1), ("ttc2", 0), ("ttc2", 1)]
    assert {(p.ent_coef, p.scenario_choice, p.weights.speed_cap) for p in plans} == {(0.01, "steps", 1.0)}
    assert {(c.max_accel_mps2, c.max_decel_mps2) for p in plans for c in p.env_configs()} == {(4.0, 3.5)}
    assert [p.weights.gamma for p in plans] == [0.3, 0.3, 3.8, 3.8]
    assert plans[3].out_dir == tmp_path / "s" / "runs" / "ttc2-seed1"


def test_cycled_routes_give_episode_i_route_i_and_drawn_ones_keep_their_keys(tmp_path: Path) -> None:
    """--routes cycled: in every table, episode i of a scenario asks for route i (the environment
    takes it modulo the scenario's routes); drawn routes leave the task's route out of its key, so the
    episodes recorded before the field existed are found again."""
    dirs = [tmp_path / "urban", tmp_path / "highway"]
    cfg = StudyConfig(out=tmp_path / "s", metrics=("pora",), seeds=1, episodes=12, levels=("low",))
    cycled = plan_episodes(replace(cfg, routes="cycled"), dirs, [tmp_path / "city"])
    drawn = plan_episodes(cfg, dirs, [tmp_path / "city"])
    assert [t.route for _, t in drawn] == [None] * len(drawn)
    main_urban = [t for sec, t in cycled if sec == "main" and t.scenario_dir == str(dirs[0])]
    assert [(t.controller, t.seed - cfg.eval_seed, t.route) for t in main_urban] == [
        (c, i, i) for c in ("pora/seed0", "sumo") for i in range(12)
    ]
    assert all(t.route == t.seed - cfg.eval_seed for _, t in cycled)
    key = json.loads(task_key(*drawn[0], 0))
    assert "route" not in key["task"] and "seed" in key["task"]
    assert json.loads(task_key(*cycled[0], 0))["task"]["route"] == 0
