"""The real Argoverse 2 sample reads into a SPEC scene; its ground truth has the occupied cells
where its tracks are."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from service.contract.schemas import DEFAULT_FOOTPRINTS, Scene
from service.occupancy.av2_format import AV2_COLUMNS, read_map, read_scenario, spec_type, to_scene
from service.occupancy.grid import GridSpec
from service.occupancy.ground_truth import find_sample_files, footprints_at, ground_truth_heatmaps, load_sample
from service.occupancy.scene_arrays import ego_grid

SCENARIO = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"


@pytest.fixture(scope="module")
def sample_dir(data_dir: Path) -> Path:
    return data_dir / "av2" / "austin-0a1e6f0a"


def test_real_sample_reads_into_a_scene(sample_dir: Path) -> None:
    parquet, map_file = find_sample_files(sample_dir)
    s = read_scenario(parquet)
    assert s.scenario_id == SCENARIO and s.city == "austin" and s.focal_track_id == "138951"
    assert len(s.tracks) == 58
    assert all(t.length_m is None for t in s.tracks)  # the real dataset has no footprints
    archive = read_map(map_file)
    scene = to_scene(s, archive, t0_index=49)
    assert isinstance(scene, Scene)
    assert scene.ego_id == "AV" and scene.t0 == pytest.approx(4.9)
    assert scene.ego.track[0]["t_s"] == pytest.approx(0.0) and len(scene.ego.track) == 50
    assert "138951" in {p.id for p in scene.participants}
    assert len(scene.map.lanes) == 71 and len(scene.map.drivable_areas) == 2 and len(scene.map.crosswalks) == 6
    # a later t0 with a 2 s history
    later = to_scene(s, archive, t0_index=80, history_steps=20)
    assert later.t0 == pytest.approx(8.0)
    assert all(st["t_s"] > 6.0 - 1e-9 for p in later.participants for st in p.track)
    with pytest.raises(ValueError, match="no state at timestep"):
        to_scene(s, archive, t0_index=200)


def test_real_sample_columns_are_the_av2_schema(sample_dir: Path) -> None:
    import pyarrow.parquet as pq

    parquet, _ = find_sample_files(sample_dir)
    assert tuple(pq.read_table(parquet).column_names) == AV2_COLUMNS


def test_ground_truth_cells_are_where_the_tracks_are(sample_dir: Path) -> None:
    scene, heat, _mask = load_sample(sample_dir)
    assert heat.shape == (6, 192, 192) and set(np.unique(heat)) <= {0.0, 1.0}
    s = read_scenario(find_sample_files(sample_dir)[0])
    grid = ego_grid(scene, GridSpec())
    assert np.allclose(grid.origin, (scene.ego.track[-1]["x"], scene.ego.track[-1]["y"]))
    for k in range(1, 7):
        xy, _hd, ln, wd = footprints_at(s, 49 + 5 * k)
        assert len(xy) > 0
        local = grid.world_to_frame(xy)
        row, col = grid.cell_of(local)
        inside = (row >= 0) & (row < grid.rows) & (col >= 0) & (col < grid.cols)
        assert inside.sum() >= 10
        # the cell under every track's centre is occupied
        assert heat[k - 1][row[inside], col[inside]].all()
        # and every occupied cell lies within some footprint's reach
        occ_r, occ_c = np.nonzero(heat[k - 1])
        xs, ys = grid.cell_centres_frame()
        cells = np.stack([xs[occ_c], ys[occ_r]], axis=-1)
        reach = 0.5 * np.hypot(ln, wd)
        d = np.linalg.norm(cells[:, None, :] - local[None, :, :], axis=-1)
        assert (d <= reach[None, :] + grid.resolution_m).any(axis=1).all()
        # mass close to the footprint areas of the tracks wholly on the grid (type defaults)
        assert heat[k - 1].sum() <= (ln * wd).sum() / grid.resolution_m**2 * 1.1
    # the type-default footprints are used (the file has none)
    t = next(t for t in s.tracks if t.object_type == "pedestrian")
    assert DEFAULT_FOOTPRINTS[spec_type(t.object_type, t.length_m)] == (0.6, 0.6)


def test_ground_truth_of_one_track_matches_its_rectangle(sample_dir: Path) -> None:
    s = read_scenario(find_sample_files(sample_dir)[0])
    scene, _, _ = load_sample(sample_dir)
    grid = ego_grid(scene, GridSpec())
    only = type(s)(s.scenario_id, s.focal_track_id, s.city, [s.track("AV"), s.track("139344")])
    heat = ground_truth_heatmaps(only, grid)
    cells = heat.sum(axis=(1, 2))
    # a 4.6 m x 1.9 m vehicle covers about 35 cells of 0.5 m
    assert np.all(np.abs(cells - 4.6 * 1.9 / 0.25) <= 8)
