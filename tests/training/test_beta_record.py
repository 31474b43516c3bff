"""The served beta's record: the three calibrations kept with their sources, the test split's winner served."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from model_store.store import ModelStore
from service.cli.main import main as pora
from service.training.beta_record import served_beta

LABELLED = {"beta": 0.0, "calibrated": True, "beta_fit": 0.0, "method": "labelled episodes"}


def _loop(chosen: float, test: dict[str, tuple[float, float]]) -> dict:
    return {
        "criterion": "J",
        "chosen": {"beta": chosen, "ci95": [0.0, 10.0]},
        "evaluations": [{"beta": 0.0, "J": {"value": 1.0, "ci95": [0.5, 1.5]}}],
        "test": {n: {"beta": b, "J": {"value": j, "ci95": [j - 0.1, j + 0.1]}} for n, (b, j) in test.items()},
    }


SEPARATION = {"chosen": {"beta": 10.0, "weighting": "linear", "calibration_roc_auc_2s": 0.95}, "test": {}}


def test_the_least_test_cost_is_served_and_every_calibration_is_kept() -> None:
    loop = _loop(3.82, {"labelled": (0.0, 0.9), "separation": (10.0, 0.7), "closed_loop": (3.82, 0.8)})
    got = served_beta(LABELLED, loop, SEPARATION, {"closed_loop": {"file": "x", "sha256": "0"}})
    assert got["beta"] == 10.0 and got["chosen_by"].startswith("separation")
    assert got["calibrations"]["labelled"] == LABELLED
    assert got["calibrations"]["closed_loop"]["beta"] == 3.82 and got["calibrations"]["closed_loop"]["source"]
    # Recording again keeps the labelled calibration (not the previous record) as (a).
    again = served_beta(got, loop, SEPARATION)
    assert again["calibrations"]["labelled"] == LABELLED
    # Ties go to the smaller beta; beta 0 is served when the data say so.
    tie = _loop(3.82, {"labelled": (0.0, 0.7), "separation": (10.0, 0.7), "closed_loop": (3.82, 0.7)})
    assert served_beta(LABELLED, tie, SEPARATION)["beta"] == 0.0
    agree = _loop(0.0, {"labelled": (0.0, 0.6), "separation": (10.0, 0.7)})
    assert served_beta(LABELLED, agree, SEPARATION)["chosen_by"].startswith("labelled and closed_loop:")
    # A candidate the test seeds did not run is refused, with the command that runs it.
    with pytest.raises(ValueError, match="separation=10"):
        served_beta(LABELLED, _loop(3.82, {"labelled": (0.0, 0.9), "closed_loop": (3.82, 0.8)}), SEPARATION)


def test_set_beta_writes_the_manifest_the_server_reads(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    store_dir = tmp_path / "store"
    shutil.copytree(Path("model_store/models"), store_dir)
    loop = _loop(3.82, {"labelled": (0.0, 0.9), "closed_loop": (3.82, 0.5)})
    (tmp_path / "beta_loop.json").write_text(json.dumps(loop))
    args = [
        "models",
        "--store",
        str(store_dir),
        "set-beta",
        "production",
        "--closed-loop",
        str(tmp_path / "beta_loop.json"),
    ]
    assert pora(args) == 0  # prints, writes nothing
    store = ModelStore(store_dir)
    before = store.manifest("production")["calibrated_params"]
    assert "calibrations" not in before or before["beta"] != 3.82
    assert pora([*args, "--write"]) == 0
    params = store.manifest("production")["calibrated_params"]
    assert params["beta"] == 3.82 and params["calibrations"]["closed_loop"]["source"]["sha256"]
    assert store.verify("production").ok  # the weights' hash is untouched
    from service.api.model_loader import load_model

    assert load_model("production", store=store_dir).engine.default_beta == 3.82
    assert pora([*args[:-1], str(tmp_path / "missing.json")]) == 2
    assert "--closed-loop" in capsys.readouterr().err
