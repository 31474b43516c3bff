"""Collision episodes are found from SUMO's collision list or by footprint overlap and calibrate beta."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from service.occupancy.kinematic import KinematicPredictor
from service.training.collisions import (
    calibrate_beta,
    find_overlap_episodes,
    find_sumo_collision_episodes,
    sumo_collisions,
)

FIX = Path(__file__).parents[1] / "occupancy" / "fixtures"  # shared with the occupancy tests


def test_overlap_episodes_are_found_and_only_there() -> None:
    hits = find_overlap_episodes(FIX / "collision-mini", progress=False)
    assert len(hits) == 2 and all(0 < h["t_after_t0_s"] <= 3.0 for h in hits)
    assert find_overlap_episodes(FIX / "train-mini", progress=False) == []


def test_beta_is_calibrated_on_them() -> None:
    res = calibrate_beta(
        [FIX / "collision-mini"], KinematicPredictor(), progress=False, min_episodes=2, labels="overlap"
    )
    assert res["calibrated"] and res["episodes"] == 2 and res["labels"] == "overlap"
    assert 0.0 <= res["beta"] <= 10.0 and 0.0 <= res["satisfied_share"] <= 1.0
    few = calibrate_beta([FIX / "collision-mini"], KinematicPredictor(), progress=False, labels="overlap")
    assert not few["calibrated"] and few["beta"] == 1.0 and few["beta_fit"] == res["beta"]


SUMO_MINI = FIX / "sumo-collision-mini"


def test_sumo_episodes_carry_sumos_collision_times() -> None:
    hits = find_sumo_collision_episodes(SUMO_MINI)
    got = {
        Path(h["sample"]).name: (h["t_after_t0_s"], h["collision"]["collider"], h["collision"]["victim"]) for h in hits
    }
    # v19 is the victim of v33 at 140.7 s (t0 139.0); v69 hits v70 at 275.5 s (t0 275.0). The other
    # collisions in the two jobs involve neither AV, or come later than 3 s after t0.
    assert got == {
        "sumo-cologne1-low-s0-t0001390-v19": (1.7, "v33", "v19"),
        "sumo-ingolstadt1-low-s0-t0002750-v69": (0.5, "v69", "v70"),
    }
    assert find_sumo_collision_episodes(SUMO_MINI, horizon_s=1.0) == [h for h in hits if h["t_after_t0_s"] <= 1.0]
    assert find_sumo_collision_episodes(SUMO_MINI, exclude_scenarios=["sumo-cologne1", "sumo-ingolstadt1"]) == []


def test_a_dataset_written_before_the_manifest_listed_collisions_reads_the_job_records(tmp_path: Path) -> None:
    root = tmp_path / "old"
    shutil.copytree(SUMO_MINI, root)
    manifest = json.loads((root / "manifest.json").read_text())
    events = manifest.pop("collision_events")
    (root / "manifest.json").write_text(json.dumps(manifest))
    (root / ".jobs").mkdir()
    for job in sorted({e["job"] for e in events}):
        own = [{k: v for k, v in e.items() if k != "job"} for e in events if e["job"] == job]
        (root / ".jobs" / f"{job}.json").write_text(json.dumps({"key": job, "collisions": own}))
    assert sumo_collisions(root) == events
    assert [h["t_after_t0_s"] for h in find_sumo_collision_episodes(root)] == [
        h["t_after_t0_s"] for h in find_sumo_collision_episodes(SUMO_MINI)
    ]


def test_beta_is_calibrated_on_sumo_labelled_episodes() -> None:
    res = calibrate_beta([SUMO_MINI], KinematicPredictor(), progress=False, min_episodes=2)
    assert res["calibrated"] and res["labels"] == "sumo" and res["episodes"] == 2
    assert sorted(res["episode_ids"]) == ["sumo-cologne1-low-s0-t0001390-v19", "sumo-ingolstadt1-low-s0-t0002750-v69"]
    assert 0.0 <= res["beta"] <= 10.0 and "SUMO's collision" in res["note"]


def test_a_dataset_without_a_manifest_cannot_be_sumo_labelled(tmp_path: Path) -> None:
    shutil.copytree(FIX / "collision-mini", tmp_path / "d")
    with pytest.raises(FileNotFoundError, match=r"no manifest\.json"):
        find_sumo_collision_episodes(tmp_path / "d")
