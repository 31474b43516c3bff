"""Training data with variety (issue 15 item 2), on real SUMO: heterogeneous drivers drawn from
the seed, persons and bicycles in the exported scenes with their types, chunked resumable jobs,
and holdout networks refused for training data."""

from __future__ import annotations

import json
import re
import shutil
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from service.occupancy.av2_format import AV_TRACK_ID
from service.occupancy.ground_truth import load_sample
from sim_client.dataset import DatasetConfig, build_dataset, plan_jobs
from sim_client.demand import VTYPES, DriverHeterogeneity, write_demand
from sim_client.scenarios import Scenario, build_catalogue

VTYPE = re.compile(r'<vType id="([^"]+)" ([^>]*)/>')
VEHICLE = re.compile(r'<vehicle id="(v\d+)" type="([^"]+)" [^>]*speedFactor="([0-9.]+)"')


def _vtypes(text: str) -> dict[str, dict[str, str]]:
    return {m.group(1): dict(re.findall(r'(\w+)="([^"]*)"', m.group(2))) for m in VTYPE.finditer(text)}


def test_driver_heterogeneity_is_seeded_and_within_its_ranges(catalogue: dict[str, Scenario], tmp_path: Path) -> None:
    scen = catalogue["gen-signalised-4way"]
    h = DriverHeterogeneity()
    # the same seed writes the same bytes, another seed other drivers
    write_demand(scen.net_file, tmp_path, scen.kind, 3, 400.0, drivers=h)
    for level in ("low", "free", "congested"):
        assert (tmp_path / f"{level}.rou.xml").read_bytes() == scen.route_file(level).read_bytes()
    other = tmp_path / "other"
    other.mkdir()
    write_demand(scen.net_file, other, scen.kind, 4, 400.0, drivers=h)
    text = scen.route_file("congested").read_text()
    assert _vtypes(text) != _vtypes((other / "congested.rou.xml").read_text())

    types = _vtypes(text)
    for base in VTYPES:
        profiles = [types[f"{base}.d{k}"] for k in range(h.profiles)]
        assert len({p["sigma"] for p in profiles}) > 1, "profiles of one base type must differ"
        for p in profiles:
            assert h.tau_s[0] <= float(p["tau"]) <= h.tau_s[1]
            assert h.lc_assertive[0] <= float(p["lcAssertive"]) <= h.lc_assertive[1]
            assert h.lc_cooperative[0] <= float(p["lcCooperative"]) <= h.lc_cooperative[1]
            assert h.lc_speed_gain[0] <= float(p["lcSpeedGain"]) <= h.lc_speed_gain[1]
            assert abs(float(p["sigma"]) - float(VTYPES[base]["sigma"])) <= h.sigma_jitter + 1e-3
    assert float(types["car_avg.aggr"]["lcAssertive"]) == h.aggressive_lc_assertive
    vehicles = VEHICLE.findall(text)
    assert len(vehicles) > 300
    # every vehicle has its own desired speed, inside its base type's truncation bounds
    factors = np.array([float(f) for _v, _t, f in vehicles])
    assert len(np.unique(factors)) > 0.9 * len(factors)
    aggressive = [t for _v, t, _f in vehicles if t.endswith(".aggr")]
    cars = [t for _v, t, _f in vehicles if t.split(".")[0] in ("car_calm", "car_avg", "car_sloppy", "motorcycle")]
    assert 0.03 < len(aggressive) / len(cars) < 0.15  # aggressive_share 0.08
    meta = json.loads((scen.path / "scenario.json").read_text())
    assert meta["drivers"] == json.loads(json.dumps(h.as_dict()))
    assert meta["levels"]["congested"]["aggressive"] == len(aggressive)


def test_highways_have_no_persons_or_bicycles(catalogue: dict[str, Scenario]) -> None:
    text = catalogue["gen-highway-3lane"].route_file("congested").read_text()
    assert "<person" not in text and 'id="b0"' not in text


def test_persons_and_bicycles_are_exported_with_their_types(catalogue: dict[str, Scenario], tmp_path: Path) -> None:
    scen = catalogue["gen-signalised-4way"]
    cfg = DatasetConfig(samples=12, levels=("congested",), seed=1, warmup_s=60.0)
    manifest = build_dataset([scen], tmp_path, cfg, progress_bar=False)
    assert manifest["samples_total"] == 12
    assert manifest["track_types"].get("pedestrian", 0) > 0 and manifest["track_types"].get("cyclist", 0) > 0
    assert manifest["samples_with"]["pedestrian"] > 0
    seen: Counter[str] = Counter()
    for rec in manifest["samples"]:
        table = pq.read_table(tmp_path / rec["id"] / f"scenario_{rec['id']}.parquet").to_pydict()
        kinds = {tid: t for tid, t in zip(table["track_id"], table["object_type"], strict=True)}
        # SUMO ids say what each participant is: w persons, b bicycles, v motor vehicles
        for tid, t in kinds.items():
            if tid.startswith("w"):
                assert t == "pedestrian"
            elif tid.startswith("b"):
                assert t == "cyclist"
            else:
                assert t in ("vehicle", "bus", "motorcyclist")
        # only a motor vehicle is the AV or the focal track
        assert kinds[AV_TRACK_ID] in ("vehicle", "bus", "motorcyclist")
        assert kinds[table["focal_track_id"][0]] in ("vehicle", "bus", "motorcyclist")
        seen.update(kinds.values())
    assert seen["pedestrian"] == manifest["track_types"]["pedestrian"]
    rec = max(manifest["samples"], key=lambda r: r["track_types"].get("pedestrian", 0))
    scene, heat, _mask = load_sample(tmp_path / rec["id"])
    types = Counter(p.type for p in scene.participants)
    assert types["pedestrian"] > 0  # the scene contract carries them as pedestrians
    walkers = [p for p in scene.participants if p.type == "pedestrian"]
    assert all(abs(p.length_m - 0.6) < 1e-6 and abs(p.width_m - 0.6) < 1e-6 for p in walkers)
    assert heat.sum() > 0


def test_chunks_split_the_demand_and_resume(catalogue: dict[str, Scenario], tmp_path: Path) -> None:
    scen = catalogue["gen-t-junction"]
    cfg = DatasetConfig(samples=8, levels=("free",), seed=2, warmup_s=30.0, chunk_samples=4, max_sim_s=400.0)
    jobs = plan_jobs([scen], cfg)
    assert [(j.chunk, j.begin_s, j.max_sim_s, j.quota) for j in jobs] == [(0, 0.0, 200.0, 4), (1, 200.0, 400.0, 4)]
    assert jobs[0].key == "gen-t-junction__free__s2" and jobs[1].key == "gen-t-junction__free__s2__c1"
    first = build_dataset([scen], tmp_path / "a", cfg, progress_bar=False)
    assert first["samples_total"] == 8
    late = [s for s in first["samples"] if s["job"].endswith("__c1")]
    # the warm-up is counted from the slice's start; a window ending then has its t0 6 s earlier
    assert len(late) == 4 and all(s["t0_sim_s"] >= 200.0 + 30.0 - 6.0 and s["begin_s"] == 200.0 for s in late)
    # a lost chunk is redone identically; a fresh build agrees byte for byte
    (tmp_path / "a" / ".jobs" / "gen-t-junction__free__s2__c1.json").unlink()
    assert build_dataset([scen], tmp_path / "a", cfg, progress_bar=False)["content_hash"] == first["content_hash"]
    assert build_dataset([scen], tmp_path / "b", cfg, progress_bar=False)["content_hash"] == first["content_hash"]
    with pytest.raises(ValueError, match="warm-up"):
        plan_jobs([scen], DatasetConfig(samples=80, levels=("free",), chunk_samples=4, max_sim_s=400.0))


def test_holdout_networks_are_refused_for_training_data(
    catalogue: dict[str, Scenario], data_dir: Path, tmp_path: Path
) -> None:
    copy = tmp_path / "elsewhere" / "west-oakland.osm"
    copy.parent.mkdir()
    shutil.copyfile(data_dir / "holdout" / "osm" / "west-oakland.osm", copy)
    with pytest.raises(ValueError, match="holdout"):
        build_catalogue(tmp_path / "cat", data_dir=data_dir, osm_files=[copy], only=["osm-west-oakland"])
    renamed = tmp_path / "elsewhere" / "my-city.osm"
    shutil.copyfile(copy, renamed)
    with pytest.raises(ValueError, match="same bytes as the holdout"):
        build_catalogue(tmp_path / "cat", data_dir=data_dir, osm_files=[renamed], only=["osm-my-city"])
    # a scenario whose source is holdout data but whose flag was lost
    a = catalogue["gen-t-junction"]
    src = {"type": "osm", "file": str(data_dir / "holdout" / "osm" / "west-oakland.osm")}
    unmarked = Scenario("osm-west-oakland", a.path, {**a.meta, "name": "osm-west-oakland", "source": src})
    with pytest.raises(ValueError, match="not marked holdout"):
        build_dataset([unmarked], tmp_path / "ds", DatasetConfig(samples=1, levels=("free",)), progress_bar=False)
