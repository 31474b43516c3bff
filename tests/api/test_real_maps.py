"""Real maps are accepted as recorded (SPEC section 4, issue 15 item 6): the Waymo recording, whose
lane surfaces have more points than `max_polyline_points`, loads through /heatmaps; the limits
bound the map's total points instead, naming the field."""

from __future__ import annotations

from pathlib import Path

import httpx
import numpy as np
import pytest

from service.contract.errors import LimitExceeded
from service.contract.limits import Limits, check_limits, map_points
from service.contract.schemas import HeatmapsRequest, HeatmapsResponse
from service.occupancy.polylines import admit_map
from service.occupancy.readers.recording import to_scene
from service.occupancy.readers.scenarionet import read_scenarionet
from sim_client.scenarios import default_data_dir

WAYMO = default_data_dir() / "holdout" / "realworld" / "sd_waymo_v1.2_eb4b91b10ca94ff2.pkl"


@pytest.fixture(scope="module")
def waymo_body() -> dict:
    rec = read_scenarionet(Path(WAYMO))
    ego = rec.track(rec.ego_id or "")
    scene = to_scene(rec, float(ego.t_s[20]))
    return {"scene": scene.model_dump(mode="json", exclude_none=True)}


def test_the_waymo_map_has_polylines_over_the_old_per_line_limit(waymo_body: dict) -> None:
    m = HeatmapsRequest.model_validate(waymo_body).scene.map
    assert m is not None
    longest = max(len(a.polygon) for a in m.drivable_areas)
    assert longest > Limits().max_polyline_points  # the request the old limit refused (422)
    check_limits(HeatmapsRequest.model_validate(waymo_body))  # no longer refused
    admitted = admit_map(HeatmapsRequest.model_validate(waymo_body)).scene.map
    assert admitted is not None and map_points(admitted) < map_points(m)


def test_the_waymo_recording_loads_through_heatmaps(http: httpx.Client, waymo_body: dict) -> None:
    r = http.post("/heatmaps", json=waymo_body)
    assert r.status_code == 200, r.text
    hs = HeatmapsResponse.model_validate(r.json())
    arr = hs.array()
    assert arr.shape == (6, 192, 192) and np.isfinite(arr).all() and arr.max() > 0.5


def test_total_map_points_are_bounded_naming_the_field(waymo_body: dict) -> None:
    req = HeatmapsRequest.model_validate(waymo_body)
    assert req.scene.map is not None
    n = map_points(req.scene.map)
    check_limits(req, Limits(max_map_points=n))
    with pytest.raises(LimitExceeded) as err:
        check_limits(req, Limits(max_map_points=n - 1))
    assert err.value.field == "scene.map" and "max_map_points" in str(err.value)


def _first_scene(kind: str, path: Path) -> dict:
    """The first scene the fit would read from `path`; for a recording too short for that (the
    1 s MONA scenarios), its first file at mid-time, seen from an obstacle present then."""
    from service.occupancy.prior_fit import recording_views
    from service.occupancy.readers.commonroad import read_commonroad
    from service.occupancy.readers.recording import present_ids

    view = next(iter(recording_views(path, limit=1, with_map=True)), None)
    if view is None:
        rec = read_commonroad(sorted(path.glob("*.xml"))[0])
        times = np.unique(np.concatenate([t.t_s for t in rec.tracks]))
        t0 = float(times[len(times) // 2])
        view = (rec, t0, present_ids(rec, t0)[0])
    rec, t0, ego = view
    return {"scene": to_scene(rec, t0, ego).model_dump(mode="json", exclude_none=True)}


REAL = default_data_dir()
RECORDINGS = (
    [("scenarionet", p) for p in sorted((REAL / "holdout" / "realworld").glob("*.pkl"))]
    + [("commonroad", d) for d in sorted((REAL / "real" / "commonroad").iterdir()) if d.is_dir()]
    + [("ethucy", REAL / "real" / "eth-ucy"), ("argoverse1", REAL / "real" / "argoverse1")]
    + [("av2", REAL / "av2" / "austin-0a1e6f0a")]
)


@pytest.mark.parametrize(("kind", "path"), RECORDINGS, ids=[f"{k}-{p.name}" for k, p in RECORDINGS])
def test_every_kind_of_recording_loads_through_heatmaps(http: httpx.Client, kind: str, path: Path) -> None:
    body = _first_scene(kind, path)
    r = http.post("/heatmaps", json=body)
    assert r.status_code == 200, r.text
    assert np.isfinite(HeatmapsResponse.model_validate(r.json()).array()).all()


def test_the_learned_model_reads_the_resampled_waymo_map(waymo_body: dict) -> None:
    """The encoder's polyline features on the admitted (resampled) map: finite heatmaps."""
    from service.api.model_loader import load_model

    req = admit_map(HeatmapsRequest.model_validate(waymo_body))
    engine = load_model("production").engine
    pred = engine.predict([req.scene], "learned")[0]
    assert np.isfinite(pred.array).all() and pred.array.shape == (6, 192, 192)
