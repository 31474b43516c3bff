"""Every catalogue network loads in SUMO and simulates each demand level (real libsumo)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from sim_names import GENERATED, REAL

from sim_client.demand import LEVELS
from sim_client.runner import SessionConfig, SumoSession
from sim_client.scenarios import Scenario

STEPS = 450  # 45 s: long enough for vehicles to cross the fringe into the network


@pytest.mark.parametrize("name", GENERATED + REAL)
def test_network_simulates_every_level(catalogue: dict[str, Scenario], name: str) -> None:
    scen = catalogue[name]
    meta = json.loads((scen.path / "scenario.json").read_text())
    assert meta["kind"] in ("urban", "highway")
    assert set(meta["levels"]) == set(LEVELS)
    counts = [meta["levels"][lv]["vehicles"] for lv in LEVELS]
    assert counts[0] < counts[1] < counts[2], "demand must grow from low to congested"
    for level in LEVELS:
        seen: set[str] = set()
        with SumoSession(SessionConfig(scen.net_file, [scen.route_file(level)], seed=1)) as sess:
            for st in sess.run(STEPS):
                seen.update(st.ids)
                if st.ids:
                    assert np.isfinite(st.xy).all() and np.isfinite(st.speed).all()
                    assert (np.abs(st.heading) <= np.pi + 1e-9).all()
                    # bicycles ride in the urban demand; persons are not asked for here
                    assert set(st.types) <= {"vehicle", "truck", "bus", "motorcyclist", "cyclist"}
        assert len(seen) > 0, f"{name}/{level}: no vehicle entered the network"


def test_catalogue_is_reproducible_from_the_seed(catalogue: dict[str, Scenario], tmp_path: Path) -> None:
    from sim_client.scenarios import build_catalogue

    again = build_catalogue(tmp_path, seed=3, duration_s=400.0, only=["gen-t-junction"])[0]
    first = catalogue["gen-t-junction"]
    for level in LEVELS:
        assert again.route_file(level).read_text() == first.route_file(level).read_text()
    other = build_catalogue(tmp_path / "other", seed=4, duration_s=400.0, only=["gen-t-junction"])[0]
    assert other.route_file("free").read_text() != first.route_file("free").read_text()


def test_vehicle_mix_has_every_class(catalogue: dict[str, Scenario]) -> None:
    text = catalogue["gen-highway-3lane"].route_file("congested").read_text()
    for vtype in ("car_calm", "car_sloppy", "truck", "bus", "motorcycle"):
        assert f'type="{vtype}.' in text  # a driver profile of each base type
    assert 'sigma="0.8"' in text  # driver imperfection
