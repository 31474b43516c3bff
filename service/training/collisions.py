"""Collision episodes from a dataset, and the Cox beta calibrated on them (the paper's first way).

An episode is a sample whose perspective participant ("AV") collides within the heatmap horizon
after t0. Two labels (SPEC section 10: collisions are SUMO's own, cross-checked by footprint
overlap):

* `sumo` (the default): SUMO's collision list, which the platform records per simulation job
  (`sim_client.dataset`): the AV is the collider or the victim, and the label is SUMO's time.
* `overlap`: the AV's recorded footprint overlaps another participant's (oriented rectangles,
  separating-axis test), labelled with the first overlapping step. This also finds contacts
  SUMO does not report (its lane-change and merge sideswipes are not collisions to it).

For each, the model's heatmaps at t0, the AV's recorded future states and the collision time
form a `CalibrationEpisode`; `calibrate_request` (the `pora calibrate` core) then picks beta so
that PORA peaks at the collision step in as many episodes as possible and is largest there.
Training datasets only: holdout data is never calibrated on.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
from tqdm import tqdm

from service.contract.schemas import (
    AVDimensions,
    CalibrationEpisode,
    CalibrationRequest,
    CandidateState,
    ParticipantDimensions,
)
from service.occupancy.av2_format import AV_TRACK_ID, OBSERVED_STEPS, STEP_S, read_scenario
from service.occupancy.grid import GridSpec
from service.occupancy.ground_truth import find_sample_files, footprints_at
from service.occupancy.prediction import default_offsets, predict_scenes
from service.occupancy.predictor import Predictor
from service.occupancy.rectangles import overlap
from service.training.cache import sample_dirs
from service.training.calibrate import calibrate_request

__all__ = [
    "CollisionLabels",
    "calibrate_beta",
    "find_overlap_episodes",
    "find_sumo_collision_episodes",
    "sumo_collisions",
]

CollisionLabels = Literal["sumo", "overlap"]


def find_overlap_episodes(root: Path, horizon_s: float = 3.0, progress: bool = True) -> list[dict[str, Any]]:
    """[{"sample", "t_after_t0_s"}]: samples whose AV first overlaps someone within `horizon_s` after t0."""
    hits = []
    t0 = OBSERVED_STEPS - 1
    for d in tqdm(sample_dirs(root), desc=f"collisions {Path(root).name}", unit="sample", disable=not progress):
        s = read_scenario(find_sample_files(d)[0])
        av = s.track(AV_TRACK_ID)
        for k in range(1, round(horizon_s / STEP_S) + 1):
            i = av.at(t0 + k)
            if i is None:
                break
            xy, hd, ln, wd = footprints_at(s, t0 + k)
            near = np.flatnonzero(np.hypot(xy[:, 0] - av.x[i], xy[:, 1] - av.y[i]) < 15.0)
            av_box = (av.x[i], av.y[i], av.heading[i], av.length_m or 4.6, av.width_m or 1.9)
            if overlap(*av_box, xy[near, 0], xy[near, 1], hd[near], ln[near], wd[near]).any():
                hits.append({"sample": str(d), "t_after_t0_s": round(k * STEP_S, 3)})
                break
    return hits


def sumo_collisions(root: Path, manifest: dict[str, Any] | None = None) -> list[dict[str, Any]]:
    """SUMO's collisions while a dataset was built: [{"job", "time_s", "collider", "victim", ...}].

    From the manifest's `collision_events` (`manifest`: the dataset's, when the caller has read
    it already), or, for a dataset written before the manifest carried them, from the per-job
    records the build resumes from (`.jobs/*.json`).
    """
    root = Path(root)
    path = root / "manifest.json"
    if manifest is None and path.exists():
        manifest = json.loads(path.read_text())
    events = (manifest or {}).get("collision_events")
    if events is not None:
        return list(events)
    out = []
    for f in sorted((root / ".jobs").glob("*.json")):
        rec = json.loads(f.read_text())
        out += [{"job": rec["key"], **c} for c in rec.get("collisions", [])]
    return out


def find_sumo_collision_episodes(
    root: Path, horizon_s: float = 3.0, exclude_scenarios: Sequence[str] = ()
) -> list[dict[str, Any]]:
    """[{"sample", "t_after_t0_s", "collision"}]: samples whose AV is in one of SUMO's collisions
    within `horizon_s` after t0 (the first such collision), labelled with SUMO's time.

    Samples are matched through the manifest: the job (scenario, level, seed), the focal vehicle
    and t0 in simulation time.
    """
    root = Path(root)
    manifest = root / "manifest.json"
    if not manifest.exists():
        raise FileNotFoundError(f"{root}: no manifest.json, so no SUMO collision list to label with")
    record = json.loads(manifest.read_text())  # a few MB for a 20,000-sample dataset: read once
    samples = record["samples"]
    by_job: dict[str, list[dict[str, Any]]] = {}
    for c in sumo_collisions(root, record):
        by_job.setdefault(c["job"], []).append(c)
    hits = []
    for smp in samples:
        if smp["scenario"] in exclude_scenarios:
            continue
        seed = smp["id"].rsplit("-t", 1)[0].rsplit("-", 1)[-1]  # <scenario>-<level>-s<seed>-t<step>-<vehicle>
        job = f"{smp['scenario']}__{smp['level']}__{seed}"
        av = smp["focal_vehicle"]
        leads = [
            (round(c["time_s"] - smp["t0_sim_s"], 3), c)
            for c in by_job.get(job, [])
            if av in (c["collider"], c["victim"]) and 0.0 < c["time_s"] - smp["t0_sim_s"] <= horizon_s + 1e-9
        ]
        if leads and (root / smp["id"]).is_dir():
            lead, c = min(leads, key=lambda x: x[0])
            hits.append({"sample": str(root / smp["id"]), "t_after_t0_s": lead, "collision": c})
    return hits


def _episode(sample: Path, collision_after_s: float, predictor: Predictor) -> CalibrationEpisode:
    from service.occupancy.ground_truth import load_sample

    scene, _, _ = load_sample(sample, history_steps=20)
    pred = predict_scenes(predictor, [scene], GridSpec(), default_offsets())[0]  # the served defaults
    s = read_scenario(find_sample_files(sample)[0])
    av = s.track(AV_TRACK_ID)
    fut = av.timestep > OBSERVED_STEPS - 1
    states = [
        CandidateState(
            t_s=round(float(st) * STEP_S, 6), x=float(x), y=float(y), vx=float(vx), vy=float(vy), heading=float(h)
        )
        for st, x, y, vx, vy, h in zip(
            av.timestep[fut], av.x[fut], av.y[fut], av.vx[fut], av.vy[fut], av.heading[fut], strict=True
        )
    ]
    others = scene.others
    feet = [p.footprint for p in others] or [(4.6, 1.9)]
    ego = scene.ego.footprint
    return CalibrationEpisode(
        id=sample.name,
        heatmaps=pred.to_set(),
        av=AVDimensions(length_m=ego[0], width_m=ego[1]),
        participants=ParticipantDimensions(max_length_m=max(f[0] for f in feet), min_width_m=min(f[1] for f in feet)),
        trajectory=states,
        collision_t_s=scene.t0 + collision_after_s,
    )


MIN_EPISODES = 10  # fewer collision episodes than this: the fit is recorded, the SPEC default beta is kept


def calibrate_beta(
    datasets: Sequence[Path],
    predictor: Predictor,
    progress: bool = True,
    beta_max: float = 10.0,
    beta_step: float = 0.05,
    min_episodes: int = MIN_EPISODES,
    min_lead_s: float = 0.25,
    labels: CollisionLabels = "sumo",
    exclude_scenarios: Sequence[str] = (),
) -> dict[str, Any]:
    """The calibrated-params record for a manifest (beta, the criterion's figures, the episodes used).

    `labels`: whose collisions make the episodes (module docstring). With fewer than
    `min_episodes` episodes the fitted value is recorded as `beta_fit` but not served: `beta`
    stays the SPEC default 1.0 and `calibrated` is false.
    """
    if labels == "sumo":
        found_all = [
            h for d in datasets for h in find_sumo_collision_episodes(Path(d), exclude_scenarios=exclude_scenarios)
        ]
        source = "SUMO's collision list (collider or victim), labelled with SUMO's collision time"
    else:
        found_all = [
            h
            for d in datasets
            for h in find_overlap_episodes(Path(d), progress=progress)
            if not any(Path(h["sample"]).name.startswith(f"{x}-") for x in exclude_scenarios)
        ]
        source = "samples whose AV footprint overlaps another's, labelled with the first overlapping step"
    # An overlap before the first heatmap step (t1 - dt/2 = 0.25 s) is a collision already under way
    # at t0: no heatmap step can be "the collision step", so the criterion cannot use it.
    found = [h for h in found_all if h["t_after_t0_s"] >= min_lead_s]
    if not found:
        return {
            "beta": 1.0,
            "calibrated": False,
            "episodes": 0,
            "labels": labels,
            "note": f"no collision episodes ({source}) in the calibration data; SPEC default kept",
        }
    eps = [_episode(Path(h["sample"]), h["t_after_t0_s"], predictor) for h in found]
    resp, _ = calibrate_request(CalibrationRequest(episodes=eps, beta_max=beta_max, beta_step=beta_step))
    enough = len(eps) >= min_episodes
    grid = np.asarray(resp.curve["beta"])

    def at(key: str) -> dict[str, float]:
        vals = np.asarray(resp.curve[key])
        picks = (0.0, 0.5, 1.0, 2.0, 5.0, 10.0)
        return {str(b): round(float(vals[int(np.argmin(np.abs(grid - b)))]), 4) for b in picks}

    return {
        "beta": resp.beta if enough else 1.0,
        "calibrated": enough,
        "beta_fit": resp.beta,
        "min_episodes": min_episodes,
        "method": "labelled episodes (paper's constrained criterion)",
        "labels": labels,
        "episodes": len(eps),
        "overlapping_at_t0_skipped": len(found_all) - len(found),
        "satisfied_share": resp.satisfied_share,
        "curve": {"satisfied_share": at("satisfied_share"), "mean_risk_at_collision": at("mean_risk")},
        "mean_risk_at_collision": resp.mean_risk_at_collision,
        "episode_ids": [Path(h["sample"]).name for h in found],
        "datasets": [str(d) for d in datasets],
        "excluded_scenarios": list(exclude_scenarios),
        "note": f"episodes: {source}, 0.25-3 s after t0"
        + ("" if enough else f"; fewer than {min_episodes}: the fit is not served, beta stays 1.0"),
    }
