"""The recording readers on the real files in data/real (and the ScenarioNet hold-out pickle's
structure only): counts as the data README states them, scenes as the Argoverse 2 reader gives
them, and the future the fit and the ground truth read."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from service.contract.schemas import Scene
from service.occupancy.readers.argoverse1 import iter_argoverse1, t0_of
from service.occupancy.readers.commonroad import read_commonroad
from service.occupancy.readers.ethucy import read_ethucy
from service.occupancy.readers.recording import RecordedTrack, Recording, future_positions, present_ids, to_scene
from service.occupancy.readers.scenarionet import read_scenarionet
from sim_client.scenarios import default_data_dir

DATA = default_data_dir()
REAL = DATA / "real"


def test_eth_counts_and_clock() -> None:
    rec = read_ethucy(REAL / "eth-ucy" / "biwi_eth.txt")
    assert len(rec.tracks) == 360  # pedestrians, as data/real/README.md says
    assert sum(len(t.t_s) for t in rec.tracks) == 5492  # rows
    assert {t.type for t in rec.tracks} == {"pedestrian"}
    steps = np.concatenate([np.diff(t.t_s) for t in rec.tracks])
    assert np.isclose(steps.min(), 0.4)  # 10 frames per 0.4 s step
    longest = max(rec.tracks, key=lambda t: len(t.t_s))
    t0 = float(longest.t_s[8])
    ids = present_ids(rec, t0)
    sc = to_scene(rec, t0, ids[0])
    assert isinstance(sc, Scene) and sc.ego_id == ids[0]
    assert max(len(p.track) for p in sc.participants) == 5  # (t0 - 2 s, t0] at 2.5 Hz
    assert all("heading" not in s for p in sc.participants for s in p.track)  # derived by the service


@pytest.mark.parametrize(
    ("path", "cars", "trucks", "dt"),
    [
        ("SanDRA/DEU_MONAEast-2_4316_T-4341.xml", 35, 10, 0.04),
        ("commonroad-io/USA_Lanker-1_1_T-1.xml", 24, 0, 0.1),  # format 2018b: obstacles with role dynamic
        ("commonroad-reachable-set/USA_US101-15_1_T-1.xml", 37, 0, 0.1),
    ],
)
def test_commonroad_counts_map_and_velocities(path: str, cars: int, trucks: int, dt: float) -> None:
    rec = read_commonroad(REAL / "commonroad" / path)
    kinds = [t.type for t in rec.tracks]
    assert kinds.count("vehicle") == cars and kinds.count("truck") == trucks
    assert rec.map is not None and len(rec.map.lanes) > 0 and len(rec.map.drivable_areas) == len(rec.map.lanes)
    assert all(t.length_m and t.width_m for t in rec.tracks)
    long_ = max(rec.tracks, key=lambda t: len(t.t_s))
    assert np.allclose(np.diff(long_.t_s), dt)
    # the recorded velocity agrees with the positions' finite differences (to the recording's own noise)
    assert long_.vx is not None and long_.vy is not None
    fd = np.hypot(np.diff(long_.x), np.diff(long_.y)) / np.diff(long_.t_s)
    v = np.hypot(long_.vx, long_.vy)
    assert np.median(np.abs(fd - 0.5 * (v[1:] + v[:-1]))) < 0.1 * max(float(np.median(v)), 1.0)
    t0 = float(long_.t_s[len(long_.t_s) // 2])
    sc = to_scene(rec, t0, long_.track_id)
    assert sc.t0 == pytest.approx(t0) and sc.map is not None


def test_argoverse1_first_scenarios() -> None:
    recs = list(iter_argoverse1(REAL / "argoverse1" / "forecasting.parquet", limit=3))
    assert [r.recording_id for r in recs] == ["PIT-1", "PIT-2", "PIT-3"]
    for r in recs:
        av = r.track(r.ego_id or "")
        assert len(av.t_s) == 50  # the AV is present at all 50 timesteps
        sc = to_scene(r, t0_of(r), None)
        assert sc.ego_id == av.track_id and sc.t0 == pytest.approx(float(av.t_s[19]))
        assert {p.type for p in sc.participants} <= {"vehicle", "unknown"}


def test_argoverse1_scenarios_across_row_groups(tmp_path: Path) -> None:
    """A scenario split between two row groups comes back whole, once, in file order."""
    rows = []
    for sid in ("1", "2", "3"):
        for tid in ("a", "b"):
            for step in range(5):
                rows.append((sid, "PIT", tid, "AV" if tid == "a" else "OTHERS", step, 0.1 * step, float(step), 0.0))
    cols = list(zip(*rows, strict=True))
    table = pa.table(
        {
            "scenario_id": pa.array(cols[0]),
            "city": pa.array(cols[1]),
            "track_id": pa.array(cols[2]),
            "object_type": pa.array(cols[3]),
            "timestep": pa.array(cols[4], pa.int16()),
            "t_s": pa.array(cols[5], pa.float32()),
            "x": pa.array(cols[6]),
            "y": pa.array(cols[7]),
        }
    )
    f = tmp_path / "forecasting.parquet"
    pq.write_table(table, f, row_group_size=7)  # groups cut scenarios mid-track
    recs = list(iter_argoverse1(f))
    assert [r.recording_id for r in recs] == ["PIT-1", "PIT-2", "PIT-3"]
    for r in recs:
        assert sorted(t.track_id for t in r.tracks) == ["a", "b"] and all(len(t.t_s) == 5 for t in r.tracks)
        assert r.ego_id == "a"


def test_scenarionet_structure() -> None:
    rec = read_scenarionet(DATA / "holdout" / "realworld" / "sd_nuscenes_v1.0-mini_scene-0553.pkl")
    kinds = [t.type for t in rec.tracks]
    # 28 vehicles (the ego among them), 12 pedestrians, 1 cyclist; the 16 traffic barriers are not participants
    assert (kinds.count("vehicle"), kinds.count("pedestrian"), kinds.count("cyclist")) == (28, 12, 1)
    assert rec.ego_id == "ego" and rec.map is not None and len(rec.map.lanes) == 421


def test_future_positions_interpolate_between_states() -> None:
    t = np.array([0.0, 0.4, 0.8, 1.2, 2.4])  # a gap of 1.2 s after 1.2
    tr = RecordedTrack("p", "pedestrian", t, 3.0 * t, -1.0 * t)
    rec = Recording("r", "test", [tr])
    fut = future_positions(rec, 0.0, [0.4, 0.5, 1.0, 1.5], ["p"], max_gap_s=0.5)
    # slow reference: np.interp inside recorded spans no wider than max_gap_s, NaN in the gap
    for k, q in enumerate([0.4, 0.5, 1.0]):
        assert fut[0, k, 0] == pytest.approx(np.interp(q, t, tr.x), abs=1e-12)
        assert fut[0, k, 1] == pytest.approx(np.interp(q, t, tr.y), abs=1e-12)
        assert fut[0, k, 2] == pytest.approx(np.arctan2(-1.0, 3.0))
    assert np.isnan(fut[0, 3]).all()
