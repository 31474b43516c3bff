"""The Cox beta from labelled collision episodes (the paper's first way): the use case behind `pora calibrate`
and the calibration of a trained model (`service.training.collisions`)."""

from __future__ import annotations

import numpy as np
import torch

from service.contract.errors import RequestError
from service.contract.schemas import CalibrationRequest, CalibrationResponse
from service.occupancy.grid import GridSpec
from service.risk.calibration import CalibrationResult, LabelledEpisode, calibrate_labelled
from service.risk.pora import PoraConfig, collision_terms
from service.risk.safety_box import BoxGeometry
from service.risk.trajectory import CandidateSpanError, CandidateStates, sample_candidates

__all__ = ["calibrate_request"]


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
        geo = GridSpec.of_set(hm)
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
