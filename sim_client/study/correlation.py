"""dP against relative motion (the paper's correlation table; issue 16, item 5).

For each frame, the served `/pora` names the peak cell (step k, world position p) of the
frame's candidate (the ego's actual future). With the served heatmaps (`/heatmaps`),

    dP = H_k(p) - H_{k-1}(p')

where p' is p carried to the AV frame at t_{k-1} (the same AV-relative offset, SPEC 6.7), and
the participant occupying the peak cell at t_k (its recorded footprint contains p; else the
nearest centre within 10 m) gives dd = d_k - d_{k-1}, the change of its centre-to-centre
distance to the ego. Frames whose PORA is below 0.01 (no participant's occupancy to speak
of), whose peak is at k = 1 (no Cox term there) or that no participant occupies are left out
and counted. Per family: Pearson r with a Fisher-z 95 % interval (z +- 1.96 / sqrt(n - 3));
pooled: the (n - 3)-weighted mean of z, back-transformed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from service.contract.schemas import HeatmapsResponse, PoraResponse
from service.occupancy.av2_format import read_scenario
from service.occupancy.ground_truth import find_sample_files
from sim_client.clients import PoraClient
from sim_client.study.scoring import frame_scenes, request_bodies

__all__ = ["fisher_summary", "frame_pairs", "sample_world"]

OCCUPANT_RADIUS_M = 10.0
MIN_SCORE = 0.01  # below it the peak cell is numerical dust, not a participant's occupancy


def sample_world(heat: np.ndarray, hm: HeatmapsResponse, xy: np.ndarray) -> float:
    """Bilinear H(x, y) of one [rows, cols] map at a world point; 0 outside the extent."""
    c, s = math.cos(hm.frame.yaw), math.sin(hm.frame.yaw)
    dx, dy = xy[0] - hm.frame.origin_x, xy[1] - hm.frame.origin_y
    fx, fy = c * dx + s * dy, -s * dx + c * dy
    col = (fx - hm.x_min) / hm.resolution_m - 0.5
    row = (fy - hm.y_min) / hm.resolution_m - 0.5
    c0, r0 = math.floor(col), math.floor(row)
    tc, tr = col - c0, row - r0
    total = 0.0
    for rr, cc, w in (
        (r0, c0, (1 - tr) * (1 - tc)),
        (r0, c0 + 1, (1 - tr) * tc),
        (r0 + 1, c0, tr * (1 - tc)),
        (r0 + 1, c0 + 1, tr * tc),
    ):
        if 0 <= rr < hm.rows and 0 <= cc < hm.cols:
            total += w * float(heat[rr, cc])
    return total


def _pose(lab: dict[str, Any], t: float) -> tuple[np.ndarray, float]:
    fut = lab["future"]
    i = int(np.argmin(np.abs(np.asarray(fut["t_s"]) - t)))
    return np.array([fut["x"][i], fut["y"][i]]), math.atan2(fut["vy"][i], fut["vx"][i])


def _occupant(tracks: Any, step: int, p: np.ndarray) -> Any:
    best, best_d = None, OCCUPANT_RADIUS_M
    for tr in tracks:
        if tr.track_id == "AV":
            continue
        m = tr.timestep == step
        if not m.any():
            continue
        cx, cy, h = float(tr.x[m][0]), float(tr.y[m][0]), float(tr.heading[m][0])
        u = math.cos(h) * (p[0] - cx) + math.sin(h) * (p[1] - cy)
        v = -math.sin(h) * (p[0] - cx) + math.cos(h) * (p[1] - cy)
        if abs(u) <= 0.5 * (tr.length_m or 4.6) and abs(v) <= 0.5 * (tr.width_m or 1.9):
            return tr
        d = math.hypot(p[0] - cx, p[1] - cy)
        if d < best_d:
            best, best_d = tr, d
    return best


def _centre(tr: Any, step: int) -> np.ndarray | None:
    m = tr.timestep == step
    return np.array([float(tr.x[m][0]), float(tr.y[m][0])]) if m.any() else None


def frame_pairs(
    corpus: Path, labels: Sequence[dict[str, Any]], client: PoraClient, progress: bool = True
) -> tuple[list[dict[str, Any]], dict[str, int]]:
    """(dP, dd) per usable frame with its family, and the counts of frames left out by reason."""
    from tqdm import tqdm

    rows: list[dict[str, Any]] = []
    dropped = {"no_peak": 0, "score_below_0.01": 0, "peak_at_step_1": 0, "no_occupant": 0}
    tracks_of: dict[str, Any] = {}
    for lab, scene_json in tqdm(
        frame_scenes(corpus, labels), total=len(labels), desc="correlation", unit="frame", disable=not progress
    ):
        pora_body = request_bodies(scene_json, lab)[0]
        hm_call = client.start_json(
            "/heatmaps", ('{"scene":' + scene_json + ',"encoding":"raw-f16"}').encode(), HeatmapsResponse
        )
        res = client.start_json("/pora", pora_body, PoraResponse).result().results[0]
        hm = hm_call.result()
        if res.peak is None:
            dropped["no_peak"] += 1
            continue
        if res.score < MIN_SCORE:
            dropped["score_below_0.01"] += 1
            continue
        k = res.peak.step
        if k < 2:
            dropped["peak_at_step_1"] += 1
            continue
        heat = hm.array()
        p = np.array([res.peak.x, res.peak.y])
        t0 = lab["t_s"]
        tk, tk1 = hm.times_s[k - 1], hm.times_s[k - 2]
        xk, hk = _pose(lab, tk)
        xk1, hk1 = _pose(lab, tk1)
        off = p - xk
        rel = np.array([math.cos(hk) * off[0] + math.sin(hk) * off[1], -math.sin(hk) * off[0] + math.cos(hk) * off[1]])
        p1 = xk1 + np.array(
            [math.cos(hk1) * rel[0] - math.sin(hk1) * rel[1], math.sin(hk1) * rel[0] + math.cos(hk1) * rel[1]]
        )
        d_p = sample_world(heat[k - 1], hm, p) - sample_world(heat[k - 2], hm, p1)
        wid = lab["window_id"]
        if wid not in tracks_of:
            tracks_of = {wid: read_scenario(find_sample_files(corpus / "samples" / wid)[0]).tracks}
        step_k, step_k1 = lab["t0_index"] + round((tk - t0) * 10), lab["t0_index"] + round((tk1 - t0) * 10)
        occ = _occupant(tracks_of[wid], step_k, p)
        ck, ck1 = (_centre(occ, step_k), _centre(occ, step_k1)) if occ is not None else (None, None)
        if ck is None or ck1 is None:
            dropped["no_occupant"] += 1
            continue
        dd = float(np.linalg.norm(ck - xk) - np.linalg.norm(ck1 - xk1))
        rows.append(
            {"family": lab["family"], "kind": lab["kind"], "episode_id": lab["episode_id"], "dP": float(d_p), "dd": dd}
        )
    return rows, dropped


def _interval(r: float, n: int) -> list[float | None]:
    if n <= 3 or not math.isfinite(r):
        return [None, None]
    z = math.atanh(max(min(r, 0.999999), -0.999999))
    h = 1.96 / math.sqrt(n - 3)
    return [round(math.tanh(z - h), 4), round(math.tanh(z + h), 4)]


def fisher_summary(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Pearson r of dP against dd per family, and pooled over families with Fisher's z."""
    fams = sorted({r["family"] for r in rows})
    out: dict[str, Any] = {}
    zs, ws = [], []
    for fam in fams:
        a = np.array([(r["dP"], r["dd"]) for r in rows if r["family"] == fam])
        n = len(a)
        r = (
            float(np.corrcoef(a[:, 0], a[:, 1])[0, 1])
            if n > 2 and a[:, 0].std() > 0 and a[:, 1].std() > 0
            else math.nan
        )
        out[fam] = {"n": n, "pearson_r": round(r, 4) if math.isfinite(r) else None, "ci95": _interval(r, n)}
        if n > 3 and math.isfinite(r):
            zs.append(math.atanh(max(min(r, 0.999999), -0.999999)))
            ws.append(n - 3)
    pooled: dict[str, Any] = {"n": sum(w + 3 for w in ws), "pearson_r": None, "ci95": [None, None]}
    if ws:
        z = float(np.dot(zs, ws) / sum(ws))
        h = 1.96 / math.sqrt(sum(ws))
        pooled = {
            "n": pooled["n"],
            "pearson_r": round(math.tanh(z), 4),
            "ci95": [round(math.tanh(z - h), 4), round(math.tanh(z + h), 4)],
        }
    return {"families": out, "pooled": pooled}
