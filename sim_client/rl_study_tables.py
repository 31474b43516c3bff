"""The RL study's tables: results.md, results.json, one CSV per table, the learning curves.

Every figure comes with an interval: Student's t 95 % for means (conflicts, returns, route
completion, speed), Wilson 95 % for collision rates, the bootstrap's 2.5-97.5 % range for a
minimum return; a metric pools its seeds and each seed is shown as well. The tables:

* reading it honestly: per metric, its check episodes' mean speed and route completion beside
  SUMO's driver's on the same seeds, so that a stopped policy cannot pass for a safe one;
* main: mixed, urban, highway (the paper's table, plus route completion and mean speed), each
  seed, and the mixed table again with intervals that count the seeds (a crossed bootstrap over
  seeds and tasks, `sim_client.seed_bootstrap`) and the first metric's paired differences;
* cross-city zero-shot: trained on the training scenarios, evaluated on the holdout cities;
* stress families: collisions per 100 episodes per family and severity, and what each adds to the
  plain traffic on the same seeds (paired per seed and task);
* AV penetration: the same policy in a share of the cars, conflicts and returns per share.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from sim_client.env import EPISODE_ENDS
from sim_client.evaluation import _bootstrap_min, learning_curves_png, mean_ci, wilson
from sim_client.rl import EpisodeRecord
from sim_client.seed_bootstrap import crossed_bootstrap

__all__ = ["counting_seeds", "drives", "reacts", "seeds_png", "stats", "stress_excess", "write_study_tables"]

# A controller "drives" when its check episodes cover at least half of what SUMO's driver covers
# on the same seeds (the target) at a mean speed above a walk.
MIN_COMPLETION_VS_SUMO = 0.5
MIN_SPEED_MPS = 1.0
# A controller "reacts" when its actions move within an episode: a standard deviation of at least
# 5 % of the action range in throttle or lateral offset (one brake from full throttle in 20 steps
# is already about 0.4). Below it the policy drives open loop: the same action whatever it sees,
# and its scores say nothing about the risk metric it was trained on.
MIN_ACTION_STD = 0.05


def metric_of(controller: str) -> str:
    """`pora/seed1` -> `pora` (SUMO's driver has no seeds)."""
    return controller.split("/", 1)[0]


def stats(recs: Sequence[EpisodeRecord]) -> dict[str, Any]:
    """One table cell's figures with their intervals (nan half-widths below two episodes)."""
    conf = np.array([r.conflicts for r in recs], dtype=float)
    ret = np.array([r.episode_return for r in recs], dtype=float)
    k = sum(r.collision for r in recs)
    lo, hi = wilson(k, len(recs))
    mlo, mhi = _bootstrap_min(ret)
    out: dict[str, Any] = {"episodes": len(recs), "seeds": sorted({r.controller for r in recs})}
    for name, vals in (
        ("conflicts", conf),
        ("return", ret),
        ("route_completion", [r.route_completion for r in recs]),
        ("mean_speed_mps", [r.mean_speed_mps for r in recs]),
    ):
        m, h = mean_ci(vals)
        out[name] = m
        out[name + "_ci95"] = h
    out |= {
        "return_min": float(ret.min()),
        "return_min_lo": mlo,
        "return_min_hi": mhi,
        "collisions_per_100": 100.0 * k / len(recs),
        "collisions_lo": 100.0 * lo,
        "collisions_hi": 100.0 * hi,
        "arrived_share": float(np.mean([r.arrived for r in recs])),
    }
    ended = [r.end for r in recs if r.end]
    out["ends_recorded"] = len(ended)
    for end in EPISODE_ENDS:
        out[f"end_{end}"] = ended.count(end) / len(ended) if ended else math.nan
    for name in ("throttle_mean", "throttle_std", "offset_std"):
        vals = [v for r in recs if (v := getattr(r, name)) is not None]
        out[name] = float(np.mean(vals)) if vals else math.nan
    cand = sum(r.candidates for r in recs)
    if cand:
        out["cars_driven_share"] = sum(r.controlled for r in recs) / cand
        out["cars_decided_per_episode"] = cand / len(recs)
    return out


# The figures whose intervals count the seeds: (name, its value in one episode).
SEED_FIGURES: tuple[tuple[str, Callable[[EpisodeRecord], float]], ...] = (
    ("conflicts", lambda r: float(r.conflicts)),
    ("collisions_per_100", lambda r: 100.0 * r.collision),
    ("route_completion", lambda r: r.route_completion),
    ("arrived_share", lambda r: float(r.arrived)),
)
# What a stress family adds is read on these two.
STRESS_FIGURES = tuple((name, dict(SEED_FIGURES)[name]) for name in ("collisions_per_100", "conflicts"))

Task = tuple[Any, ...]


def _task(r: EpisodeRecord) -> Task:
    """What makes two controllers' episodes the same task (the policy aside)."""
    return (r.scenario, r.level, r.seed, r.family, r.severity, r.penetration)


def _seeds_and_tasks(tasks_of: Mapping[str, Iterable[Task]]) -> tuple[dict[str, list[str]], list[Task]]:
    """{controller: its tasks} -> ({metric: its seeds' controllers}, the tasks every controller drove)."""
    seeds_of: dict[str, list[str]] = {}
    for c in sorted(tasks_of):
        seeds_of.setdefault(metric_of(c), []).append(c)
    sets = [set(t) for t in tasks_of.values()]
    return seeds_of, (sorted(set.intersection(*sets), key=str) if sets else [])


def counting_seeds(recs: Sequence[EpisodeRecord], n_boot: int = 2000) -> tuple[list[dict[str, Any]], int]:
    """Per metric and per pair of metrics, every SEED_FIGURES figure with its crossed-bootstrap
    interval over seeds and tasks (sim_client.seed_bootstrap), on the tasks that every seed of
    every metric drove. Returns (rows, tasks used)."""
    by_seed: dict[str, dict[Task, EpisodeRecord]] = {}
    for r in recs:
        by_seed.setdefault(r.controller, {})[_task(r)] = r
    seeds_of, common = _seeds_and_tasks(by_seed)
    if not common:
        return [], 0
    rows: list[dict[str, Any]] = []
    for name, value in SEED_FIGURES:
        vals = {m: np.array([[value(by_seed[c][t]) for t in common] for c in cs]) for m, cs in seeds_of.items()}
        one, pairs = crossed_bootstrap(vals, n_boot=n_boot)
        for m, iv in one.items():
            rows.append(
                {"figure": name, "controller": m, "difference": False, "seeds": str(len(seeds_of[m])),
                 "mean": iv.mean, "lo": iv.lo, "hi": iv.hi}
            )  # fmt: skip
        for (a, c), iv in pairs.items():
            rows.append(
                {"figure": name, "controller": f"{a} - {c}", "difference": True,
                 "seeds": f"{len(seeds_of[a])} / {len(seeds_of[c])}", "mean": iv.mean, "lo": iv.lo, "hi": iv.hi}
            )  # fmt: skip
    return rows, len(common)


def stress_excess(recs: Sequence[EpisodeRecord], n_boot: int = 2000) -> list[dict[str, Any]]:
    """Per stress cell (family, severity) and metric: collisions per 100 and conflicts per episode
    over the plain traffic's (family "none") on the same seeds, paired per seed and task, with the
    crossed-bootstrap interval over seeds and tasks (sim_client.seed_bootstrap)."""
    plain: dict[tuple[str, Task], EpisodeRecord] = {}
    cells: dict[tuple[str, float], dict[str, dict[Task, EpisodeRecord]]] = {}
    for r in recs:
        task = (r.scenario, r.level, r.seed)
        if r.family == "none":
            plain[(r.controller, task)] = r
        else:
            cells.setdefault((r.family, r.severity), {}).setdefault(r.controller, {})[task] = r
    rows: list[dict[str, Any]] = []
    for (fam, sev), by_seed in sorted(cells.items()):
        paired = {c: [t for t in got if (c, t) in plain] for c, got in by_seed.items()}
        seeds_of, common = _seeds_and_tasks({c: ts for c, ts in paired.items() if ts})
        if not common:
            continue
        for name, value in STRESS_FIGURES:
            vals = {
                m: np.array([[value(by_seed[c][t]) - value(plain[(c, t)]) for t in common] for c in cs])
                for m, cs in seeds_of.items()
            }
            one, _ = crossed_bootstrap(vals, n_boot=n_boot)
            for m, iv in one.items():
                rows.append(
                    {"family": fam, "severity": sev, "figure": name, "controller": m, "seeds": len(seeds_of[m]),
                     "tasks": len(common), "excess": iv.mean, "lo": iv.lo, "hi": iv.hi}
                )  # fmt: skip
    return rows


def _finite(x: Any) -> Any:
    """NaN (an interval of one episode) as null: results.json stays strict JSON."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite(v) for v in x]
    return x


def drives(metric_check: Mapping[str, Any], sumo_check: Mapping[str, Any] | None) -> bool:
    ref = sumo_check["route_completion"] if sumo_check else 1.0
    return bool(
        metric_check["mean_speed_mps"] >= MIN_SPEED_MPS
        and metric_check["route_completion"] >= MIN_COMPLETION_VS_SUMO * ref
    )


def reacts(metric_check: Mapping[str, Any]) -> bool | None:
    """Whether a controller's actions move within its check episodes (None: not recorded)."""
    t, o = metric_check["throttle_std"], metric_check["offset_std"]
    if not (math.isfinite(t) and math.isfinite(o)):
        return None
    return bool(max(t, o) >= MIN_ACTION_STD)


def _ends(row: Mapping[str, Any]) -> str:
    if not row["ends_recorded"]:
        return "n/a"
    return ", ".join(
        f"{end.replace('_', ' ')} {row['end_' + end]:.2f}" for end in EPISODE_ENDS if row["end_" + end] > 0
    )


def _m(row: Mapping[str, Any], key: str, digits: int = 3) -> str:
    m, h = row[key], row[key + "_ci95"]
    return f"{m:.{digits}f}" if not math.isfinite(h) else f"{m:.{digits}f} ± {h:.{digits}f}"


def _col(row: Mapping[str, Any]) -> str:
    return f"{row['collisions_per_100']:.1f} [{row['collisions_lo']:.1f}, {row['collisions_hi']:.1f}]"


def _min(row: Mapping[str, Any]) -> str:
    if not math.isfinite(row["return_min_lo"]):
        return f"{row['return_min']:.2f}"
    return f"{row['return_min']:.2f} [{row['return_min_lo']:.2f}, {row['return_min_hi']:.2f}]"


def _group(
    recs: Sequence[EpisodeRecord], key: Callable[[EpisodeRecord], tuple[Any, ...]]
) -> dict[tuple[Any, ...], list[EpisodeRecord]]:
    out: dict[tuple[Any, ...], list[EpisodeRecord]] = {}
    for r in recs:
        out.setdefault(key(r), []).append(r)
    return out


def _order(metrics: Sequence[str]) -> Callable[[str], tuple[int, str]]:
    rank = {m: i for i, m in enumerate([*metrics, "sumo"])}
    return lambda c: (rank.get(metric_of(c), len(rank)), c)


def seeds_png(
    seed_rows: Sequence[Mapping[str, Any]],
    crossed: Sequence[Mapping[str, Any]],
    out: Path,
    order: Callable[[str], Any] = str,
) -> Path:
    """A forest plot of the mixed table: per controller, each seed's figure with its own interval
    (thin: Student's t, Wilson for collisions) and the seeds together with the crossed bootstrap's
    range (thick), for conflicts per episode, collisions per 100 and route completion."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ctrls = sorted({r["controller"] for r in crossed if not r["difference"]}, key=order)
    pooled = {(r["figure"], r["controller"]): r for r in crossed}

    def t95(name: str) -> Callable[[Mapping[str, Any]], tuple[float, float]]:
        return lambda r: (r[name] - r[name + "_ci95"], r[name] + r[name + "_ci95"])

    panels = (
        ("conflicts", "conflicts per episode", t95("conflicts")),
        ("collisions_per_100", "collisions per 100 episodes", lambda r: (r["collisions_lo"], r["collisions_hi"])),
        ("route_completion", "route completion", t95("route_completion")),
    )
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 0.6 * len(ctrls) + 1.6), sharey=True)
    for ax, (fig_name, label, interval) in zip(axes, panels, strict=True):
        for y, c in enumerate(ctrls):
            p = pooled[(fig_name, c)]
            ax.plot([p["lo"], p["hi"]], [y, y], color="C0", lw=5, alpha=0.45, solid_capstyle="butt")
            ax.plot([p["mean"]], [y], "D", color="C0", ms=6)
            seeds = [r for r in seed_rows if metric_of(r["controller"]) == c]
            for j, r in enumerate(seeds):
                dy = 0.22 * (j - (len(seeds) - 1) / 2) if len(seeds) > 1 else 0.22
                lo, hi = interval(r)
                ax.plot([lo, hi], [y + dy, y + dy], color="0.35", lw=1)
                ax.plot([r[fig_name]], [y + dy], "o", color="0.15", ms=3.5)
        ax.set_xlabel(label)
        ax.grid(axis="x", alpha=0.3)
    axes[0].set_yticks(range(len(ctrls)), ctrls)
    axes[0].invert_yaxis()
    fig.suptitle(
        "Mixed table: each seed (dots, own interval) and the seeds together (diamond, crossed bootstrap)", fontsize=10
    )
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def _counting_seeds_lines(
    recs: Sequence[EpisodeRecord],
    metrics: Sequence[str],
    order: Callable[[str], tuple[int, str]],
    tables: dict[str, list[dict[str, Any]]],
) -> list[str]:
    """The main table (mixed) again, with intervals over seeds and tasks, and the first metric's
    differences from the others."""
    rows, n_tasks = counting_seeds(recs)
    tables["main_counting_seeds"] = rows
    if not rows:
        return []
    cell = {(r["figure"], r["controller"]): r for r in rows}

    def iv(fig: str, c: str, digits: int) -> str:
        r = cell[(fig, c)]
        return f"{r['mean']:.{digits}f} [{r['lo']:.{digits}f}, {r['hi']:.{digits}f}]"

    figs = (("conflicts", 2), ("collisions_per_100", 1), ("route_completion", 2), ("arrived_share", 2))
    ctrls = sorted({r["controller"] for r in rows if not r["difference"]}, key=order)
    lines = [
        "### Counting the seeds (mixed)",
        "",
        f"The {n_tasks} tasks every seed of every controller drove; means with the 2.5-97.5 % range of a crossed "
        "bootstrap (tasks resampled once for all controllers, each metric's seeds resampled on their own; "
        "`sim_client/seed_bootstrap.py`), so the spread between seeds is in the interval. With 2-3 seeds it is "
        "coarse and, if anything, too narrow; a figure with no event in any task (SUMO's collisions) gets a range "
        "of zero width, where the Wilson interval of the main table is the one to read.",
        "",
        "| controller | seeds | conflicts / episode | collisions / 100 | route completion | arrived |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for c in ctrls:
        seeds = cell[("conflicts", c)]["seeds"]
        lines.append(f"| {c} | {seeds} | " + " | ".join(iv(f, c, d) for f, d in figs) + " |")
    first = next((m for m in metrics if m in ctrls), None)
    others = [c for c in ctrls if c != first]
    if first and others:
        lines += [
            "",
            f"Differences, {first} minus each other controller, paired on the tasks (below zero: fewer for {first}; "
            "**bold** where the range excludes zero):",
            "",
            "| difference | conflicts / episode | collisions / 100 | route completion | arrived |",
            "| --- | ---: | ---: | ---: | ---: |",
        ]
        for c in others:
            key = f"{first} - {c}"
            cells = []
            for f, d in figs:
                r = cell[(f, key)]
                text = f"{r['mean']:+.{d}f} [{r['lo']:+.{d}f}, {r['hi']:+.{d}f}]"
                cells.append(f"**{text}**" if r["lo"] > 0 or r["hi"] < 0 else text)
            lines.append(f"| {key} | " + " | ".join(cells) + " |")
    return [*lines, ""]


def _stress_excess_lines(
    recs: Sequence[EpisodeRecord], order: Callable[[str], tuple[int, str]], tables: dict[str, list[dict[str, Any]]]
) -> list[str]:
    rows = stress_excess(recs)
    tables["stress_excess"] = rows
    if not rows:
        return []
    ctrls = sorted({r["controller"] for r in rows}, key=order)
    cell = {(r["family"], r["severity"], r["figure"], r["controller"]): r for r in rows}
    lines = [
        "### Stress against the plain traffic on the same seeds",
        "",
        "What the family adds: each stressed episode minus the plain episode (family `none`) of the same "
        "controller seed, scenario and episode seed (the same route and SUMO seed), collisions per 100 episodes "
        "and conflicts per episode, with the 2.5-97.5 % range of the crossed bootstrap over seeds and tasks. "
        "A controller that fails its route anyway scores zero here, not the family's.",
        "",
        "| family | severity | " + " | ".join(ctrls) + " |",
        "| --- | ---: | " + " | ".join("---:" for _ in ctrls) + " |",
    ]
    for fam, sev in sorted({(r["family"], r["severity"]) for r in rows}):
        cells = []
        for c in ctrls:
            col, con = cell.get((fam, sev, "collisions_per_100", c)), cell.get((fam, sev, "conflicts", c))
            if col is None or con is None:
                cells.append("-")
                continue
            cells.append(
                f"{col['excess']:+.0f} [{col['lo']:+.0f}, {col['hi']:+.0f}]; "
                f"{con['excess']:+.2f} [{con['lo']:+.2f}, {con['hi']:+.2f}]"
            )
        lines.append(f"| {fam} | {sev:g} | " + " | ".join(cells) + " |")
    return [*lines, "", "Each cell: collisions per 100; conflicts per episode.", ""]


def write_study_tables(
    sections: Mapping[str, Sequence[EpisodeRecord]],
    cfg: Any,
    curves: Mapping[str, Path],
    missing: int = 0,
) -> Path:
    """Write every table under cfg.out; returns results.md's path."""
    out = Path(cfg.out)
    order = _order(list(cfg.metrics))
    tables: dict[str, list[dict[str, Any]]] = {}

    def table(
        name: str, recs: Sequence[EpisodeRecord], key: Callable[[EpisodeRecord], tuple[Any, ...]], cols: Sequence[str]
    ) -> list[dict[str, Any]]:
        rows = []
        for k, sel in _group(recs, key).items():
            rows.append(dict(zip(cols, k, strict=True)) | stats(sel))
        rows.sort(key=lambda r: tuple(order(str(r[c])) if c == "controller" else str(r[c]) for c in cols))
        tables[name] = rows
        return rows

    pooled = {s: [replace(r, controller=metric_of(r.controller)) for r in recs] for s, recs in sections.items()}
    scaling = "observations and returns normalised (VecNormalize)" if cfg.normalize else "raw observations and returns"
    lines = [
        "# RL study",
        "",
        f"Metrics {', '.join(cfg.metrics)} x {cfg.seeds} seeds, {cfg.timesteps:,} decision steps each, "
        f"observation `{cfg.observation}` (the server's frozen encoder for every metric), "
        f"{scaling}, trained on "
        f"{', '.join(cfg.scenarios)} at `{cfg.train_level}`; SUMO's driver (`sumo`) is the fixed baseline. "
        "Means ± Student's t 95 % half-widths; collisions per 100 episodes with a Wilson 95 % interval; "
        "minimum returns with a bootstrap 95 % range; a metric pools its seeds (each seed shown below).",
        "",
    ]
    if missing:
        lines += [f"**Incomplete: {missing} planned episodes have not run yet** (rerun `pora rl study` to resume).", ""]

    # -- reading it honestly
    check = table("check", pooled["check"], lambda r: (r.controller,), ["controller"])
    by_c = {r["controller"]: r for r in check}
    sumo = by_c.get("sumo")
    lines += [
        "## Reading it honestly: check episodes",
        "",
        "| controller | episodes | route completion | mean speed (m/s) | ended | conflicts / episode | "
        "throttle mean, std | offset std | drives? | reacts? |",
        "| --- | ---: | ---: | ---: | --- | ---: | ---: | ---: | --- | --- |",
    ]
    verdicts = []
    for r in check:
        base = r["controller"] == "sumo"
        ok = "baseline" if base else ("yes" if drives(r, sumo) else "**no: stopped or crawling**")
        moves = reacts(r)
        react = "baseline" if base else ("n/a" if moves is None else "yes" if moves else "**no: open loop**")
        recorded = not base and moves is not None  # both stds come from the same recorded actions
        acts = f"{r['throttle_mean']:+.2f}, {r['throttle_std']:.3f}" if recorded else "-"
        off = f"{r['offset_std']:.3f}" if recorded else "-"
        if not base:
            verdicts.append(f"{r['controller']} {r['mean_speed_mps']:.1f} m/s, completion {r['route_completion']:.2f}")
        lines.append(
            f"| {r['controller']} | {r['episodes']} | {_m(r, 'route_completion', 2)} | {_m(r, 'mean_speed_mps', 1)} | "
            f"{_ends(r)} | {_m(r, 'conflicts', 2)} | {acts} | {off} | {ok} | {react} |"
        )
    if check:
        ref = (
            f"SUMO's driver {sumo['mean_speed_mps']:.1f} m/s, completion {sumo['route_completion']:.2f}" if sumo else ""
        )
        lines += [
            "",
            f"Check episodes: {'; '.join(verdicts)}{' (' + ref + ')' if ref else ''}. A controller 'drives' at "
            f"{MIN_SPEED_MPS:g} m/s or more and at least {MIN_COMPLETION_VS_SUMO:g} x SUMO's driver's route "
            "completion; "
            "one that does not has its low conflict counts below from standing, not from driving safely. "
            f"It 'reacts' when its throttle or lateral offset varies within an episode by a standard deviation of "
            f"at least {MIN_ACTION_STD:g} (of the range -1..1); one that does not drives open loop, and its scores "
            "below tell nothing about the metric it was trained on.",
        ]
    lines.append("")

    # -- main
    main = table(
        "main",
        [*pooled["main"], *[replace(r, kind="mixed") for r in pooled["main"]]],
        lambda r: (r.kind, r.controller),
        ["kind", "controller"],
    )
    for kind in ("mixed", "urban", "highway"):
        rows = [r for r in main if r["kind"] == kind]
        if not rows:
            continue
        lines += [
            f"## Main table: {kind}",
            "",
            "| controller | episodes | conflicts / episode | eval avg return | eval min return | collisions / 100 | "
            "route completion | mean speed (m/s) |",
            "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
        ]
        for r in rows:
            lines.append(
                f"| {r['controller']} | {r['episodes']} | {_m(r, 'conflicts')} | {_m(r, 'return', 2)} | {_min(r)} | "
                f"{_col(r)} | {_m(r, 'route_completion', 2)} | {_m(r, 'mean_speed_mps', 1)} |"
            )
        lines.append("")
    mixed = [r for r in main if r["kind"] == "mixed"]
    if mixed:
        lines += [
            "### How the main table's episodes ended (mixed)",
            "",
            "Shares of the episodes; a collision includes leaving the road; `removed`: SUMO took the AV out "
            "short of its destination (neither a collision nor an arrival).",
            "",
            "| controller | episodes | " + " | ".join(e.replace("_", " ") for e in EPISODE_ENDS) + " |",
            "| --- | ---: | " + " | ".join("---:" for _ in EPISODE_ENDS) + " |",
        ]
        for r in mixed:
            cells = [f"{r['end_' + e]:.2f}" if r["ends_recorded"] else "n/a" for e in EPISODE_ENDS]
            lines.append(f"| {r['controller']} | {r['ends_recorded']} | " + " | ".join(cells) + " |")
        lines.append("")
    seeds = table("main_seeds", sections["main"], lambda r: (r.controller,), ["controller"])
    lines += [
        "### Each seed (mixed)",
        "",
        "| controller | episodes | conflicts / episode | eval avg return | collisions / 100 | route completion | "
        "mean speed (m/s) |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in seeds:
        lines.append(
            f"| {r['controller']} | {r['episodes']} | {_m(r, 'conflicts')} | {_m(r, 'return', 2)} | {_col(r)} | "
            f"{_m(r, 'route_completion', 2)} | {_m(r, 'mean_speed_mps', 1)} |"
        )
    lines.append("")
    lines += _counting_seeds_lines(sections["main"], list(cfg.metrics), order, tables)
    if tables["main_counting_seeds"]:
        png = seeds_png(seeds, tables["main_counting_seeds"], out / "seeds.png", order)
        lines += [f"![each seed and the seeds together]({png.name})", ""]

    # -- zero-shot
    zs = pooled["zero_shot"]
    zrows = table(
        "zero_shot",
        [*zs, *[replace(r, scenario="all cities") for r in zs]],
        lambda r: (r.scenario, r.controller),
        ["scenario", "controller"],
    )
    lines += [
        "## Cross-city zero-shot (holdout cities, never trained on)",
        "",
        "| city | controller | episodes | conflicts / episode | eval avg return | collisions / 100 | "
        "route completion | mean speed (m/s) |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in sorted(zrows, key=lambda r: (r["scenario"] == "all cities", r["scenario"], order(r["controller"]))):
        lines.append(
            f"| {r['scenario']} | {r['controller']} | {r['episodes']} | {_m(r, 'conflicts')} | {_m(r, 'return', 2)} | "
            f"{_col(r)} | {_m(r, 'route_completion', 2)} | {_m(r, 'mean_speed_mps', 1)} |"
        )
    lines.append("")

    # -- stress
    srows = table(
        "stress", pooled["stress"], lambda r: (r.family, r.severity, r.controller), ["family", "severity", "controller"]
    )
    lines += [
        "## Stress families",
        "",
        "| family | severity | controller | episodes | collisions / 100 | conflicts / episode | route completion |",
        "| --- | ---: | --- | ---: | ---: | ---: | ---: |",
    ]
    for r in srows:
        lines.append(
            f"| {r['family']} | {r['severity']:g} | {r['controller']} | {r['episodes']} | {_col(r)} | "
            f"{_m(r, 'conflicts')} | {_m(r, 'route_completion', 2)} |"
        )
    lines.append("")
    lines += _stress_excess_lines(sections["stress"], order, tables)

    # -- penetration
    prows = table(
        "penetration", pooled["penetration"], lambda r: (r.controller, r.penetration), ["controller", "penetration"]
    )
    radius = cfg.penetration_radius_m
    lines += [
        "## AV penetration (the same policy in a share of the cars)",
        "",
        "Cars decided once, seeded, when first "
        + (f"within {radius:g} m of the AV" if radius is not None else "seen in the network")
        + "; the AV's own conflicts and returns. `cars driven` = controlled / decided cars.",
        "",
        "| controller | penetration | episodes | cars driven | conflicts / episode | eval avg return | "
        "eval min return | collisions / 100 | route completion |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in prows:
        driven = (
            f"{r['cars_driven_share']:.2f} of {r['cars_decided_per_episode']:.1f}" if "cars_driven_share" in r else "0"
        )
        lines.append(
            f"| {r['controller']} | {100 * r['penetration']:.0f} % | {r['episodes']} | {driven} | "
            f"{_m(r, 'conflicts')} | {_m(r, 'return', 2)} | {_min(r)} | {_col(r)} | {_m(r, 'route_completion', 2)} |"
        )
    lines.append("")

    # -- curves
    png = out / "learning_curves.png"
    present = {k: v for k, v in curves.items() if v.exists()}
    if present:
        learning_curves_png(present, png)
        lines += [
            "## Learning curves (each seed; returns and route completion per rollout)",
            "",
            f"![learning curves]({png.name})",
            "",
        ]

    for name, rows in tables.items():
        if rows:
            with (out / f"{name}.csv").open("w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=list(dict.fromkeys(k for row in rows for k in row)))
                w.writeheader()
                for row in rows:
                    w.writerow({k: (";".join(v) if isinstance(v, list) else v) for k, v in row.items()})
    doc = {"missing_episodes": missing, "tables": _finite(tables)}
    (out / "results.json").write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n")
    path = out / "results.md"
    path.write_text("\n".join(lines) + "\n")
    return path
