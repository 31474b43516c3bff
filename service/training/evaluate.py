"""`pora train evaluate`: occupancy metrics of a model beside the kinematic baseline.

Each sample goes through the serving path (Scene -> `Predictor.predict`), not the training
cache, so the figures are those of the served model. Metrics (SPEC section 5, via
`MetricAccumulator`) are pooled over a dataset's samples, per waypoint and averaged over K.
Plots: a reliability diagram (pooled over steps) and example heatmaps per predictor.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from service.occupancy.grid import GridSpec
from service.occupancy.ground_truth import load_sample
from service.occupancy.kinematic import KinematicPredictor
from service.occupancy.metrics import MetricAccumulator
from service.occupancy.predictor import Predictor
from service.training.cache import dataset_info, sample_dirs

__all__ = ["beats_baseline", "evaluate_predictors", "evaluate_weights", "reliability"]


def reliability(acc: MetricAccumulator) -> dict[str, list[float]]:
    """Pooled over steps: per ECE bin, the count, mean predicted probability and observed frequency."""
    n = np.sum([st.ece_n for st in acc.steps], axis=0)
    p = np.sum([st.ece_p for st in acc.steps], axis=0)
    y = np.sum([st.ece_y for st in acc.steps], axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return {
            "count": n.tolist(),
            "mean_pred": np.where(n > 0, p / np.maximum(n, 1), np.nan).tolist(),
            "freq": np.where(n > 0, y / np.maximum(n, 1), np.nan).tolist(),
        }


def evaluate_predictors(
    predictors: Mapping[str, Predictor],
    datasets: Sequence[Path],
    steps: int = 6,
    dt_s: float = 0.5,
    grid: GridSpec | None = None,
    history_steps: int = 20,
    limit: int | None = None,
    progress: bool = True,
    examples: int = 0,
    keep_samples: bool = False,
) -> dict[str, Any]:
    """{"datasets": {name: {"info", "samples", "predictors": {p: summary}, "reliability": {p: ...}}}}.

    `keep_samples`: each set's accumulators (their per-sample sums, for a bootstrap) under
    `"_accumulators"` of the set, and the samples' folder names, in the same order, under `"_sample_names"`."""
    g = grid or GridSpec()
    times = [(k + 1) * dt_s for k in range(steps)]
    out: dict[str, Any] = {"grid": g.__dict__, "times_s": times, "datasets": {}}
    kept: list[dict[str, Any]] = []
    for d in datasets:
        dirs = sample_dirs(Path(d))[:limit]
        accs = {name: MetricAccumulator(steps, keep_samples=keep_samples) for name in predictors}
        mc_accs = {name: MetricAccumulator(steps) for name in predictors}
        mc_n = 0
        for sd in tqdm(dirs, desc=f"evaluate {Path(d).name}", unit="sample", disable=not progress):
            scene, gt, dm = load_sample(sd, steps=steps, dt_s=dt_s, grid=g, history_steps=history_steps)
            mc = _monte_carlo(sd, steps, g)
            mc_n += mc is not None
            preds = {}
            for name, p in predictors.items():
                preds[name] = p.predict([scene], g, times)[0]
                accs[name].add(preds[name], gt, dm)
                if mc is not None:
                    mc_accs[name].add(preds[name], mc, dm)
            if len(kept) < examples and gt[-1].sum() > 0:
                kept.append({"scene": scene, "target": gt, "drivable": dm, "preds": preds, "id": sd.name})
        info = dataset_info(Path(d))
        out["datasets"][Path(d).name] = {
            "info": {k: info[k] for k in ("path", "content_hash", "scenarios", "holdout")},
            "samples": len(dirs),
            "predictors": {n: a.summary() for n, a in accs.items()},
            "reliability": {n: reliability(a) for n, a in accs.items()},
        }
        if keep_samples:
            out["datasets"][Path(d).name]["_accumulators"] = accs
            out["datasets"][Path(d).name]["_sample_names"] = [sd.name for sd in dirs]
        if mc_n:  # against the Monte Carlo frequencies (a probabilistic ground truth), where the samples have them
            out["datasets"][Path(d).name]["monte_carlo"] = {
                "samples": mc_n,
                "predictors": {n: a.summary() for n, a in mc_accs.items()},
            }
    if examples:
        out["_examples"] = kept
    return out


def _monte_carlo(sample: Path, steps: int, grid: GridSpec) -> np.ndarray | None:
    """The sample's Monte Carlo occupancy frequencies [K, R, C] (`pora sim montecarlo`), if any, on this grid."""
    f = Path(sample) / "mc_heatmaps.npz"
    if not f.exists():
        return None
    with np.load(f) as z:
        g = z["grid"]
        same = np.allclose(g, [grid.resolution_m, grid.rows, grid.cols, grid.x_min, grid.y_min])
        h = z["heatmaps"]
    return h.astype(np.float32) if same and h.shape[0] == steps else None


def beats_baseline(
    result: Mapping[str, Any], model: str, baseline: str = "kinematic", max_non_drivable: float = 0.005
) -> dict[str, Any]:
    """Per dataset: does `model` beat `baseline` in mean PR-AUC and Soft-IoU, within the non-drivable share?"""
    verdict: dict[str, Any] = {}
    for name, d in result["datasets"].items():
        m, b = d["predictors"][model]["mean"], d["predictors"][baseline]["mean"]
        verdict[name] = {
            "pr_auc": [m["pr_auc"], b["pr_auc"]],
            "soft_iou": [m["soft_iou"], b["soft_iou"]],
            "non_drivable_share": m["non_drivable_share"],
            "beats": bool(m["pr_auc"] > b["pr_auc"] and m["soft_iou"] > b["soft_iou"]),
            "non_drivable_ok": bool(m["non_drivable_share"] <= max_non_drivable),
        }
    return verdict


def evaluate_weights(
    weights: Path | None,
    model: str | None,
    datasets: Sequence[Path],
    cache_dir: Path | None = None,
    limit: int | None = None,
    progress: bool = True,
    plots: Path | None = None,
) -> dict[str, Any]:
    """The CLI's entry: a run's weights (its config.json beside them) or a stored model, vs kinematic."""
    from safetensors.torch import load_file

    from service.occupancy.learned import LearnedPredictor
    from service.occupancy.networks import ModelConfig, OccupancyNet

    if weights is not None:
        cfg = ModelConfig.from_dict(json.loads((Path(weights).parent / "config.json").read_text())["model"])
        net = OccupancyNet(cfg)
        net.load_state_dict(load_file(str(weights)))
        from service.occupancy.stored import model_prior

        learned: Predictor = LearnedPredictor(net, "learned", Path(weights).parent.name, prior_source=model_prior(cfg))
    elif model is not None:
        from service.occupancy.stored import load_predictor

        learned = load_predictor(model)
    else:
        raise SystemExit("give --weights or --model")
    lp = learned
    assert isinstance(lp, LearnedPredictor)
    c = lp.cfg
    res = evaluate_predictors(
        {"learned": learned, "kinematic": KinematicPredictor()},
        datasets,
        c.steps,
        c.dt_s,
        GridSpec(c.resolution_m, c.rows, c.cols, c.x_min, c.y_min),
        c.features.history_steps,
        limit,
        progress,
        examples=3 if plots else 0,
    )
    if plots is not None:
        from service.training.plots import example_heatmaps_png, reliability_png

        plots.mkdir(parents=True, exist_ok=True)
        reliability_png(res, plots / "reliability.png")
        example_heatmaps_png(res.pop("_examples"), plots / "example_heatmaps.png")
    res["verdict"] = beats_baseline(res, "learned")
    return res
