"""`pora train evaluate`'s side-by-side report (issue 15, item 5): per evaluation set and per
waypoint, PR-AUC, soft-IoU, Brier, ECE and the non-drivable share of the learned model, the
fitted prior, today's kinematic predictor and the constant-velocity footprint.

Sets are Argoverse 2 layout datasets (`pora sim dataset`, the real Argoverse 2 sample; scored
by `training.evaluate.evaluate_predictors` as before) and recordings in any reader's format
(`service.occupancy.readers`: ScenarioNet, CommonRoad, ETH/UCY, Argoverse 1), scored by
`prior_eval` with the recorded footprints as ground truth. Every predictor goes through its
serving `predict`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from service.occupancy.grid import GridSpec
from service.occupancy.predictor import Predictor

__all__ = ["METRICS", "evaluate_sets", "format_tables"]

METRICS = ("pr_auc", "soft_iou", "brier", "ece", "non_drivable_share")


def evaluate_sets(
    predictors: Mapping[str, Predictor],
    datasets: Sequence[Path],
    recordings: Sequence[Path],
    limit: int | None = None,
    progress: bool = True,
    grid: GridSpec | None = None,
    plots: Path | None = None,
    validation_recordings: Sequence[Path] = (),
) -> dict[str, Any]:
    """{"sets": {name: {"kind", "scenes", "predictors": {p: MetricAccumulator.summary()}}}}.

    `plots`: the Argoverse 2 sets' pooled reliability diagram and example heatmaps (as before), and a
    reliability diagram per horizon for each recordings set. `validation_recordings`: recordings
    folders scored on their validation split only (`prior_fit._is_validation`, the recordings the
    fitted prior and pora-occupancy/2 were not trained on), as the set `<name>-validation`."""
    from tqdm import tqdm

    from service.occupancy.prior_eval import TIMES_S, recording_case, score
    from service.occupancy.prior_fit import _is_validation, recording_views
    from service.training.evaluate import evaluate_predictors

    g = grid or GridSpec()
    out: dict[str, Any] = {"times_s": list(TIMES_S), "sets": {}}
    if plots is not None:
        plots.mkdir(parents=True, exist_ok=True)
    if datasets:
        res = evaluate_predictors(
            predictors, datasets, grid=g, limit=limit, progress=progress, examples=3 if plots else 0
        )
        if plots is not None:
            from service.training.plots import example_heatmaps_png
            from service.training.plots import reliability_png as pooled_png

            pooled_png(res, plots / "reliability.png")
            example_heatmaps_png(res.pop("_examples"), plots / "example_heatmaps.png")
        for name, d in res["datasets"].items():
            out["sets"][name] = {"kind": "av2", "scenes": d["samples"], "predictors": d["predictors"]}
    jobs = [(Path(p), False) for p in recordings] + [(Path(p), True) for p in validation_recordings]
    for path, split in jobs:
        cases = []
        name = f"{path.name}-validation" if split else path.name
        views = recording_views(Path(path), limit=None, with_map=True)
        for rec, t0, ego in tqdm(views, desc=f"evaluate {name}", unit="scene", disable=not progress):
            if split and not _is_validation(rec.recording_id.split("@")[0]):
                continue
            try:
                cases.append(recording_case(rec, t0, ego, g))
            except ValueError:
                continue
            if limit is not None and len(cases) >= limit:
                break
        accs = score(cases, predictors, g)
        if plots is not None:
            from service.occupancy.prior_eval import reliability_png

            reliability_png(accs, plots / f"reliability-{name}.png", title=name)
        out["sets"][name] = {
            "kind": "recordings",
            "scenes": len(cases),
            "predictors": {n: a.summary() for n, a in accs.items()},
        }
    return out


def format_tables(res: Mapping[str, Any]) -> str:
    """One table per set: a row per (predictor, metric), a column per waypoint and the mean."""
    times = res["times_s"]
    lines = []
    for name, s in res["sets"].items():
        lines.append(f"\n{name} ({s['kind']}, {s['scenes']} scenes)")
        lines.append(f"  {'metric':20s} {'predictor':14s}" + "".join(f"{t:>9.1f}s" for t in times) + "      mean")
        for m in METRICS:
            for p, summ in s["predictors"].items():
                vals = [*summ["per_step"][m], summ["mean"][m]]
                fmt = (
                    "{:10.3f}"
                    if m in ("pr_auc", "soft_iou")
                    else "{:9.3f}%"
                    if m == "non_drivable_share"
                    else "{:10.5f}"
                )
                cells = "".join((fmt.format(100 * v) if m == "non_drivable_share" else fmt.format(v)) for v in vals)
                lines.append(f"  {m:20s} {p:14s}{cells}")
    return "\n".join(lines)
