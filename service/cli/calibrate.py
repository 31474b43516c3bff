"""`pora calibrate EPISODES.json`: the Cox beta from labelled collision episodes (the paper's first way)."""

from __future__ import annotations

import argparse
import sys

from service.cli.io import load_request
from service.contract.schemas import CalibrationRequest
from service.risk.calibration import CalibrationResult
from service.training.calibrate import calibrate_request

__all__ = ["register"]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "calibrate",
        help="calibrate the Cox beta from labelled collision episodes",
        description=(
            "Read {'episodes': [{'heatmaps', 'av', 'participants', 'trajectory', 'collision_t_s'}], "
            "'beta_max', 'beta_step', 'params'} and print the beta that makes PORA peak at the known "
            "collision step in as many episodes as possible, then maximises the risk there (the paper's "
            "constrained criterion), with the whole search curve."
        ),
    )
    p.add_argument("episodes", help="episodes JSON file, or - for standard input")
    p.add_argument("--plot", metavar="PNG", help="also draw the search curve")
    p.set_defaults(func=_run)


def _plot(result: CalibrationResult, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(result.betas, result.shares, label="share peaking at the collision step")
    ax.plot(result.betas, result.mean_risks, label="mean PORA at the collision step")
    ax.axvline(result.beta, color="k", ls="--", lw=0.8, label=f"beta* = {result.beta:.2f}")
    ax.set_xlabel("beta")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _run(args: argparse.Namespace) -> int:
    req = load_request(args.episodes, CalibrationRequest)
    resp, result = calibrate_request(req)
    if args.plot:
        _plot(result, args.plot)
    sys.stdout.write(resp.model_dump_json(indent=2) + "\n")
    return 0
