"""`pora train evaluate`: every predictor side by side per set and waypoint, on an Argoverse 2
layout set and on a recordings folder; the figures are those of `evaluate_predictors` and of
`prior_eval.score`, not recomputed another way."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from service.cli.main import main
from service.occupancy.fitted_prior import FittedPriorParams, FittedPriorPredictor
from service.occupancy.kinematic import KinematicPredictor
from service.occupancy.prior_eval import ConstantVelocityFootprint
from service.training.evaluate import evaluate_predictors
from service.training.evaluation_report import METRICS, format_markdown
from sim_client.scenarios import default_data_dir
from tests.occupancy.test_fitted_prior import _params

FIXTURES = Path(__file__).parent.parent / "occupancy" / "fixtures"


def test_evaluate_prints_every_predictor_and_metric(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    prior = tmp_path / "prior.json"
    params = _params(np.random.default_rng(0))
    params.save(prior)
    rec = tmp_path / "commonroad"
    rec.mkdir()
    shutil.copy(default_data_dir() / "real" / "commonroad" / "commonroad-io" / "USA_US101-4_1_T-1.xml", rec)
    out = tmp_path / "res.json"
    sets = ["--data", str(FIXTURES / "heldout-mini"), "--recordings", str(rec)]
    flags = ["--prior", str(prior), *sets, "--limit", "2", "--json", str(out), "--quiet"]
    rc = main(["train", "evaluate", "--model", "production", *flags])
    assert rc == 0
    text = capsys.readouterr().out
    for name in ("learned", "fitted-prior", "kinematic", "cv-footprint"):
        assert name in text
    for m in METRICS:
        assert m in text
    res = json.loads(out.read_text())
    assert set(res["sets"]) == {"heldout-mini", "commonroad"}
    cr = res["sets"]["commonroad"]
    assert cr["scenes"] == 2 and cr["kind"] == "recordings"
    # every set carries its bootstrap over clusters of overlapping scenes, with item 7's comparisons paired:
    # the two heldout-mini samples (one run, 16 s apart) are two clusters; the two CommonRoad scenes
    # (t0 1 s and 2 s of one recording) overlap, one cluster, so no interval
    assert "bootstrap intervals over 2 scenes in 2 clusters" in text
    b = res["sets"]["heldout-mini"]["bootstrap"]
    assert b["scenes"] == 2 and b["groups"] == 2 and b["n_boot"] == 1000
    assert set(b["differences"]) == {"learned - fitted-prior", "learned - cv-footprint", "fitted-prior - kinematic"}
    for p, iv in b["intervals"].items():
        lo, hi = iv["pr_auc"]["mean"]
        assert lo - 1e-12 <= res["sets"]["heldout-mini"]["predictors"][p]["mean"]["pr_auc"] <= hi + 1e-12
    assert cr["bootstrap"]["groups"] == 1 and cr["bootstrap"]["intervals"] == {}
    assert "2 scene(s) in 1 cluster(s): no bootstrap interval" in text
    md = format_markdown(res)
    assert "| heldout-mini (2 / 2) | pr_auc |" in md and "| commonroad (2 / 1) | soft_iou |" in md
    assert md.count("| heldout-mini | ") == 6  # three comparisons x two metrics, each with a verdict
    # the Argoverse 2 set's figures are evaluate_predictors' own
    ref = evaluate_predictors(
        {
            "fitted-prior": FittedPriorPredictor(FittedPriorParams.load(prior)),
            "kinematic": KinematicPredictor(),
            "cv-footprint": ConstantVelocityFootprint(),
        },
        [FIXTURES / "heldout-mini"],
        limit=2,
        progress=False,
    )["datasets"]["heldout-mini"]["predictors"]
    got = res["sets"]["heldout-mini"]["predictors"]
    for p in ref:
        assert got[p]["mean"]["pr_auc"] == pytest.approx(ref[p]["mean"]["pr_auc"], rel=1e-12)
        assert got[p]["per_step"]["brier"] == pytest.approx(ref[p]["per_step"]["brier"], rel=1e-12)


def test_evaluate_without_sets_is_bad_input(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train", "evaluate", "--prior", "none"]) == 2
    assert "--data" in capsys.readouterr().err
    mini = str(FIXTURES / "heldout-mini")
    assert main(["train", "evaluate", "--prior", "none", "--data", mini, "--bootstrap", "1"]) == 2
    assert "--bootstrap" in capsys.readouterr().err
