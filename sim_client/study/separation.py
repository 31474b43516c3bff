"""The separation study: how well each risk tells the frames before a collision from safe ones.

Per metric, over a set of frames (a split, and each family within it):

* `roc_auc_Hs`, `pr_auc_Hs` for H = 1, 2, 3 s: positives are crash-window frames with
  0 < time_to_collision_s <= H, negatives every safe-window frame; crash frames further out
  are left out.
* `kl`: KL(crash || safe) of the score histograms (`stats.kl_divergence`: 20 equal-width bins
  on [0, 1], counts + 0.5), crash = every crash-window frame (0.1-6.0 s before the collision).
* `lead_time_s`: the threshold is the one with 5 % of the safe frames above it; a crash
  window's lead time is the time to collision at its first frame above it (0 when none is:
  a missed collision); the mean over crash windows. `caught_share`: the share with an alarm.
* `alarms_per_catch`: windows with at least one frame above the threshold (crash and safe)
  per crash window with one; 1 is perfect, null when nothing is caught.

Each figure has a 95 % bootstrap interval over episodes (`stats.bootstrap`).
"""

from __future__ import annotations

import csv
import math
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sim_client.study.scoring import METRICS
from sim_client.study.stats import (
    bootstrap,
    kl_divergence,
    pr_auc,
    roc_auc,
    threshold_at_false_alarm_rate,
)

__all__ = ["FIGURES", "Frames", "assign_splits", "report", "write_frames_csv", "write_histograms"]

HORIZONS_S = (1, 2, 3)
FALSE_ALARM_RATE = 0.05
FIGURES: tuple[str, ...] = (
    "roc_auc_1s",
    "roc_auc_2s",
    "roc_auc_3s",
    "pr_auc_1s",
    "pr_auc_2s",
    "pr_auc_3s",
    "kl",
    "lead_time_s",
    "caught_share",
    "alarms_per_catch",
)
CSV_COLUMNS = (
    "episode_id",
    "family",
    "network",
    "split",
    "t_s",
    "time_to_collision_s",
    *METRICS,
    "window_id",
    "kind",
    "ego_id",
)


def assign_splits(networks: Sequence[str], test: Sequence[str] | None = None) -> dict[str, str]:
    """network -> "calibration" | "test": the named test networks, else every second one in sorted order."""
    names = sorted(set(networks))
    if test:
        missing = sorted(set(test) - set(names))
        if missing:
            raise ValueError(f"--test-networks: not in the corpus: {missing}")
        return {n: "test" if n in test else "calibration" for n in names}
    return {n: "test" if i % 2 == 1 else "calibration" for i, n in enumerate(names)}


class Frames:
    """Column arrays of scored frames."""

    def __init__(self, rows: Sequence[dict[str, Any]]) -> None:
        self.rows = list(rows)
        self.episode = np.array([r["episode_id"] for r in rows])
        self.family = np.array([r["family"] for r in rows])
        self.split = np.array([r.get("split", "") for r in rows])
        self.kind = np.array([r["kind"] for r in rows])
        self.window = np.array([r["window_id"] for r in rows])
        ttc = [r["time_to_collision_s"] for r in rows]
        self.ttc = np.array([np.nan if v is None or v == "" else float(v) for v in ttc])
        self.scores = {m: np.array([float(r[m]) for r in rows]) for m in METRICS}

    def __len__(self) -> int:
        return len(self.rows)


def _figures(f: Frames, metric: str, rows: np.ndarray) -> np.ndarray:
    """The figures of one metric over the given rows (indices, repeats allowed)."""
    s = f.scores[metric][rows]
    crash = f.kind[rows] == "crash"
    safe = ~crash
    ttc = f.ttc[rows]
    out = []
    for kind in ("roc", "pr"):
        for h in HORIZONS_S:
            pos = crash & (ttc > 0) & (ttc <= h + 1e-9)
            keep = pos | safe
            fn = roc_auc if kind == "roc" else pr_auc
            out.append(fn(s[keep], pos[keep]))
    out.append(kl_divergence(s[crash], s[safe]))
    tau = threshold_at_false_alarm_rate(s[safe], FALSE_ALARM_RATE)
    win = f.window[rows]
    # Window-level figures count a window drawn twice by the bootstrap once.
    alarm = s > tau
    crash_ids = np.unique(win[crash])
    leads, caught = [], 0
    for w in crash_ids:
        m = (win == w) & crash
        hit = m & alarm
        lead = float(ttc[hit].max()) if hit.any() else 0.0
        caught += bool(hit.any())
        leads.append(lead)
    safe_alarmed = len(np.unique(win[safe & alarm]))
    out.append(float(np.mean(leads)) if leads else math.nan)
    out.append(caught / len(crash_ids) if len(crash_ids) else math.nan)
    out.append((caught + safe_alarmed) / caught if caught else math.nan)
    return np.asarray(out, dtype=np.float64)


def _clean(v: float) -> float | None:
    return None if not math.isfinite(v) else round(float(v), 4)


def _block(f: Frames, metric: str, rows: np.ndarray, n_boot: int, seed: int) -> dict[str, Any]:
    value = _figures(f, metric, rows)
    lo, hi = bootstrap(f.episode[rows], lambda r: _figures(f, metric, rows[r]), n=n_boot, seed=seed)
    return {name: {"value": _clean(value[i]), "ci95": [_clean(lo[i]), _clean(hi[i])]} for i, name in enumerate(FIGURES)}


def report(f: Frames, split: str, n_boot: int = 500, seed: int = 0) -> dict[str, Any]:
    """separation.json for one split: per metric, overall and per family."""
    rows = np.flatnonzero(f.split == split)
    fams = sorted(set(f.family[rows].tolist()))
    metrics: dict[str, Any] = {}
    for mi, m in enumerate(METRICS):
        block_seed = seed * 1000 + mi
        metrics[m] = {
            "overall": _block(f, m, rows, n_boot, block_seed),
            "families": {
                fam: _block(f, m, rows[f.family[rows] == fam], n_boot, block_seed + zlib.crc32(fam.encode()) % 997)
                for fam in fams
            },
        }
    crash = f.kind[rows] == "crash"
    return {
        "split": split,
        "episodes": len(set(f.episode[rows].tolist())),
        "networks": sorted({r["network"] for r in (f.rows[i] for i in rows)}),
        "frames": {"crash": int(crash.sum()), "safe": int((~crash).sum())},
        "windows": {
            "crash": len(set(f.window[rows][crash].tolist())),
            "safe": len(set(f.window[rows][~crash].tolist())),
        },
        "definitions": {
            "kl": "KL(crash || safe), nats; 20 equal-width bins on [0, 1], counts + 0.5",
            "lead_time_s": "mean over crash windows of the time to collision at the first frame above the "
            "5 % false-alarm threshold of the safe frames; 0 for a missed collision",
            "alarms_per_catch": "windows (crash and safe) with a frame above that threshold per crash window with one",
            "ci95": f"2.5-97.5 percentiles over {n_boot} bootstrap resamples of episodes",
        },
        "metrics": metrics,
    }


def write_frames_csv(path: Path, rows: Sequence[dict[str, Any]]) -> None:
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(CSV_COLUMNS)
        for r in rows:
            ttc = r["time_to_collision_s"]
            w.writerow(
                [
                    r["episode_id"],
                    r["family"],
                    r["network"],
                    r["split"],
                    r["t_s"],
                    "" if ttc is None else ttc,
                    *(f"{float(r[m]):.6f}" for m in METRICS),
                    r["window_id"],
                    r["kind"],
                    r["ego_id"],
                ]
            )


def read_frames_csv(path: Path) -> list[dict[str, Any]]:
    with path.open() as fh:
        return list(csv.DictReader(fh))


def write_histograms(out: Path, f: Frames, split: str, kl_by_metric: dict[str, float | None]) -> list[Path]:
    """One PNG per metric: safe against crash score densities (the paper's distribution figure)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = f.split == split
    crash, safe = rows & (f.kind == "crash"), rows & (f.kind == "safe")
    edges = [i / 20 for i in range(21)]
    paths = []
    for m in METRICS:
        fig, ax = plt.subplots(figsize=(5, 3.2))
        ax.hist(f.scores[m][safe], bins=edges, density=True, alpha=0.6, label="safe", color="tab:blue")
        ax.hist(f.scores[m][crash], bins=edges, density=True, alpha=0.6, label="crash (0-6 s before)", color="tab:red")
        kl = kl_by_metric.get(m)
        ax.set_title(f"{m} ({split} split): KL = {kl if kl is not None else 'n/a'}")
        ax.set_xlabel("risk")
        ax.set_ylabel("density")
        ax.legend()
        fig.tight_layout()
        p = out / f"hist_{m}.png"
        fig.savefig(p, dpi=100)
        plt.close(fig)
        paths.append(p)
    return paths
