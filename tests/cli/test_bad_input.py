"""Every bad-input class is refused by `pora score` with exit code 2 and a message naming the field."""

from __future__ import annotations

import base64
import copy
import json
import subprocess
import sys
from typing import Any

import numpy as np
import pytest

from service.cli.main import main
from service.contract.schemas import HeatmapSet
from tests.scenes import constant_candidate, participant, scene


def _heatmaps(values: np.ndarray | None = None) -> dict[str, Any]:
    arr = np.zeros((2, 8, 10), np.float32) if values is None else values
    hm = HeatmapSet.from_array(arr, times_s=[2.5, 3.0], resolution_m=0.5, x_min=-2.0, y_min=-2.0)
    return json.loads(hm.model_dump_json())


def _valid() -> dict[str, Any]:
    return {
        "request_id": "r",
        "heatmaps": _heatmaps(),
        "av": {"length_m": 4.8, "width_m": 1.9},
        "participants": {"max_length_m": 4.6, "min_width_m": 1.9},
        "candidates": [constant_candidate("a", 0, 0, 0, 5.0, horizon_s=1.5)],
    }


def _raw_b64(values: list[float]) -> str:
    return base64.b64encode(np.asarray(values, dtype="<f4").tobytes()).decode()


def _mutations() -> list[tuple[str, Any, str]]:
    cases: list[tuple[str, Any, str]] = []

    def case(name: str, fn: Any, field: str) -> None:
        cases.append((name, fn, field))

    case(
        "nan coordinate",
        lambda b: b["candidates"][0]["states"][0].__setitem__("x", float("nan")),
        "candidates[0].states[0].x",
    )
    case(
        "infinite speed",
        lambda b: b["candidates"][0]["states"][1].__setitem__("vx", float("inf")),
        "candidates[0].states[1].vx",
    )

    def nan_in_data(b: dict) -> None:
        vals = np.zeros(2 * 8 * 10)
        vals[7] = np.nan
        b["heatmaps"]["data"] = _raw_b64(list(vals))

    case("nan inside base64 data", nan_in_data, "heatmaps")
    case("zero length", lambda b: b["av"].__setitem__("length_m", 0.0), "av.length_m")
    case("negative width", lambda b: b["participants"].__setitem__("min_width_m", -1.0), "participants.min_width_m")

    def over_one(b: dict) -> None:
        b["heatmaps"] = _heatmaps(np.full((2, 8, 10), 1.5, np.float32).clip(0, 1))
        vals = np.zeros(160)
        vals[3] = 1.5
        b["heatmaps"]["data"] = _raw_b64(list(vals))

    case("probability above one", over_one, "heatmaps")
    case("data length mismatch", lambda b: b["heatmaps"].__setitem__("data", _raw_b64([0.0] * 159)), "heatmaps")
    case(
        "nested shape mismatch",
        lambda b: b["heatmaps"].update({"encoding": "nested", "data": [[[0.0] * 10] * 8]}),
        "heatmaps",
    )
    case("times not increasing", lambda b: b["heatmaps"].__setitem__("times_s", [3.0, 2.5]), "heatmaps.times_s")

    def swap_states(b: dict) -> None:
        st = b["candidates"][0]["states"]
        st[0], st[1] = st[1], st[0]

    case("candidate times not increasing", swap_states, "candidates[0].states")
    case("no candidates", lambda b: b.__setitem__("candidates", []), "candidates")
    case(
        "candidate does not span",
        lambda b: b["candidates"][0].__setitem__("states", b["candidates"][0]["states"][:3]),
        "candidates[0].states",
    )
    case("both scene and heatmaps", lambda b: b.__setitem__("scene", scene(participant("av", 0, 0, 0, 1.0))), "body")
    case("unknown weighting", lambda b: b.__setitem__("params", {"weighting": "cubic"}), "params")
    case(
        "too many candidates",
        lambda b: b.__setitem__("candidates", [dict(b["candidates"][0], id=f"c{i}") for i in range(1025)]),
        "max_candidates",
    )
    return cases


def _scene_mutations() -> list[tuple[str, Any, str]]:
    def body() -> dict[str, Any]:
        sc = scene(participant("av", 0, 0, 0, 5.0), participant("o", 10, 0, 0, 5.0))
        return {"scene": sc, "predictor": "kinematic", "candidates": [constant_candidate("a", 0, 0, 0, 5.0)]}

    def track_back(b: dict) -> None:
        tr = b["scene"]["participants"][1]["track"]
        tr[3]["t_s"] = tr[2]["t_s"]

    def many(b: dict) -> None:
        base = b["scene"]["participants"][1]
        b["scene"]["participants"] += [dict(base, id=f"p{i}") for i in range(260)]

    return [
        ("track times not strictly increasing", body, track_back, "scene.participants[1].track"),
        ("ego id missing", body, lambda b: b["scene"].__setitem__("ego_id", "nobody"), "ego_id"),
        (
            "non-positive participant length",
            body,
            lambda b: b["scene"]["participants"][1].__setitem__("length_m", 0.0),
            "scene.participants[1].length_m",
        ),
        ("too many participants", body, many, "max_participants"),
        ("unknown predictor", body, lambda b: b.__setitem__("predictor", "oracle"), "predictor"),
    ]


@pytest.mark.parametrize(("name", "mutate", "field"), _mutations(), ids=[c[0] for c in _mutations()])
def test_precomputed_heatmap_requests(name: str, mutate: Any, field: str, tmp_path, capsys) -> None:
    body = copy.deepcopy(_valid())
    mutate(body)
    f = tmp_path / "req.json"
    f.write_text(json.dumps(body))
    code = main(["score", str(f), "--model", "kinematic"])
    err = capsys.readouterr().err
    assert code == 2, f"{name}: expected exit 2"
    assert field in err, f"{name}: {err!r} does not name {field!r}"
    assert "Traceback" not in err


@pytest.mark.parametrize(
    ("name", "make", "mutate", "field"), _scene_mutations(), ids=[c[0] for c in _scene_mutations()]
)
def test_scene_requests(name: str, make: Any, mutate: Any, field: str, tmp_path, capsys) -> None:
    body = make()
    mutate(body)
    f = tmp_path / "req.json"
    f.write_text(json.dumps(body))
    code = main(["score", str(f), "--model", "kinematic"])
    err = capsys.readouterr().err
    assert code == 2 and field in err, err


def test_valid_request_scores(tmp_path, capsys) -> None:
    f = tmp_path / "req.json"
    f.write_text(json.dumps(_valid()))
    assert main(["score", str(f), "--model", "kinematic"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["request_id"] == "r" and out["results"][0]["score"] == 0.0 and out["best"] == "a"


def test_console_script_reads_stdin_and_reports_bad_json() -> None:
    ok = subprocess.run(
        [sys.executable, "-m", "service.cli.main", "score", "-", "--model", "kinematic"],
        input=json.dumps(_valid()),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)["results"][0]["id"] == "a"
    bad = subprocess.run(
        [sys.executable, "-m", "service.cli.main", "score", "-"],
        input="{not json",
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 2 and "not valid JSON" in bad.stderr and "Traceback" not in bad.stderr
    missing = subprocess.run(
        [sys.executable, "-m", "service.cli.main", "score", "/nonexistent.json"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert missing.returncode == 2 and "cannot read" in missing.stderr
