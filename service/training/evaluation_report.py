"""`pora train evaluate`'s side-by-side report (issue 15, item 5): per evaluation set and per
waypoint, PR-AUC, soft-IoU, Brier, ECE and the non-drivable share of the learned model, the
fitted prior, today's kinematic predictor and the constant-velocity footprint.

Sets are Argoverse 2 layout datasets (`pora sim dataset`, the real Argoverse 2 sample; scored
by `training.evaluate.evaluate_predictors` as before) and recordings in any reader's format
(`service.occupancy.readers`: ScenarioNet, CommonRoad, ETH/UCY, Argoverse 1), scored by
`prior_eval` with the recorded footprints as ground truth. Every predictor goes through its
serving `predict`. Each set also gets 95 % bootstrap intervals (`service.occupancy.bootstrap`),
for every predictor and, paired, for the comparisons item 7 makes (`COMPARISONS`: learned -
fitted prior, learned - constant velocity, fitted prior - kinematic). The resampled unit is a
cluster of overlapping scenes (`scene_group`): the focal participants of one simulation moment,
or a recording's scenes whose t0 fall in one 6 s block.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from service.occupancy.grid import GridSpec
from service.occupancy.predictor import Predictor

__all__ = ["COMPARISONS", "METRICS", "evaluate_sets", "format_markdown", "format_tables"]

METRICS = ("pr_auc", "soft_iou", "brier", "ece", "non_drivable_share")
COMPARISONS = (("learned", "fitted-prior"), ("learned", "cv-footprint"), ("fitted-prior", "kinematic"))
INTERVAL_METRICS = ("pr_auc", "soft_iou")


_AV2_NAME = re.compile(r"^(?P<run>.+)-t(?P<t>\d+)-v[^-]+$")  # `pora sim dataset`'s <run>-t<deciseconds>-v<focal>


def av2_group(sample_name: str) -> str:
    """The cluster of a `pora sim dataset` sample: its simulation run and 6 s block of t0 (its focal
    participants at one moment, and its neighbours in time, share it); any other name is its own."""
    from service.occupancy.bootstrap import scene_group

    m = _AV2_NAME.match(sample_name)
    return scene_group(m["run"], int(m["t"]) / 10.0) if m else sample_name


def _bootstrap(accs: Mapping[str, Any], groups: Sequence[str], n_boot: int, seed: int) -> dict[str, Any]:
    from service.occupancy.bootstrap import bootstrap_metrics

    pairs = [(a, b) for a, b in COMPARISONS if a in accs and b in accs]
    return bootstrap_metrics(accs, pairs=pairs, n_boot=n_boot, seed=seed, metrics=INTERVAL_METRICS, groups=groups)


def evaluate_sets(
    predictors: Mapping[str, Predictor],
    datasets: Sequence[Path],
    recordings: Sequence[Path],
    limit: int | None = None,
    progress: bool = True,
    grid: GridSpec | None = None,
    plots: Path | None = None,
    validation_recordings: Sequence[Path] = (),
    n_boot: int = 1000,
    seed: int = 0,
) -> dict[str, Any]:
    """{"sets": {name: {"kind", "scenes", "predictors": {p: MetricAccumulator.summary()}, "bootstrap"}}}.

    `plots`: the Argoverse 2 sets' pooled reliability diagram and example heatmaps (as before), and a
    reliability diagram per horizon for each recordings set. `validation_recordings`: recordings
    folders scored on their validation split only (`prior_fit._is_validation`, the recordings the
    fitted prior and pora-occupancy/2 were not trained on), as the set `<name>-validation`.
    `n_boot` resamples (0: none) with `seed` give each set's "bootstrap" (`bootstrap_metrics`' result)."""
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
            predictors,
            datasets,
            grid=g,
            limit=limit,
            progress=progress,
            examples=3 if plots else 0,
            keep_samples=n_boot > 0,
        )
        if plots is not None:
            from service.training.plots import example_heatmaps_png
            from service.training.plots import reliability_png as pooled_png

            pooled_png(res, plots / "reliability.png")
            example_heatmaps_png(res.pop("_examples"), plots / "example_heatmaps.png")
        for name, d in res["datasets"].items():
            out["sets"][name] = {"kind": "av2", "scenes": d["samples"], "predictors": d["predictors"]}
            if n_boot > 0:
                groups = [av2_group(n) for n in d.pop("_sample_names")]
                out["sets"][name]["bootstrap"] = _bootstrap(d.pop("_accumulators"), groups, n_boot, seed)
    jobs = [(Path(p), False) for p in recordings] + [(Path(p), True) for p in validation_recordings]
    for path, split in jobs:
        from service.occupancy.bootstrap import scene_group

        cases, groups = [], []
        name = f"{path.name}-validation" if split else path.name
        views = recording_views(Path(path), limit=None, with_map=True)
        for rec, t0, ego in tqdm(views, desc=f"evaluate {name}", unit="scene", disable=not progress):
            if split and not _is_validation(rec.recording_id.split("@")[0]):
                continue
            try:
                cases.append(recording_case(rec, t0, ego, g))
            except ValueError:
                continue
            groups.append(scene_group(rec.recording_id.split("@")[0], t0))  # "<recording>@<t0>" for views
            if limit is not None and len(cases) >= limit:
                break
        accs = score(cases, predictors, g, keep_samples=n_boot > 0)
        if plots is not None:
            from service.occupancy.prior_eval import reliability_png

            reliability_png(accs, plots / f"reliability-{name}.png", title=name)
        out["sets"][name] = {
            "kind": "recordings",
            "scenes": len(cases),
            "predictors": {n: a.summary() for n, a in accs.items()},
        }
        if n_boot > 0:
            out["sets"][name]["bootstrap"] = _bootstrap(accs, groups, n_boot, seed)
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
        lines.extend(_interval_lines(s, times[-1]))
    return "\n".join(lines)


def _verdict(lo: float, hi: float) -> str:
    """A paired difference's 95 % interval read as a verdict: clear of 0 above, below, or across it."""
    return "ahead" if lo > 0 else "behind" if hi < 0 else "not separated"


def _interval_lines(s: Mapping[str, Any], t_last: float) -> list[str]:
    """The set's bootstrap: each predictor's mean and 3 s figure with its interval, then the paired differences."""
    b = s.get("bootstrap")
    if not b:
        return []
    pct = round(100 * b["level"])
    if not b["intervals"]:
        return [f"  ({b['scenes']} scene(s) in {b['groups']} cluster(s): no bootstrap interval)"]
    lines = [
        f"  {pct} % bootstrap intervals over {b['scenes']} scenes in {b['groups']} clusters"
        f" ({b['n_boot']} resamples of the clusters):"
    ]
    for m in INTERVAL_METRICS:
        for p, iv in b["intervals"].items():
            mean = s["predictors"][p]["mean"][m]
            last = s["predictors"][p]["per_step"][m][-1]
            (lo, hi), (lo3, hi3) = iv[m]["mean"], iv[m]["per_step"][-1]
            lines.append(
                f"    {m:9s} {p:14s} mean {mean:.3f} [{lo:.3f}, {hi:.3f}]"
                f"   at {t_last:.1f} s {last:.3f} [{lo3:.3f}, {hi3:.3f}]"
            )
    for pair, d in b["differences"].items():
        for m in INTERVAL_METRICS:
            lo, hi = d[m]["mean"]
            verdict = _verdict(lo, hi)
            lines.append(
                f"    {pair:30s} {m:9s} mean difference [{lo:+.4f}, {hi:+.4f}] {verdict}"
                f" (share of resamples <= 0: {d[m]['p_not_above']:.3f})"
            )
    return lines


def format_markdown(res: Mapping[str, Any]) -> str:
    """Two markdown tables: each set's mean PR-AUC and soft-IoU per predictor with its 95 % interval
    (over clusters of scenes), and item 7's paired differences with their intervals and verdicts."""

    def cell(v: float, iv: Sequence[float] | None) -> str:
        return f"{v:.3f}" + (f" [{iv[0]:.3f}, {iv[1]:.3f}]" if iv else "")

    preds = list(next(iter(res["sets"].values()))["predictors"]) if res["sets"] else []
    head = "| set (scenes / clusters) | metric | " + " | ".join(preds) + " |"
    lines = [head, "| --- | --- |" + " --- |" * len(preds)]
    for name, s in res["sets"].items():
        b = s.get("bootstrap") or {}
        iv = b.get("intervals", {})
        for m in INTERVAL_METRICS:
            cells = [cell(s["predictors"][p]["mean"][m], iv.get(p, {}).get(m, {}).get("mean")) for p in preds]
            lines.append(f"| {name} ({s['scenes']} / {b.get('groups', '-')}) | {m} | " + " | ".join(cells) + " |")
    lines += ["", "| set | comparison | metric | mean difference [95 %] | verdict |", "| --- | --- | --- | --- | --- |"]
    for name, s in res["sets"].items():
        for pair, d in (s.get("bootstrap") or {}).get("differences", {}).items():
            for m in INTERVAL_METRICS:
                a, b_ = pair.split(" - ")
                point = s["predictors"][a]["mean"][m] - s["predictors"][b_]["mean"][m]
                lo, hi = d[m]["mean"]
                verdict = _verdict(lo, hi)
                lines.append(f"| {name} | {pair} | {m} | {point:+.4f} [{lo:+.4f}, {hi:+.4f}] | {verdict} |")
    return "\n".join(lines) + "\n"
