"""Monte Carlo evaluation tables (the paper's layout) and learning curves.

Per controller, scenario kind (urban, highway, and mixed = both) and demand level: average
conflicts per episode, evaluation average and minimum return, and collisions per 100
episodes, each with a 95 % confidence interval (Student's t for means, Wilson for the
collision rate; a minimum has none, so its interval is the bootstrap's 2.5-97.5 % range).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from sim_client.rl import EpisodeRecord

__all__ = ["learning_curves_png", "mean_ci", "summarise", "trailing_mean", "wilson", "write_tables"]


def mean_ci(x: Sequence[float] | np.ndarray) -> tuple[float, float]:
    """Mean and the half-width of its 95 % Student's t interval (nan with fewer than 2)."""
    a = np.asarray(x, dtype=float)
    if a.size < 2:
        return (float(a.mean()) if a.size else float("nan")), float("nan")
    return float(a.mean()), float(stats.t.ppf(0.975, a.size - 1) * a.std(ddof=1) / math.sqrt(a.size))


def wilson(k: int, n: int) -> tuple[float, float]:
    """The 95 % Wilson interval of a proportion k / n (clipped to [0, 1] against rounding)."""
    if n == 0:
        return float("nan"), float("nan")
    z = 1.959963984540054
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(centre - half, 0.0), min(centre + half, 1.0)


def _bootstrap_min(x: np.ndarray, seed: int = 0, draws: int = 2000) -> tuple[float, float]:
    if x.size < 2:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    mins = rng.choice(x, size=(draws, x.size), replace=True).min(axis=1)
    return float(np.percentile(mins, 2.5)), float(np.percentile(mins, 97.5))


def summarise(records: Sequence[EpisodeRecord]) -> list[dict[str, Any]]:
    rows = []
    controllers = sorted({r.controller for r in records})
    levels = sorted({r.level for r in records})
    for c in controllers:
        for kind in ("mixed", "urban", "highway"):
            for level in [*levels, "all"]:
                sel = [
                    r
                    for r in records
                    if r.controller == c
                    and (kind == "mixed" or r.kind == kind)
                    and (level == "all" or r.level == level)
                ]
                if not sel:
                    continue
                conf = np.array([r.conflicts for r in sel], dtype=float)
                ret = np.array([r.episode_return for r in sel], dtype=float)
                col = sum(r.collision for r in sel)
                cm, chalf = mean_ci(conf)
                rm, rhalf = mean_ci(ret)
                lo, hi = wilson(col, len(sel))
                mlo, mhi = _bootstrap_min(ret)
                # Beside the conflicts, so that a stopped controller cannot pass for a safe one.
                rcm, rchalf = mean_ci(np.array([r.route_completion for r in sel], dtype=float))
                spm, sphalf = mean_ci(np.array([r.mean_speed_mps for r in sel], dtype=float))
                rows.append(
                    {
                        "controller": c,
                        "kind": kind,
                        "level": level,
                        "episodes": len(sel),
                        "conflicts_mean": cm,
                        "conflicts_ci95": chalf,
                        "return_mean": rm,
                        "return_ci95": rhalf,
                        "return_min": float(ret.min()),
                        "return_min_lo": mlo,
                        "return_min_hi": mhi,
                        "collisions_per_100": 100.0 * col / len(sel),
                        "collisions_lo": 100.0 * lo,
                        "collisions_hi": 100.0 * hi,
                        "arrived_share": float(np.mean([r.arrived for r in sel])),
                        "route_completion_mean": rcm,
                        "route_completion_ci95": rchalf,
                        "mean_speed_mps": spm,
                        "mean_speed_ci95": sphalf,
                    }
                )
    return rows


def _fmt(m: float, half: float) -> str:
    return f"{m:.3f}" if not math.isfinite(half) else f"{m:.3f} ± {half:.3f}"


def write_tables(records: Sequence[EpisodeRecord], out_dir: Path, title: str = "Monte Carlo evaluation") -> Path:
    """episodes.csv, summary.csv and results.md (the paper's layout) under out_dir."""
    out_dir.mkdir(parents=True, exist_ok=True)
    with (out_dir / "episodes.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(asdict(records[0]).keys()))
        w.writeheader()
        for r in records:
            w.writerow(asdict(r))
    rows = summarise(records)
    with (out_dir / "summary.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0].keys()))
        w.writeheader()
        w.writerows(rows)
    lines = [
        f"# {title}",
        "",
        "Means with 95 % confidence half-widths (Student's t); collisions per 100 episodes "
        "with a Wilson 95 % interval; the minimum return with a bootstrap 95 % range.",
        "",
    ]
    for kind in ("mixed", "urban", "highway"):
        sub = [r for r in rows if r["kind"] == kind and r["level"] == "all"]
        if not sub:
            continue
        lines += [
            f"## {kind}",
            "",
            "| controller | episodes | avg conflicts / episode | eval avg return | "
            "eval min return | collisions / 100 episodes | arrived | route completion | mean speed (m/s) |",
            "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
        ]
        for row in sub:
            lines.append(
                f"| {row['controller']} | {row['episodes']} | {_fmt(row['conflicts_mean'], row['conflicts_ci95'])} | "
                f"{_fmt(row['return_mean'], row['return_ci95'])} | {row['return_min']:.3f} "
                f"[{row['return_min_lo']:.3f}, {row['return_min_hi']:.3f}] | {row['collisions_per_100']:.1f} "
                f"[{row['collisions_lo']:.1f}, {row['collisions_hi']:.1f}] | {row['arrived_share']:.2f} | "
                f"{_fmt(row['route_completion_mean'], row['route_completion_ci95'])} | "
                f"{_fmt(row['mean_speed_mps'], row['mean_speed_ci95'])} |"
            )
        lines.append("")
    lines += [
        "## per demand level",
        "",
        "| controller | kind | level | episodes | conflicts | return | collisions / 100 | route completion "
        "| mean speed (m/s) |",
        "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for row in rows:
        if row["level"] != "all":
            lines.append(
                f"| {row['controller']} | {row['kind']} | {row['level']} | {row['episodes']} | "
                f"{_fmt(row['conflicts_mean'], row['conflicts_ci95'])} | {_fmt(row['return_mean'], row['return_ci95'])}"
                f" | {row['collisions_per_100']:.1f} | {row['route_completion_mean']:.2f} "
                f"| {row['mean_speed_mps']:.1f} |"
            )
    lines += _stress_table(records)
    path = out_dir / "results.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def _stress_table(records: Sequence[EpisodeRecord]) -> list[str]:
    """Collisions per 100 episodes (Wilson 95 %) and conflicts per controller, stress family and
    severity, when any episode ran under a family (the paper's stress-family table)."""
    cells = sorted({(r.family, r.severity) for r in records if r.family != "none"})
    if not cells:
        return []
    out = [
        "## stress families",
        "",
        "| controller | family | severity | episodes | collisions / 100 | conflicts / episode | route completion |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for c in sorted({r.controller for r in records}):
        for fam, sev in cells:
            sel = [r for r in records if r.controller == c and r.family == fam and r.severity == sev]
            if not sel:
                continue
            k = sum(r.collision for r in sel)
            lo, hi = wilson(k, len(sel))
            conf, conf_h = mean_ci([float(r.conflicts) for r in sel])
            comp, comp_h = mean_ci([r.route_completion for r in sel])
            out.append(
                f"| {c} | {fam} | {sev:g} | {len(sel)} | {100 * k / len(sel):.1f} [{100 * lo:.1f}, {100 * hi:.1f}] | "
                f"{_fmt(conf, conf_h)} | {_fmt(comp, comp_h)} |"
            )
    out.append("")
    return out


def trailing_mean(t: Sequence[float], values: Sequence[float], weights: Sequence[float], window: float) -> np.ndarray:
    """At each t[i], the mean of the values with t in (t[i] - window, t[i]], weighted (a rollout by its
    episodes: the mean over the episodes that ended in the window). t ascending; NaN where no weight."""
    tt, v, w = (np.asarray(a, dtype=np.float64) for a in (t, values, weights))
    cw, cwv = np.concatenate([[0.0], np.cumsum(w)]), np.concatenate([[0.0], np.cumsum(w * v)])
    lo = np.searchsorted(tt, tt - window, side="right")
    hi = np.arange(1, len(tt) + 1)
    tot = cw[hi] - cw[lo]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(tot > 0, (cwv[hi] - cwv[lo]) / tot, np.nan)


def learning_curves_png(curves: dict[str, Path], out: Path, window_steps: float = 5000.0) -> Path:
    """Average return, minimum return, conflicts and (where the run logged them) route completion
    and mean speed of each run's curves.csv: per rollout (faint) and over the episodes of the last
    `window_steps` decision steps (bold), one colour per metric and one line style per seed. A
    return that rises because the car stopped shows as completion and speed falling to zero."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = (
        ("mean_return", "average return"),
        ("min_return", "minimum return"),
        ("mean_conflicts", "conflicts per episode"),
        ("route_completion", "route completion"),
        ("mean_speed_mps", "mean speed (m/s)"),
    )

    def parts(name: str) -> tuple[str, str]:
        """`pora-seed1` -> ("pora", "1"); a name without a seed is its own group."""
        group, _, seed = name.rpartition("-seed")
        return (group, seed) if group else (name, "")

    colours = {g: f"C{i % 10}" for i, g in enumerate(sorted({parts(n)[0] for n in curves}))}
    styles = ("-", "--", ":", "-.")
    fig, axes = plt.subplots(1, len(panels), figsize=(4.3 * len(panels), 3.6))
    for name, path in curves.items():
        if not path.exists():
            continue
        with path.open() as f:
            rows = [r for r in csv.DictReader(f) if float(r.get("episodes") or 1) > 0]
        if not rows:
            continue
        group, seed = parts(name)
        colour = colours[group]
        style = styles[int(seed) % len(styles)] if seed.isdigit() else "-"
        t = [int(r["timesteps"]) for r in rows]
        episodes = [float(r.get("episodes") or 1) for r in rows]
        for ax, (key, _label) in zip(axes, panels, strict=True):
            if key in rows[0]:  # runs from before the progress reward have no completion or speed
                v = [float(r[key]) for r in rows]
                ax.plot(t, v, color=colour, lw=0.5, alpha=0.15)
                ax.plot(t, trailing_mean(t, v, episodes, window_steps), color=colour, ls=style, lw=1.6, label=name)
    for ax, (_key, label) in zip(axes, panels, strict=True):
        ax.set_xlabel("decision steps")
        ax.set_title(f"{label} (bold: last {window_steps:,.0f} steps' episodes)", fontsize=9)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
