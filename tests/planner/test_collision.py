"""Who hit whom: the bearing sectors, the choice of report, and the facts at a step's states."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_client.planner.collision import bearing, describe, first_collision
from sim_client.runner import Collision, StepStates


@pytest.mark.parametrize(
    ("dx", "dy", "heading", "side"),
    [
        (5.0, 0.0, 0.0, "front"),
        (-5.0, 0.0, 0.0, "rear"),
        (0.0, 5.0, 0.0, "left"),
        (0.0, -5.0, 0.0, "right"),
        (5.0, 4.9, 0.0, "front"),  # just inside the 45 deg sector
        (5.0, 5.1, 0.0, "left"),
        (0.0, 5.0, math.pi / 2, "front"),  # heading north: north is ahead
        (5.0, 0.0, math.pi / 2, "right"),
        (-5.0, 0.1, math.pi, "front"),
    ],
)
def test_bearing_sectors(dx: float, dy: float, heading: float, side: str) -> None:
    assert bearing(dx, dy, heading) == side


def test_sumo_reports_come_before_overlaps_and_name_the_role() -> None:
    rep = [Collision(1.0, "x", "y", "collision", "l"), Collision(1.0, "car", "av", "collision", "l")]
    assert first_collision("av", rep, [("av", "z")]) == ("car", "victim")
    assert first_collision("av", [Collision(1.0, "av", "car", "frontal", "l")], []) == ("car", "collider")
    assert first_collision("av", rep[:1], [("a", "b"), ("w", "av")]) == ("w", "overlap")
    assert first_collision("av", rep[:1], [("a", "b")]) is None


def _states(ids: list[str], xy: list[tuple[float, float]], heading: list[float], speed: list[float]) -> StepStates:
    n = len(ids)
    return StepStates(
        0.0, ids, np.array(xy, float), np.array(heading, float), np.array(speed, float), np.zeros(n),
        np.full(n, 4.6), np.full(n, 1.9), ["vehicle", "pedestrian", "cyclist"][:n], [""] * n, np.zeros(n),
    )  # fmt: skip


def test_describe_takes_the_other_from_the_states() -> None:
    st = _states(["av", "walker", "bike"], [(0, 0), (0.5, -2.0), (-3.0, 0.2)], [0.0, 1.5, 0.0], [8.0, 1.2, 5.0])
    f = describe(st, "av", "walker", "victim")
    assert (f.party, f.side, f.av_role) == ("pedestrian", "right", "victim")
    assert (f.av_speed_mps, f.other_speed_mps) == (8.0, 1.2)
    assert describe(st, "av", "bike", "overlap").side == "rear"
    gone = describe(st, "av", "nobody", "collider")
    assert gone.party == "" and gone.side == "" and math.isnan(gone.other_speed_mps) and gone.av_speed_mps == 8.0
