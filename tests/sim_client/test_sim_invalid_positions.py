"""SUMO's invalid-position marker is not a state: the runner leaves such a step of a participant out."""

from __future__ import annotations

import libsumo

from sim_client.runner import on_network

INVALID = libsumo.constants.INVALID_DOUBLE_VALUE  # -2^30 m


def test_the_marker_is_not_on_the_network_and_places_are() -> None:
    assert INVALID == -(2.0**30)
    assert not on_network((INVALID, INVALID)) and not on_network((INVALID, 12.0)) and not on_network((3.0, INVALID))
    # What the 50,000-sample set held: a centre half a car length from a front at the marker.
    assert not on_network((INVALID + 2.1, INVALID + 0.9))
    # Real places, however far from the origin a network's coordinates go (a UTM offset is ~1e6 m).
    for xy in [(0.0, 0.0), (101.6, 150.96), (-3.5e6, 6.1e6), (-4.0e8, 2.0e8)]:
        assert on_network(xy)
