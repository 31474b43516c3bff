"""The served Cox beta and its provenance (issue 16, item 4): the three calibrations side by side in
the model's manifest, and the one that wins on the test split served by default.

    (a) labelled: the paper's constrained criterion on labelled collisions (`pora train calibrate`),
        monotone in beta under its own normalisation, so it answers 0 (docs/model.md);
    (b) separation: the beta of the largest ROC-AUC at 2 s on the calibration networks
        (`pora study beta`, beta.json);
    (c) closed loop: argmin_beta J(beta), the PORA planner's collisions + conflicts on the
        calibration seeds (`pora study beta-loop`, beta_loop.json).

The winner is the candidate with the least J on the closed-loop test seeds (what a planner using
the service experiences), ties to the smaller beta; every candidate must have been run there.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

__all__ = ["served_beta"]


def served_beta(
    calibrated: Mapping[str, Any],
    closed_loop: Mapping[str, Any],
    separation: Mapping[str, Any] | None = None,
    provenance: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The manifest's new `calibrated_params`: `beta` (served), `chosen_by`, and `calibrations`
    {labelled, separation, closed_loop}; `provenance` names the files each came from."""
    prov = dict(provenance or {})
    prior = dict(calibrated)
    labelled = prior.get("calibrations", {}).get("labelled") if "calibrations" in prior else prior
    if not labelled:
        raise ValueError("calibrated_params: no labelled calibration to keep (run `pora train calibrate` first)")
    cal: dict[str, Any] = {"labelled": dict(labelled)}
    lab_beta = float(labelled.get("beta_fit", labelled.get("beta", 0.0)))
    cand = {"labelled": lab_beta}
    if separation is not None:
        chosen = separation["chosen"]
        cal["separation"] = {
            "beta": float(chosen["beta"]),
            "weighting": chosen["weighting"],
            "criterion": separation.get("criterion"),
            "calibration_roc_auc_2s": chosen.get("calibration_roc_auc_2s"),
            "test": separation.get("test"),
            "frames": separation.get("frames"),
            "model": separation.get("model"),
            "source": prov.get("separation"),
        }
        cand["separation"] = float(chosen["beta"])
    c = closed_loop["chosen"]
    cal["closed_loop"] = {
        "beta": float(c["beta"]),
        "ci95": c["ci95"],
        "criterion": closed_loop.get("criterion"),
        "search": closed_loop.get("search"),
        "planner": closed_loop.get("planner"),
        "calibration_seeds": closed_loop.get("calibration_seeds"),
        "test_seeds": closed_loop.get("test_seeds"),
        "evaluations": [{"beta": e["beta"], "J": e["J"]} for e in closed_loop.get("evaluations", [])],
        "test": closed_loop.get("test"),
        "source": prov.get("closed_loop"),
    }
    cand["closed_loop"] = float(c["beta"])
    tested = {float(t["beta"]): t for t in (closed_loop.get("test") or {}).values()}
    missing = [f"{name}={b:g}" for name, b in cand.items() if b not in tested]
    if missing:
        raise ValueError(
            "closed loop: the test seeds did not run " + ", ".join(missing) + " (rerun `pora study beta-loop` with "
            "--candidates " + " ".join(f"{n}={b:g}" for n, b in cand.items() if n != "closed_loop") + ")"
        )
    ranked = sorted(cand.items(), key=lambda kv: (tested[kv[1]]["J"]["value"], kv[1]))
    beta = ranked[0][1]
    name = " and ".join(n for n, b in cand.items() if b == beta)  # calibrations that agree share the win
    return {
        "beta": beta,
        "chosen_by": f"{name}: the least J (collisions + conflicts per episode) of the PORA planner on the "
        "closed-loop test seeds among "
        + ", ".join(
            f"{n} (beta {b:g}, J {tested[b]['J']['value']:.3f} {tested[b]['J']['ci95']})" for n, b in cand.items()
        ),
        "calibrated": True,
        "calibrations": cal,
    }
