"""The model store: add, verify, promote, load as the served Engine; a tampered model is refused."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from model_store.store import ModelRefused, ModelStore
from service.api.model_loader import load_model
from service.cli.main import main
from service.occupancy.kinematic import KinematicPredictor
from service.occupancy.learned import LearnedPredictor
from service.occupancy.networks import ModelConfig, OccupancyNet
from service.occupancy.stored import load_predictor

REPO = Path(__file__).resolve().parents[2]


def _add(store: ModelStore, version: str = "1", beta: float = 2.5) -> None:
    torch.manual_seed(0)
    cfg = ModelConfig()
    net = OccupancyNet(cfg)
    store.add(
        "tiny",
        version,
        net.state_dict(),
        {
            "architecture": {"kind": "occupancy-net", "config": cfg.to_dict()},
            "evaluation": {"passes": True, "summary": {}},
            "calibrated_params": {"beta": beta, "calibrated": True},
        },
    )


def test_add_verify_promote_and_load(tmp_path: Path) -> None:
    store = ModelStore(tmp_path)
    _add(store)
    assert store.models() == ["tiny/1"]
    assert store.verify("tiny/1").ok
    assert store.promote("tiny/1") == "tiny/1"
    assert json.loads((tmp_path / "aliases.json").read_text()) == {"production": "tiny/1"}
    m = store.manifest("production")
    assert m["weights_sha256"] and m["created_at"] and m["name"] == "tiny"
    loaded = load_model("production", tmp_path)
    engine = loaded.engine
    assert engine.default == "learned" and engine.default_beta == 2.5
    assert isinstance(engine.predictor(None), LearnedPredictor)
    assert isinstance(engine.predictor("kinematic"), KinematicPredictor)
    assert engine.model_info().name == "tiny"
    assert loaded.source == "model_store" and loaded.manifest["version"] == "1"
    with pytest.raises(FileExistsError):
        _add(store)


def test_tampered_weights_are_refused(tmp_path: Path) -> None:
    store = ModelStore(tmp_path)
    _add(store)
    w = tmp_path / "tiny" / "1" / "weights.safetensors"
    data = bytearray(w.read_bytes())
    data[-5] ^= 0xFF  # one flipped byte inside a tensor
    w.write_bytes(bytes(data))
    res = store.verify("tiny/1")
    assert not res.ok and "does not match" in res.message
    with pytest.raises(ModelRefused):
        load_predictor("tiny/1", root=tmp_path)
    with pytest.raises(ModelRefused):
        load_model("tiny/1", tmp_path)
    with pytest.raises(ModelRefused):
        store.promote("tiny/1")
    assert main(["models", "--store", str(tmp_path), "verify"]) == 1


def test_offline_commands_refuse_a_tampered_model_in_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    store = ModelStore(tmp_path)
    _add(store)
    w = tmp_path / "tiny" / "1" / "weights.safetensors"
    data = bytearray(w.read_bytes())
    data[-5] ^= 0xFF
    w.write_bytes(bytes(data))
    monkeypatch.setenv("PORA_MODEL_STORE", str(tmp_path))
    capsys.readouterr()
    assert main(["heatmaps", str(REPO / "docs" / "examples" / "scene.json"), "--model", "tiny/1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("pora heatmaps: error: cannot load model 'tiny/1'") and "does not match" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_empty_store_falls_back_to_kinematic(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level("WARNING", logger="pora.models"):
        loaded = load_model("production", tmp_path / "empty")
    assert loaded.engine.default == "kinematic" and loaded.source == "fallback"
    assert "empty" in caplog.text


def test_missing_model_is_an_error_not_a_fallback(tmp_path: Path) -> None:
    store = ModelStore(tmp_path)
    _add(store)
    with pytest.raises(LookupError):
        load_model("tiny/2", tmp_path)
    with pytest.raises(LookupError):
        load_model("production", tmp_path)  # models exist but no production alias


def test_models_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    store = ModelStore(tmp_path)
    _add(store)
    _add(store, "2")
    assert main(["models", "--store", str(tmp_path), "verify"]) == 0
    assert main(["models", "--store", str(tmp_path), "promote", "tiny/2"]) == 0
    assert main(["models", "--store", str(tmp_path), "list"]) == 0
    out = capsys.readouterr().out
    assert "tiny/2" in out and "production" in out
    assert main(["models", "--store", str(tmp_path), "show", "production"]) == 0
    assert json.loads(capsys.readouterr().out)["version"] == "2"
