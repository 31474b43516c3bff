"""The shipped default model: verifies, loads as production, is small, and reproduces its recorded figures."""

from __future__ import annotations

from pathlib import Path

import pytest

from model_store.store import ModelStore
from service.api.model_loader import load_model
from service.occupancy.learned import LearnedPredictor, model_grid
from service.occupancy.stored import load_predictor
from service.training.evaluate import evaluate_predictors

REPO = Path(__file__).resolve().parents[2]
STORE = ModelStore(REPO / "model_store" / "models")


def test_production_verifies_and_is_small() -> None:
    # A trained default model ships in the repository; its absence is a failure, never a skip.
    assert "production" in STORE.aliases(), "no production model in model_store/models"
    res = STORE.verify("production")
    assert res.ok, res.message
    m = STORE.manifest("production")
    assert m["weights_bytes"] <= 20 * 1024 * 1024
    assert m["evaluation"]["passes"] is True
    for ds, v in m["evaluation"]["verdict"].items():
        assert v["beats"] and v["non_drivable_ok"], ds


def test_production_is_the_served_default() -> None:
    engine = load_model("production", STORE.root).engine
    assert engine.default == "learned" and "kinematic" in engine.predictors
    assert engine.default_beta == STORE.manifest("production")["calibrated_params"]["beta"]


def test_reproduces_its_recorded_check_set_metrics() -> None:
    m = STORE.manifest("production")
    check = m["check_set"]
    pred = load_predictor("production", root=STORE.root)
    assert isinstance(pred, LearnedPredictor)
    cfg = pred.cfg
    res = evaluate_predictors(
        {"learned": pred},
        [REPO / check["path"]],
        cfg.steps,
        cfg.dt_s,
        model_grid(cfg),
        cfg.features.history_steps,
        progress=False,
    )
    got = next(iter(res["datasets"].values()))
    assert got["samples"] == check["samples"]
    for k, v in check["mean"].items():
        assert got["predictors"]["learned"]["mean"][k] == pytest.approx(v, rel=1e-3, abs=1e-4), k


@pytest.mark.parametrize("spec", ["pora-occupancy/2", "pora-occupancy/3", "pora-occupancy/4"])
def test_a_gated_candidate_verifies_reproduces_its_stopped_car_and_is_production_only_if_it_met_item_7(
    spec: str,
) -> None:
    """pora-occupancy/2, /3, /4 (issue 15): stored with the fitted prior and item-7 verdict; production only if met."""
    from service.training.targets import stopped_car_centre

    assert spec in STORE.models()
    assert STORE.verify(spec).ok
    m = STORE.manifest(spec)
    assert m["prior"]["spec"] == "pora-prior/1" and m["architecture"]["config"]["gate"] is True
    pred = load_predictor(spec, root=STORE.root)
    got = stopped_car_centre(pred)
    assert got == pytest.approx(m["evaluation"]["stopped_car_centre"], abs=1e-5)
    assert m["evaluation"]["passes"] == m["targets"]["met"]
    if STORE.aliases().get("production") == spec:
        assert m["targets"]["met"] and not m["targets"]["failed"]
