"""Separation-optimal beta (issue 16, item 4(b)): the (beta, f) that maximises ROC-AUC at 2 s on the calibration split.

For every frame the served model's heatmaps are fetched once (`/heatmaps`, float16), then
`/pora` scores the frame's candidate on those heatmaps for each (beta, weighting) of a grid;
only PORA's Cox adjustment `exp(beta dP_k) / exp(beta)` and the weighting f change. The
winner is chosen on the calibration networks and reported, with intervals, on the test ones
beside beta = 0 with the same f.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from service.contract.schemas import HeatmapsResponse, PoraResponse
from sim_client.clients import PoraClient
from sim_client.study.scoring import frame_scenes
from sim_client.study.stats import bootstrap, roc_auc

__all__ = ["beta_sweep", "choose_beta"]


def _dims(scene_json: str) -> tuple[dict[str, float], dict[str, float]]:
    from service.contract.schemas import Scene

    scene = Scene.model_validate_json(scene_json)
    la, wa = scene.ego.footprint
    feet = [p.footprint for p in scene.others] or [(4.6, 1.9)]
    return {"length_m": la, "width_m": wa}, {
        "max_length_m": max(f[0] for f in feet),
        "min_width_m": min(f[1] for f in feet),
    }


def beta_sweep(
    corpus: Path,
    labels: Sequence[dict[str, Any]],
    client: PoraClient,
    combos: Sequence[tuple[float, str]],
    progress: bool = True,
) -> np.ndarray:
    """PORA per frame and (beta, weighting), [frames, combos], on the served model's heatmaps."""
    from tqdm import tqdm

    out = np.zeros((len(labels), len(combos)))
    for i, (lab, scene_json) in enumerate(
        tqdm(frame_scenes(corpus, labels), total=len(labels), desc="beta sweep", unit="frame", disable=not progress)
    ):
        # Heatmaps fetched once and sent back with every (beta, weighting) as raw float16 bytes (the binary
        # form): no base64 to encode, send and decode per call, and float16's values either way.
        body = '{"scene":' + scene_json + ',"encoding":"raw-f16"}'
        hm = client.post_json("/heatmaps", body.encode(), HeatmapsResponse)
        heat = hm.model_dump_json(exclude={"request_id", "model"}, exclude_none=True)
        payload = hm.raw_bytes()
        av, parts = _dims(scene_json)
        fut = lab["future"]
        states = [
            {"t_s": t, "x": x, "y": y, "vx": vx, "vy": vy}
            for t, x, y, vx, vy in zip(fut["t_s"], fut["x"], fut["y"], fut["vx"], fut["vy"], strict=True)
        ]
        head = (
            '{"heatmaps":'
            + heat
            + ',"av":'
            + json.dumps(av)
            + ',"participants":'
            + json.dumps(parts)
            + ',"candidates":'
            + json.dumps([{"id": "actual", "states": states}])
        )
        calls = [
            client.start_binary(
                "/pora",
                (head + ',"params":' + json.dumps({"beta": b, "weighting": w}) + "}").encode(),
                payload,
                PoraResponse,
            )
            for b, w in combos
        ]
        out[i] = [c.result().results[0].score for c in calls]
    return out


def _roc2(scores: np.ndarray, labels: Sequence[dict[str, Any]], rows: np.ndarray) -> float:
    ttc = np.array(
        [np.nan if labels[i]["time_to_collision_s"] is None else labels[i]["time_to_collision_s"] for i in rows]
    )
    crash = np.array([labels[i]["kind"] == "crash" for i in rows])
    pos = crash & (ttc > 0) & (ttc <= 2.0 + 1e-9)
    keep = pos | ~crash
    return roc_auc(scores[rows][keep], pos[keep])


def choose_beta(
    scores: np.ndarray,
    labels: Sequence[dict[str, Any]],
    splits: dict[str, str],
    combos: Sequence[tuple[float, str]],
    n_boot: int = 500,
    seed: int = 0,
) -> dict[str, Any]:
    """The grid's ROC-AUC at 2 s per split, the calibration winner, and its test figure beside beta = 0."""
    split = np.array([splits[lab["network"]] for lab in labels])
    episodes = np.array([lab["episode_id"] for lab in labels])
    cal, test = np.flatnonzero(split == "calibration"), np.flatnonzero(split == "test")
    grid: list[dict[str, Any]] = []
    for j, (b, w) in enumerate(combos):
        grid.append(
            {
                "beta": b,
                "weighting": w,
                "calibration": _roc2(scores[:, j], labels, cal),
                "test": _roc2(scores[:, j], labels, test),
            }
        )
    finite = [g for g in grid if np.isfinite(g["calibration"])]
    if not finite:
        raise ValueError("the calibration split has no crash frame within 2 s and safe frame both")
    best = max(finite, key=lambda g: (g["calibration"], -g["beta"]))  # ties to the smaller beta
    j_best = combos.index((best["beta"], best["weighting"]))
    j_zero = combos.index((0.0, best["weighting"])) if (0.0, best["weighting"]) in combos else None

    def interval(j: int) -> list[float]:
        lo, hi = bootstrap(episodes[test], lambda r: _roc2(scores[:, j], labels, test[r]), n=n_boot, seed=seed)
        return [round(float(lo), 4), round(float(hi), 4)]

    res: dict[str, Any] = {
        "criterion": "ROC-AUC of 'collision within 2 s' (crash frames 0 < ttc <= 2 s vs safe frames), "
        "calibration split",
        "grid": [{k: (round(v, 4) if isinstance(v, float) else v) for k, v in g.items()} for g in grid],
        "chosen": {
            "beta": best["beta"],
            "weighting": best["weighting"],
            "calibration_roc_auc_2s": round(best["calibration"], 4),
        },
        "test": {"chosen": {"value": round(grid[j_best]["test"], 4), "ci95": interval(j_best)}},
        "frames": {"calibration": len(cal), "test": len(test)},
    }
    if j_zero is not None:
        res["test"]["beta_0"] = {"value": round(grid[j_zero]["test"], 4), "ci95": interval(j_zero)}
    return res
