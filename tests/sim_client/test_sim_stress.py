"""Stress families on real SUMO: byte-reproducible files, SUMO-detected collisions, the corpus, the study."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from service.cli.main import main
from service.occupancy.av2_format import read_map, read_scenario, to_scene
from sim_client.scenarios import Scenario
from sim_client.stress import StressSpec
from sim_client.study.corpus import CorpusConfig, build_corpus
from sim_client.study.episodes import Episode, run_episode
from tests.rl.rl_helpers import make_server


def _files(root: Path) -> dict[str, bytes]:
    """What the stress writes (netconvert stamps its own output with the time, so not the network)."""
    keep = (".rou.xml", ".stress.json", "scenario.json")
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.name.endswith(keep)}


def test_stressed_catalogue_is_byte_reproducible(tmp_path: Path) -> None:
    def build(out: Path, seed: int) -> dict[str, bytes]:
        argv = ["sim", "scenarios", "--out", str(out), "--only", "gen-signalised-4way", "--duration", "120"]
        argv += ["--seed", str(seed), "--stress", "violation,pedestrian,cutin,braking"]
        assert main([*argv, "--severity", "0.7", "--frequency", "0.3"]) == 0
        return _files(out)

    a, b, c = build(tmp_path / "a", 2), build(tmp_path / "b", 2), build(tmp_path / "c", 3)
    assert a == b
    assert a != c
    route = a["gen-signalised-4way/free.rou.xml"].decode()
    assert 'jmIgnoreFoeProb="0.700"' in route and "__violation" in route and "<person " in route
    plan = json.loads(a["gen-signalised-4way/free.stress.json"])
    assert plan["braking"] and plan["spec"]["families"] == ["violation", "pedestrian", "cutin", "braking"]
    meta = json.loads(a["gen-signalised-4way/scenario.json"])
    assert meta["stress"]["severity"] == 0.7


@pytest.mark.parametrize(
    ("extra", "field"),
    [(["--stress", "bogus"], "--stress"), (["--stress", "braking", "--severity", "1.5"], "--severity")],
)
def test_bad_stress_input_exits_2(
    tmp_path: Path, extra: list[str], field: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["sim", "scenarios", "--out", str(tmp_path), "--only", "gen-t-junction", *extra])
    assert exc.value.code == 2
    assert field in capsys.readouterr().err


def _episode(sc: Scenario, fam: str, sev: float, freq: float, seed: int = 0) -> Episode:
    return Episode(f"t-{fam}-{sev}", sc, "free", fam, StressSpec((fam,), sev, freq, seed), seed)


def test_abrupt_braking_collides_only_when_severe(catalogue: dict[str, Scenario], tmp_path: Path) -> None:
    sc = catalogue["gen-highway-3lane"]
    mild = run_episode(_episode(sc, "braking", 0.0, 0.3), tmp_path, 120.0)
    severe = run_episode(_episode(sc, "braking", 1.0, 0.3), tmp_path, 120.0)
    assert mild.fired > 10 and severe.fired > 10
    assert mild.collisions == []
    assert len(severe.collisions) >= 2  # SUMO's own detector: rear-end collisions
    assert {c.kind for c in severe.collisions} <= {"collision", "frontal", "side"}


def test_priority_violations_collide_at_junctions(catalogue: dict[str, Scenario], tmp_path: Path) -> None:
    res = run_episode(_episode(catalogue["gen-priority-4way"], "violation", 1.0, 0.5), tmp_path, 300.0)
    # between vehicles at the junction; the demand's walkers (ids w...) are hit on its crossings
    between_vehicles = [c for c in res.collisions if not c.victim.startswith("w")]
    assert between_vehicles and all(c.kind == "junction" for c in between_vehicles)
    assert all(c.kind == "crossing" for c in res.collisions if c.victim.startswith("w"))


@pytest.fixture(scope="module")
def corpus(catalogue: dict[str, Scenario], tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("corpus")
    scen = [catalogue["gen-highway-3lane"], catalogue["gen-onramp-merge"]]
    cfg = CorpusConfig(episodes=2, seed=1, sim_s=120.0, families=("braking",), severity=1.0, frequency=0.3)
    build_corpus(scen, out, cfg, progress=False)
    return out


def test_crash_windows_end_in_the_egos_collision(corpus: Path) -> None:
    manifest = json.loads((corpus / "manifest.json").read_text())
    labels = [json.loads(ln) for ln in (corpus / "labels.jsonl").read_text().splitlines()]
    crash = [r for r in labels if r["kind"] == "crash"]
    safe = [r for r in labels if r["kind"] == "safe"]
    assert crash and safe and manifest["counts"]["frames"] == len(labels)
    first = {r["window_id"]: r for r in crash if r["t0_index"] == 20}
    assert all(r["time_to_collision_s"] == 6.0 for r in first.values())
    assert {r["time_to_collision_s"] for r in crash} == {round(0.1 * k, 1) for k in range(1, 61)}
    assert all(r["time_to_collision_s"] is None for r in safe)
    hits: dict[tuple[str, str], float] = {}
    for e in manifest["episodes"]:
        for c in e["collisions"]:
            for v in (c["collider"], c["victim"]):
                hits.setdefault((e["episode_id"], v), c["time_s"])
    for r in crash:  # the ego's first collision is the window's
        assert hits[(r["episode_id"], r["ego_id"])] == pytest.approx(r["sim_time_s"] + r["time_to_collision_s"])
    for r in safe:  # no collision of the ego within 6 s after any frame
        assert hits.get((r["episode_id"], r["ego_id"]), np.inf) > r["sim_time_s"] + 6.0
    # At the collision step (row 80) the ego's footprint touches another track's.
    wid = next(iter(first))
    folder = corpus / "samples" / wid
    s = read_scenario(next(folder.glob("scenario_*.parquet")))
    ego = next(t for t in s.tracks if t.track_id == "AV")
    at = {t.track_id: (t.x[t.timestep == 80], t.y[t.timestep == 80]) for t in s.tracks if (t.timestep == 80).any()}
    ex, ey = at.pop("AV")
    gaps = [float(np.hypot(x[0] - ex[0], y[0] - ey[0])) for x, y in at.values()]
    assert min(gaps) < 0.5 * (ego.length_m or 4.6) + 6.0
    scene = to_scene(s, read_map(next(folder.glob("log_map_archive_*.json"))), t0_index=20, history_steps=20)
    assert scene.ego.track[-1]["t_s"] == pytest.approx(2.0)


def test_a_corpus_resumes_from_its_episode_checkpoints(
    catalogue: dict[str, Scenario], corpus: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import shutil

    scen = [catalogue["gen-highway-3lane"], catalogue["gen-onramp-merge"]]
    cfg = CorpusConfig(episodes=2, seed=1, sim_s=120.0, families=("braking",), severity=1.0, frequency=0.3)
    copy = tmp_path / "copy"
    shutil.copytree(corpus, copy)
    labels = (corpus / "labels.jsonl").read_text()
    # A run stopped during episode 2: its checkpoint is missing and a window folder of it is left over.
    second = sorted((copy / "episodes").iterdir())[1]
    second.unlink()
    stale = copy / "samples" / f"{second.name.removesuffix('.json')}-crash-left-over"
    stale.mkdir()
    (stale / "part.parquet").write_bytes(b"half")
    ran: list[str] = []
    import sim_client.study.corpus as corpus_mod

    real = corpus_mod.run_episode

    def counting(ep, *a, **kw):  # type: ignore[no-untyped-def]
        ran.append(ep.episode_id)
        return real(ep, *a, **kw)

    monkeypatch.setattr(corpus_mod, "run_episode", counting)  # the real episode, counted
    build_corpus(scen, copy, cfg, progress=False)
    assert ran == [second.name.removesuffix(".json")]  # only the missing episode ran again
    assert (copy / "labels.jsonl").read_text() == labels and not stale.exists()
    assert sorted(p.name for p in (copy / "samples").iterdir()) == sorted(
        p.name for p in (corpus / "samples").iterdir()
    )
    with pytest.raises(ValueError, match="other settings"):
        build_corpus(scen, copy, CorpusConfig(episodes=2, seed=2, sim_s=120.0), progress=False)


def test_a_window_cap_draws_the_same_windows_of_each_episode(corpus: Path) -> None:
    from sim_client.study.scoring import read_labels

    every = read_labels(corpus)
    capped = read_labels(corpus, max_windows=1)
    assert capped == read_labels(corpus, max_windows=1)  # seeded
    per: dict[tuple[str, str], set[str]] = {}
    for r in capped:
        per.setdefault((r["episode_id"], r["kind"]), set()).add(r["window_id"])
    assert per and all(len(w) == 1 for w in per.values())
    kinds = {(r["episode_id"], r["kind"]) for r in every}
    assert set(per) == kinds  # every episode keeps both kinds it had
    kept = {r["window_id"] for r in capped}
    assert [r for r in every if r["window_id"] in kept] == capped  # whole windows, in order
    assert len(read_labels(corpus, frame_stride=6, max_windows=1)) == 10 * len(kept)


def test_separation_through_a_real_server(corpus: Path, tmp_path: Path) -> None:
    srv = make_server("kinematic").start()
    try:
        out = tmp_path / "sep"
        networks = ["gen-onramp-merge"]
        argv = ["study", "separation", "--corpus", str(corpus), "--server", srv.url, "--out", str(out)]
        argv += ["--frame-stride", "60", "--bootstrap", "20", "--test-networks", *networks, "--quiet"]
        assert main(argv) == 0
    finally:
        srv.kill()
    with (out / "frames.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0])[:11] == [
        "episode_id",
        "family",
        "network",
        "split",
        "t_s",
        "time_to_collision_s",
        "pora",
        "pora_kinematic",
        "ttc1",
        "ttc2",
        "density",
    ]
    assert all(0.0 <= float(r[m]) <= 1.0 for r in rows for m in ("pora", "ttc1", "ttc2", "density"))
    rep = json.loads((out / "separation.json").read_text())
    assert rep["split"] == "test" and rep["episodes"] == 1
    assert set(rep["metrics"]) == {"pora", "pora_kinematic", "ttc1", "ttc2", "density"}
    fig = rep["metrics"]["ttc2"]["overall"]["roc_auc_2s"]
    assert set(fig) == {"value", "ci95"} and len(fig["ci95"]) == 2
    assert set(rep["metrics"]["pora"]["families"]) == {"braking"}
    assert (out / "hist_pora.png").stat().st_size > 1000


@pytest.mark.parametrize(
    ("argv", "field"),
    [
        (["study", "separation", "--corpus", "/nonexistent", "--out", "OUT"], "--corpus"),
        (["study", "corpus", "--scenarios", "/nonexistent", "--out", "OUT", "--episodes", "1"], "--scenarios"),
        (["study", "corpus", "--scenarios", "S", "--out", "O", "--episodes", "1", "--frequency", "2"], "--frequency"),
        (["study", "corpus", "--scenarios", "S", "--out", "O", "--episodes", "0"], "--episodes"),
    ],
)
def test_study_bad_input_exits_2(
    argv: list[str], field: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = [a if a != "OUT" else str(tmp_path / "out") for a in argv]
    try:
        code = main(argv)
    except SystemExit as exc:
        code = int(exc.code or 0)
    assert code == 2
    assert field in capsys.readouterr().err
