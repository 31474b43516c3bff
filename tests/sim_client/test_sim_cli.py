"""`pora sim ...` end to end: good input works, bad input exits 2 with a clear message on stderr."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from service.cli.main import main
from service.occupancy.ground_truth import load_sample
from sim_client.netgen import sumo_binary
from sim_client.scenarios import Scenario


def _exit_code(argv: list[str]) -> int:
    try:
        return main(argv)
    except SystemExit as exc:  # argparse errors
        return int(exc.code or 0)


def test_scenarios_and_dataset_commands(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cat = tmp_path / "cat"
    assert _exit_code(["sim", "scenarios", "--out", str(cat), "--only", "gen-t-junction", "--duration", "200"]) == 0
    meta = json.loads((cat / "gen-t-junction" / "scenario.json").read_text())
    assert meta["holdout"] is False and meta["network"]["junctions"] >= 4
    ds = tmp_path / "ds"
    code = _exit_code(
        [
            "sim",
            "dataset",
            "--scenarios",
            str(cat),
            "--out",
            str(ds),
            "--samples",
            "3",
            "--levels",
            "free",
            "--workers",
            "1",
            "--quiet",
        ]
    )
    assert code == 0
    manifest = json.loads((ds / "manifest.json").read_text())
    assert manifest["samples_total"] == 3 and manifest["counts"] == {"gen-t-junction": {"free": 3}}
    assert "3 samples" in capsys.readouterr().out


@pytest.mark.parametrize(
    "argv, message",
    [
        (["sim", "dataset", "--scenarios", "/nonexistent", "--out", "/tmp/x", "--samples", "3"], "no such folder"),
        (["sim", "dataset", "--scenarios", ".", "--out", "/tmp/x", "--samples", "0"], "positive integer"),
        (
            ["sim", "dataset", "--scenarios", ".", "--out", "/tmp/x", "--samples", "2", "--levels", "rush"],
            "levels must be",
        ),
        (["sim", "scenarios", "--out", "/tmp/x", "--osm", "/nonexistent.osm"], "no such file"),
        (["sim", "sumo2argo", "--net", "/nonexistent.net.xml", "--fcd", "f.xml", "--out", "/tmp/x"], "no such file"),
    ],
)
def test_bad_input_exits_2(argv: list[str], message: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert _exit_code(argv) == 2
    assert message in capsys.readouterr().err


def test_holdout_data_never_enters_a_training_catalogue(
    data_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    holdout_osm = sorted((data_dir / "holdout" / "osm").glob("*.osm"))[0]
    assert _exit_code(["sim", "scenarios", "--out", str(tmp_path), "--osm", str(holdout_osm)]) == 2
    assert "holdout" in capsys.readouterr().err
    assert _exit_code(["sim", "scenarios", "--out", str(tmp_path), "--holdout", "--osm", str(holdout_osm)]) == 2


def test_sumo2argo_converts_fcd(
    catalogue: dict[str, Scenario], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    scen = catalogue["gen-priority-4way"]
    fcd = tmp_path / "fcd.xml"
    subprocess.run(
        [
            sumo_binary("sumo"),
            "-n",
            str(scen.net_file),
            "-r",
            str(scen.route_file("congested")),
            "--end",
            "40",
            "--step-length",
            "0.1",
            "--fcd-output",
            str(fcd),
            "--no-step-log",
            "true",
            "--seed",
            "1",
        ],
        check=True,
        capture_output=True,
    )
    out = tmp_path / "argo"
    assert (
        _exit_code(
            [
                "sim",
                "sumo2argo",
                "--net",
                str(scen.net_file),
                "--fcd",
                str(fcd),
                "--out",
                str(out),
                "--window",
                "11",
                "--stride",
                "5",
                "--routes",
                str(scen.route_file("congested")),
            ]
        )
        == 0
    )
    index = json.loads((out / "sumo2argo.json").read_text())
    assert len(index["samples"]) >= 4
    scene, heat, _mask = load_sample(out / index["samples"][-1]["id"])
    assert scene.ego_id == "AV" and heat.shape == (6, 192, 192)
    lengths = {p.length_m for p in scene.participants}
    # the route file's vTypes: cars, truck, bus, motorcycle, bicycle, walker
    assert lengths <= {4.5, 4.6, 4.4, 10.0, 12.0, 2.2, 1.8, 0.6}
    # a 1 s FCD period is refused with the reason
    coarse = tmp_path / "coarse.xml"
    subprocess.run(
        [
            sumo_binary("sumo"),
            "-n",
            str(scen.net_file),
            "-r",
            str(scen.route_file("free")),
            "--end",
            "20",
            "--step-length",
            "1",
            "--fcd-output",
            str(coarse),
            "--no-step-log",
            "true",
        ],
        check=True,
        capture_output=True,
    )
    capsys.readouterr()
    assert (
        _exit_code(
            ["sim", "sumo2argo", "--net", str(scen.net_file), "--fcd", str(coarse), "--out", str(tmp_path / "c")]
        )
        == 2
    )
    assert "0.1 s" in capsys.readouterr().err
