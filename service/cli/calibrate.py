"""`pora calibrate EPISODES.json`: the Cox beta from labelled collision episodes (the paper's first way)."""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

from service.cli.io import load_request, run_guarded
from service.contract.errors import RequestError
from service.contract.schemas import CalibrationRequest, CalibrationResponse
from service.risk.av_centred import HeatmapGeometry
from service.risk.calibration import CalibrationResult, LabelledEpisode, calibrate_labelled
from service.risk.pora import PoraConfig, collision_terms
from service.risk.safety_box import BoxGeometry
from service.risk.trajectory import CandidateSpanError, CandidateStates, sample_candidates

__all__ = ["calibrate_request", "register"]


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


def _episode_terms(req: CalibrationRequest) -> list[LabelledEpisode]:
    out = []
    prm = req.params
    cfg = PoraConfig(0.0, prm.reaction_time_s, prm.decel_mps2, prm.weighting, prm.resolution_m)
    for i, ep in enumerate(req.episodes):
        hm = ep.heatmaps
        times = np.asarray(hm.times_s)
        dt = float(np.diff(times).mean()) if times.size > 1 else 1.0
        k_c = int(np.argmin(np.abs(times - ep.collision_t_s)))
        if abs(times[k_c] - ep.collision_t_s) > dt / 2 + 1e-9:
            raise RequestError(
                f"episodes[{i}].collision_t_s",
                f"{ep.collision_t_s:g} lies outside the heatmap times [{times[0]:g}, {times[-1]:g}]",
            )
        t = np.array([s["t_s"] for s in ep.trajectory])
        st = np.array([[s["x"], s["y"], s["vx"], s["vy"], s.get("heading")] for s in ep.trajectory], dtype=np.float64)
        try:
            sampled = sample_candidates(CandidateStates.from_rows([t], [st]), times, [ep.id or f"episode {i}"])
        except CandidateSpanError as exc:
            raise RequestError(f"episodes[{i}].trajectory", str(exc)) from None
        geo = HeatmapGeometry(
            hm.resolution_m, hm.x_min, hm.y_min, hm.rows, hm.cols, hm.frame.origin_x, hm.frame.origin_y, hm.frame.yaw
        )
        box = BoxGeometry(ep.av.length_m, ep.av.width_m, ep.participants.max_length_m, ep.participants.min_width_m)
        terms = collision_terms(
            torch.as_tensor(hm.array()), geo, sampled.position, sampled.velocity, sampled.heading, box, cfg
        )
        k = len(times)
        out.append(
            LabelledEpisode(
                p_collision=terms.p_collision[0].reshape(k, -1).numpy(),
                h=terms.h[0].reshape(k, -1).numpy(),
                collision_step=k_c,
            )
        )
    return out


def calibrate_request(req: CalibrationRequest) -> tuple[CalibrationResponse, CalibrationResult]:
    result = calibrate_labelled(_episode_terms(req), req.beta_max, req.beta_step)
    resp = CalibrationResponse(
        beta=result.beta,
        satisfied_share=result.satisfied_share,
        mean_risk_at_collision=result.mean_risk_at_collision,
        episodes=len(req.episodes),
        curve={
            "beta": result.betas.tolist(),
            "satisfied_share": result.shares.tolist(),
            "mean_risk": result.mean_risks.tolist(),
        },
    )
    return resp, result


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
    def go() -> None:
        req = load_request(args.episodes, CalibrationRequest)
        resp, result = calibrate_request(req)
        if args.plot:
            _plot(result, args.plot)
        sys.stdout.write(resp.model_dump_json(indent=2) + "\n")

    return run_guarded(go)
