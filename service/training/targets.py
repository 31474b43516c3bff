"""Issue 15's item 7 targets, checked on measured figures (benchmarks, not timed tests).

* on every evaluation set, mean PR-AUC and soft-IoU: the learned model beats the fitted prior and
  the constant-velocity footprint, and the fitted prior beats today's kinematic predictor;
* on the real recordings, the learned model's PR-AUC >= 0.80 and soft-IoU >= 0.50 at 3 s;
* a stopped participant's centre occupancy >= 0.8 through 3 s (`stopped_car_centre`);
* a non-drivable share <= 0.1 % (on sets whose maps have drivable areas);
* encoder + decoder within 1.3x of pora-occupancy/1's time in the same `pora bench model` run.

`check_targets` returns every check with its figures and `met` (all of them); a target that was
not measured counts as not met. A "beats" check is met on the pooled figures, as the issue states
it; where the evaluation carries a bootstrap (`pora train evaluate`), the check also carries the
paired 95 % interval of the difference and `separated` (its lower end above 0), so a win inside
the noise is visible as one.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from service.contract.schemas import Scene
from service.occupancy.grid import GridSpec
from service.occupancy.predictor import Predictor

__all__ = ["REAL_3S", "check_targets", "stopped_car_centre", "stopped_car_scene"]

REAL_3S = {"pr_auc": 0.80, "soft_iou": 0.50}
STOPPED_MIN = 0.8
NON_DRIVABLE_MAX = 0.001
SPEED_RATIO_MAX = 1.3
TIMES_S = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0)


def stopped_car_scene(ahead_m: float = 20.0) -> Scene:
    """An AV standing still and a car standing `ahead_m` ahead of it: 20 states at one place, speed 0."""
    ego = [{"t_s": 0.1 * i, "x": 0.0, "y": 0.0, "heading": 0.0, "vx": 0.0, "vy": 0.0} for i in range(20)]
    car = [{"t_s": 0.1 * i, "x": ahead_m, "y": 0.0, "heading": 0.0, "vx": 0.0, "vy": 0.0} for i in range(20)]
    return Scene(ego_id="av", participants=[{"id": "av", "track": ego}, {"id": "c", "track": car}])  # type: ignore[list-item]


def stopped_car_centre(predictor: Predictor, ahead_m: float = 20.0) -> list[float]:
    """The stopped car's centre-cell occupancy at 0.5 ... 3 s under `predictor`."""
    g = GridSpec()
    h = predictor.predict([stopped_car_scene(ahead_m)], g, TIMES_S)[0]
    row = int((0.0 - g.y_min) / g.resolution_m)
    col = int((ahead_m - g.x_min) / g.resolution_m)
    return [float(v) for v in h[:, row, col]]


def _mean(s: Mapping[str, Any], pred: str, metric: str) -> float:
    return float(s["predictors"][pred]["mean"][metric])


def _paired(s: Mapping[str, Any], pair: str, metric: str) -> dict[str, Any]:
    """The set's paired bootstrap interval of `pair`'s mean difference, if it has one."""
    d = s.get("bootstrap", {}).get("differences", {}).get(pair, {}).get(metric)
    if d is None:
        return {}
    lo, hi = d["mean"]
    return {"difference_interval": [lo, hi], "separated": bool(lo > 0)}


def check_targets(
    evaluation: Mapping[str, Any],
    real_sets: Sequence[str],
    stopped: Sequence[float] | None,
    speed_ratio: float | None,
    learned: str = "learned",
) -> dict[str, Any]:
    """Every item-7 check on `evaluation` (`evaluate_sets`' result) and the two measured figures."""
    checks: list[dict[str, Any]] = []

    def add(name: str, ok: bool, **figures: Any) -> None:
        checks.append({"check": name, "ok": bool(ok), **figures})

    for name, s in evaluation["sets"].items():
        for metric in ("pr_auc", "soft_iou"):
            lv, fp, cv, kin = (_mean(s, p, metric) for p in (learned, "fitted-prior", "cv-footprint", "kinematic"))
            add(
                f"{name}: learned > fitted prior, {metric}",
                lv > fp,
                learned=lv,
                fitted_prior=fp,
                **_paired(s, f"{learned} - fitted-prior", metric),
            )
            add(
                f"{name}: learned > constant velocity, {metric}",
                lv > cv,
                learned=lv,
                cv_footprint=cv,
                **_paired(s, f"{learned} - cv-footprint", metric),
            )
            add(
                f"{name}: fitted prior > kinematic, {metric}",
                fp > kin,
                fitted_prior=fp,
                kinematic=kin,
                **_paired(s, "fitted-prior - kinematic", metric),
            )
        nd = _mean(s, learned, "non_drivable_share")
        if math.isfinite(nd):
            add(f"{name}: non-drivable share <= 0.1 %", nd <= NON_DRIVABLE_MAX, learned=nd)
        if name in real_sets:
            for metric, floor in REAL_3S.items():
                v = float(s["predictors"][learned]["per_step"][metric][-1])
                add(f"{name}: {metric} at 3 s >= {floor}", v >= floor, learned=v)
    add(
        "stopped car centre occupancy >= 0.8 through 3 s",
        stopped is not None and bool(np.min(stopped) >= STOPPED_MIN),
        learned=list(stopped) if stopped is not None else None,
    )
    add(
        "encoder + decoder within 1.3x of pora-occupancy/1 (same bench run)",
        speed_ratio is not None and speed_ratio <= SPEED_RATIO_MAX,
        ratio=speed_ratio,
    )
    failed = [c["check"] for c in checks if not c["ok"]]
    return {"met": not failed, "checks": checks, "failed": failed}
