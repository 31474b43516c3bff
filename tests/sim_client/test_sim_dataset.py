"""Datasets: samples write, read back with tracks equal to 1e-6, and have exactly the Argoverse 2
columns and map keys; the manifest counts them; a rerun resumes; 1 and 2 workers agree."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from service.occupancy.av2_format import ALL_COLUMNS, AV2_COLUMNS, AV_TRACK_ID, read_map, read_scenario, write_scenario
from service.occupancy.ground_truth import load_sample
from sim_client.dataset import DatasetConfig, SampleCutter, build_dataset
from sim_client.runner import SessionConfig, SumoSession
from sim_client.scenarios import Scenario
from sim_client.windows import T0_ROW, WindowBuffer, cut_sample

AV2_LANE_KEYS = {
    "id",
    "is_intersection",
    "lane_type",
    "left_lane_boundary",
    "right_lane_boundary",
    "left_lane_mark_type",
    "right_lane_mark_type",
    "left_neighbor_id",
    "right_neighbor_id",
    "predecessors",
    "successors",
    "centerline",
}
CFG = DatasetConfig(samples=12, levels=("free", "congested"), seed=5, warmup_s=30.0)


@pytest.fixture(scope="module")
def dataset(catalogue: dict[str, Scenario], tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("dataset")
    scen = [catalogue["gen-signalised-4way"], catalogue["gen-onramp-merge"]]
    manifest = build_dataset(scen, out, CFG, progress_bar=False)
    return out, manifest


def test_sample_round_trip_to_1e6(catalogue: dict[str, Scenario], tmp_path: Path) -> None:
    scen = catalogue["gen-signalised-4way"]
    buf = WindowBuffer()
    with SumoSession(SessionConfig(scen.net_file, [scen.route_file("congested")], seed=1)) as sess:
        for st in sess.run(700):
            buf.push(st.ids, st.xy, st.heading, st.speed, st.lane, st.lane_pos, st.length, st.width, st.types)
    w = buf.window(st.time_s)
    full = np.flatnonzero(w.present.all(axis=0))
    s = cut_sample(w, int(full[0]), "roundtrip", city="test")
    assert len(s.tracks) >= 3
    write_scenario(tmp_path / "scenario_roundtrip.parquet", s)
    back = read_scenario(tmp_path / "scenario_roundtrip.parquet")
    assert back.scenario_id == "roundtrip" and back.focal_track_id == s.focal_track_id
    assert [t.track_id for t in back.tracks] == [t.track_id for t in s.tracks]
    for a, b in zip(s.tracks, back.tracks, strict=True):
        assert a.object_type == b.object_type and a.category == b.category
        assert np.array_equal(a.timestep, b.timestep)
        for f in ("x", "y", "heading", "vx", "vy"):
            assert np.allclose(getattr(a, f), getattr(b, f), atol=1e-6, rtol=0)
        assert a.length_m == pytest.approx(b.length_m, abs=1e-6)
        assert a.width_m == pytest.approx(b.width_m, abs=1e-6)
    av = back.track(AV_TRACK_ID)
    assert len(av.timestep) == 110
    # the AV at t0 is the focal vehicle's footprint centre from the runner
    assert av.x[T0_ROW] == pytest.approx(w.x[T0_ROW, full[0]], abs=1e-6)


def test_dataset_files_have_exactly_the_av2_columns_and_map_keys(dataset: tuple[Path, dict]) -> None:
    out, manifest = dataset
    assert manifest["samples_total"] == 12
    assert sum(sum(v.values()) for v in manifest["counts"].values()) == 12
    assert set(manifest["counts"]) == {"gen-signalised-4way", "gen-onramp-merge"}
    for rec in manifest["samples"]:
        folder = out / rec["id"]
        parquet = folder / f"scenario_{rec['id']}.parquet"
        table = pq.read_table(parquet)
        assert tuple(table.column_names) == ALL_COLUMNS
        assert tuple(table.column_names[:18]) == AV2_COLUMNS
        steps = table.column("timestep").to_numpy()
        observed = table.column("observed").to_numpy()
        assert steps.min() >= 0 and steps.max() <= 109
        assert np.array_equal(observed, steps < 50)
        archive = read_map(folder / f"log_map_archive_{rec['id']}.json")
        assert set(archive) == {"lane_segments", "drivable_areas", "pedestrian_crossings"}
        assert archive["lane_segments"], "a sample's map has lanes"
        for seg in archive["lane_segments"].values():
            assert set(seg) >= AV2_LANE_KEYS
            assert set(seg["centerline"][0]) == {"x", "y", "z"}
        for area in archive["drivable_areas"].values():
            assert len(area["area_boundary"]) >= 3
        for pc in archive["pedestrian_crossings"].values():
            assert set(pc) >= {"edge1", "edge2"}
        s = read_scenario(parquet)
        assert len(s.track(AV_TRACK_ID).timestep) == 110


def test_dataset_samples_load_for_training(dataset: tuple[Path, dict]) -> None:
    out, manifest = dataset
    assert {r["trigger"] for r in manifest["samples"]} <= {"junction", "merge", "straight"}
    rec = max(manifest["samples"], key=lambda r: r["tracks"])
    scene, heat, mask = load_sample(out / rec["id"])
    assert scene.ego_id == AV_TRACK_ID and scene.t0 == pytest.approx(4.9)
    assert heat.shape == (6, 192, 192) and heat.dtype == np.float32
    assert mask.shape == (192, 192) and mask.dtype == bool and mask.any()
    assert heat.sum() > 0
    # ground truth of simulated traffic lies on the road
    assert (heat * ~mask).sum() / heat.sum() < 0.05


def test_rerun_resumes_and_workers_agree(
    catalogue: dict[str, Scenario], dataset: tuple[Path, dict], tmp_path: Path
) -> None:
    out, manifest = dataset
    jobs_before = {p.name: p.stat().st_mtime_ns for p in (out / ".jobs").iterdir()}
    scen = [catalogue["gen-signalised-4way"], catalogue["gen-onramp-merge"]]
    again = build_dataset(scen, out, CFG, progress_bar=False)
    assert again["content_hash"] == manifest["content_hash"]
    assert {p.name: p.stat().st_mtime_ns for p in (out / ".jobs").iterdir()} == jobs_before
    # an interrupted build (a job record lost) redoes that job identically
    lost = sorted((out / ".jobs").iterdir())[0]
    lost.unlink()
    assert build_dataset(scen, out, CFG, progress_bar=False)["content_hash"] == manifest["content_hash"]
    parallel = build_dataset(
        scen, tmp_path / "par", DatasetConfig(**{**CFG.__dict__, "workers": 2}), progress_bar=False
    )
    assert parallel["content_hash"] == manifest["content_hash"]
    assert json.loads((tmp_path / "par" / "manifest.json").read_text())["samples_total"] == 12


def test_holdout_and_training_scenarios_do_not_mix(catalogue: dict[str, Scenario], tmp_path: Path) -> None:
    a = catalogue["gen-t-junction"]
    fake_holdout = Scenario("h", a.path, {**a.meta, "holdout": True})
    with pytest.raises(ValueError, match="holdout"):
        build_dataset([a, fake_holdout], tmp_path, CFG, progress_bar=False)


def test_sample_cutter_spreads_focal_vehicles_over_triggers(catalogue: dict[str, Scenario], tmp_path: Path) -> None:
    scen = catalogue["gen-onramp-merge"]
    cutter = SampleCutter(
        tmp_path, scen.net_file, scen.name, "free", 0, np.random.default_rng(0), 10, 3, 50, 0.0, 100.0
    )
    buf = WindowBuffer()
    made = []
    with SumoSession(SessionConfig(scen.net_file, [scen.route_file("congested")], seed=0)) as sess:
        for st in sess.run(1200):
            buf.push(st.ids, st.xy, st.heading, st.speed, st.lane, st.lane_pos, st.length, st.width, st.types)
            if cutter.due(buf, st.time_s):
                made += cutter.cut(buf, st.time_s)
    assert len(made) > 10
    assert {m["trigger"] for m in made} == {"merge", "straight"}
    # a vehicle is focal at most once per cooldown (5 s = 5 windows at 1 s stride)
    focal_times: dict[str, list[float]] = {}
    for m in made:
        focal_times.setdefault(m["focal_vehicle"], []).append(m["t0_sim_s"])
    for times in focal_times.values():
        assert all(b - a >= 5.0 - 1e-6 for a, b in itertools.pairwise(times))


def test_a_local_ray_cluster_builds_the_same_dataset(
    catalogue: dict[str, Scenario], dataset: tuple[Path, dict], tmp_path: Path
) -> None:
    _, manifest = dataset
    scen = [catalogue["gen-signalised-4way"], catalogue["gen-onramp-merge"]]
    cfg = DatasetConfig(**{**CFG.__dict__, "workers": 2})
    on_ray = build_dataset(scen, tmp_path / "ray", cfg, progress_bar=False, executor="ray")
    assert on_ray["content_hash"] == manifest["content_hash"]


def test_the_manifest_lists_sumos_collisions_as_the_jobs_recorded_them(dataset: tuple[Path, dict]) -> None:
    from service.training.collisions import sumo_collisions

    out, manifest = dataset
    events = manifest["collision_events"]
    assert len(events) == manifest["collisions"]
    recorded = []
    for job in sorted((out / ".jobs").glob("*.json")):
        rec = json.loads(job.read_text())
        recorded += [{"job": rec["key"], **c} for c in rec["collisions"]]
    assert sorted(events, key=lambda e: (e["job"], e["time_s"])) == sorted(
        recorded, key=lambda e: (e["job"], e["time_s"])
    )
    assert sumo_collisions(out) == events  # what beta calibration reads
