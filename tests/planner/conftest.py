"""A real `pora serve` (kinematic predictor) on loopback and a straight road, for the planner tests."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.rl.rl_helpers import Server, build_straight_road, make_server


@pytest.fixture(scope="module")
def server() -> Iterator[Server]:
    srv = make_server().start()
    yield srv
    srv.kill()


@pytest.fixture(scope="module")
def road(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_straight_road(tmp_path_factory.mktemp("planner-road"))
