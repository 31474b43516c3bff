"""The fitted prior in the model store: the shipped pora-prior/1 keeps a stopped car in place
(issue 15's target), and a tampered prior is refused like a tampered network."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from model_store.store import ModelRefused
from service.occupancy.fitted_prior import FittedPriorParams, FittedPriorPredictor
from service.occupancy.grid import GridSpec
from service.occupancy.prior_store import load_prior, store_prior
from tests.occupancy.test_fitted_prior import TIMES, _params, _stopped_scene

# this checkout's store (tests/model_store shadows the model_store package's default root in pytest)
SHIPPED = Path(__file__).resolve().parents[2] / "model_store" / "models"


def test_a_stopped_car_stays_under_the_shipped_prior() -> None:
    """Issue 15's target: centre occupancy >= 0.8 through 3 s for a car standing still."""
    params = load_prior("pora-prior/1", root=SHIPPED)
    h = FittedPriorPredictor(params).predict([_stopped_scene()], GridSpec(), TIMES)[0]
    g = GridSpec()
    centre = h[:, int((0.0 - g.y_min) / g.resolution_m), int((22.0 - g.x_min) / g.resolution_m)]
    assert (centre >= 0.8).all(), centre


def test_params_round_trip_and_the_store_refuses_a_tampered_prior(tmp_path: Path) -> None:
    p = _params(np.random.default_rng(2))
    p.save(tmp_path / "p.json")
    q = FittedPriorParams.load(tmp_path / "p.json")
    assert q.digest() == p.digest()
    np.testing.assert_allclose(q.sigma_long, p.sigma_long, atol=5e-6)  # stored to 5 decimals
    store = tmp_path / "store"
    spec = store_prior(q, "prior-test/1", {"note": "test"}, root=store)
    assert load_prior(spec, root=store).digest() == q.digest()
    w = store / "prior-test" / "1" / "weights.safetensors"
    raw = bytearray(w.read_bytes())
    raw[-3] ^= 0xFF
    w.write_bytes(bytes(raw))
    with pytest.raises(ModelRefused):
        load_prior(spec, root=store)


def test_the_served_fitted_prior_keeps_a_stopped_car(tmp_path: Path) -> None:
    """Through the product: `pora heatmaps --predictor fitted-prior` on this checkout's store (the
    'prior' alias), in a subprocess so that the repository's model_store package is the one imported."""
    import json
    import os
    import subprocess
    import sys

    from service.contract.schemas import HeatmapsResponse

    scene = tmp_path / "stopped.json"
    scene.write_text(_stopped_scene().model_dump_json())
    repo = Path(__file__).resolve().parents[2]
    out = subprocess.run(
        [sys.executable, "-m", "service.cli.main", "heatmaps", str(scene), "--predictor", "fitted-prior"],
        cwd=repo,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "PORA_MODEL_STORE": str(SHIPPED)},
        check=True,
    )
    resp = HeatmapsResponse.model_validate(json.loads(out.stdout))
    assert resp.model is not None and resp.model.name == "fitted-prior"
    g = GridSpec()
    h = resp.array()
    centre = h[:, int((0.0 - g.y_min) / g.resolution_m), int((22.0 - g.x_min) / g.resolution_m)]
    assert (centre >= 0.8).all(), centre
