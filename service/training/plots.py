"""Evaluation figures: reliability diagrams and example heatmaps (PNG, matplotlib Agg)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

__all__ = ["example_heatmaps_png", "learning_curves_png", "reliability_png"]


def reliability_png(result: Mapping[str, Any], out: Path) -> None:
    names = list(result["datasets"])
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 4), squeeze=False)
    for ax, name in zip(axes[0], names, strict=True):
        rel = result["datasets"][name]["reliability"]
        ax.plot([0, 1], [0, 1], color="grey", lw=0.8, ls="--")
        for pname, r in rel.items():
            mp, fr = np.array(r["mean_pred"], float), np.array(r["freq"], float)
            ok = np.isfinite(mp) & (np.array(r["count"]) >= 50)
            ece = result["datasets"][name]["predictors"][pname]["mean"]["ece"]
            ax.plot(mp[ok], fr[ok], marker="o", ms=3, label=f"{pname} (ECE {ece:.2g})")
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("predicted probability")
        ax.set_ylabel("observed frequency")
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)
        ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def example_heatmaps_png(examples: Sequence[Mapping[str, Any]], out: Path, steps: Sequence[int] = (0, 2, 5)) -> None:
    if not examples:
        return
    preds = list(examples[0]["preds"])
    cols = len(steps) * (len(preds) + 1)
    fig, axes = plt.subplots(len(examples), cols, figsize=(1.6 * cols, 1.8 * len(examples)), squeeze=False)
    for r, ex in enumerate(examples):
        c = 0
        for k in steps:
            panels = [("truth", ex["target"][k])] + [(p, ex["preds"][p][k]) for p in preds]
            for label, img in panels:
                ax = axes[r][c]
                ax.imshow(~ex["drivable"], cmap="Greys", alpha=0.25, origin="lower")
                ax.imshow(np.ma.masked_less(img, 1e-3), cmap="inferno", vmin=0, vmax=1, origin="lower")
                ax.set_xticks([])
                ax.set_yticks([])
                if r == 0:
                    ax.set_title(f"{label} t+{(k + 1) * 0.5:.1f}s", fontsize=7)
                c += 1
    fig.suptitle("occupancy on the 192 x 192 ego grid (x right = ahead; grey = off the drivable area)", fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def learning_curves_png(curves: Mapping[str, Sequence[Sequence[tuple[float, float]]]], out: Path) -> None:
    """curves: label -> runs -> (wall_s, val_bce) points."""
    fig, ax = plt.subplots(figsize=(6, 4))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (label, runs) in enumerate(curves.items()):
        for j, run in enumerate(runs):
            if run:
                x, y = zip(*run, strict=True)
                ax.plot(
                    np.array(x) / 60, y, color=colours[i % len(colours)], alpha=0.8, label=label if j == 0 else None
                )
    ax.set_xlabel("wall time (min, this CPU)")
    ax.set_ylabel("validation BCE")
    ax.set_yscale("log")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
