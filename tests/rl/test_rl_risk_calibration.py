"""Each metric's risk weight, calibrated on SUMO's driver (sim_client.risk_calibration)."""

from __future__ import annotations

import json

import pytest

from sim_client.env import METRICS
from sim_client.risk_calibration import CalibrationInputs, calibrated_gammas, risk_weights


def test_risk_weights_make_every_metric_cost_the_same_share_on_average_over_scenarios() -> None:
    per = [(10.0, {"a": 5.0, "b": 1.0}), (100.0, {"a": 10.0, "b": 1.0})]
    g = risk_weights(0.25, per)
    # a: ratios 0.5 and 0.1, mean 0.3; b: 0.1 and 0.01, mean 0.055.
    assert g == pytest.approx({"a": 0.25 / 0.3, "b": 0.25 / 0.055}, rel=1e-12)
    for m in ("a", "b"):
        assert sum(g[m] * sums[m] / pay for pay, sums in per) / len(per) == pytest.approx(0.25, rel=1e-12)
    with pytest.raises(ValueError, match="no risk from b"):
        risk_weights(0.25, [(10.0, {"a": 1.0, "b": 0.0})])
    with pytest.raises(ValueError, match="paid no progress"):
        risk_weights(0.25, [(0.0, {"a": 1.0})])
    with pytest.raises(ValueError, match="risk share"):
        risk_weights(0.0, per)


@pytest.mark.timeout(600)
def test_the_calibration_measures_sumo_s_driver_once_and_refuses_other_inputs(server, catalogue, tmp_path) -> None:
    """A real calibration: SUMO's driver on the urban scenario through the server; the saved gammas are
    risk_weights of the saved episodes, the second call reads them, other inputs are refused."""
    inputs = CalibrationInputs(
        share=0.25,
        scenarios=(str(catalogue["gen-signalised-4way"]),),
        level="free",
        episodes=1,
        seed=1000,
        warmup_s=60.0,
        max_episode_s=None,
    )
    path = tmp_path / "risk_calibration.json"
    g = calibrated_gammas(inputs, path, server.url, log=lambda _m: None)
    saved = json.loads(path.read_text())
    (row,) = saved["episodes"]
    assert row["arrived"] == 1 and row["progress_pay"] > 10.0
    assert g == pytest.approx(risk_weights(0.25, [(row["progress_pay"], {m: row[f"risk_{m}"] for m in METRICS})]))
    assert set(g) == set(METRICS) and all(v > 0 for v in g.values())
    mtime = path.stat().st_mtime_ns
    assert calibrated_gammas(inputs, path, server.url, metrics=("ttc2",), log=lambda _m: None) == {"ttc2": g["ttc2"]}
    assert path.stat().st_mtime_ns == mtime
    other = CalibrationInputs(**{**inputs.__dict__, "share": 0.5})
    with pytest.raises(ValueError, match="a risk calibration of other inputs"):
        calibrated_gammas(other, path, server.url, log=lambda _m: None)
