"""Score every frame of a corpus through a running server: PORA (served model and kinematic), TTC-1, TTC-2, density.

Each frame is the window's scene at its `t0_index` with 2 s of history (SPEC section 5) and
one candidate, the ego's actual next 3 s. Per frame three requests go out together (`/pora`
with the served model, `/pora` with `predictor: kinematic`, `/surrogates` for ttc1, ttc2 and
density), several frames in flight at once so the server can batch them. Risks in [0, 1]: the
PORA score, `1 - min(TTC, 5) / 5` for the TTCs, the density value.
"""

from __future__ import annotations

import json
import zlib
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from service.contract.schemas import PoraResponse, SurrogatesResponse
from service.occupancy.av2_format import read_map, read_scenario, to_scene
from service.occupancy.ground_truth import find_sample_files
from sim_client.clients import PendingCall, PoraClient

__all__ = ["METRICS", "frame_scenes", "read_labels", "request_bodies", "score_frames"]

METRICS: tuple[str, ...] = ("pora", "pora_kinematic", "ttc1", "ttc2", "density")
HISTORY_STEPS = 20  # 2 s at 10 Hz
IN_FLIGHT = 4  # frames whose requests are out at once


def read_labels(
    corpus: Path, frame_stride: int = 1, max_windows: int | None = None, seed: int = 0
) -> list[dict[str, Any]]:
    """The corpus's frame labels; with a stride, every n-th frame of each window (the last kept);
    with `max_windows`, at most that many crash and that many safe windows of each episode, a
    seeded draw (a real city's stressed episode can hold hundreds of collisions, which would
    otherwise outweigh every other episode and take hours to score)."""
    rows = [json.loads(ln) for ln in (corpus / "labels.jsonl").read_text().splitlines() if ln.strip()]
    if frame_stride > 1:
        rows = [r for r in rows if (79 - r["t0_index"]) % frame_stride == 0]
    if max_windows is not None:
        groups: dict[tuple[str, str], list[str]] = {}
        for r in rows:
            ids = groups.setdefault((r["episode_id"], r["kind"]), [])
            if not ids or ids[-1] != r["window_id"]:
                ids.append(r["window_id"])
        keep: set[str] = set()
        for (episode, kind), ids in groups.items():
            ids = sorted(set(ids))
            if len(ids) > max_windows:
                rng = np.random.default_rng([seed, zlib.crc32(f"{episode}/{kind}".encode())])
                ids = [ids[i] for i in sorted(rng.choice(len(ids), size=max_windows, replace=False))]
            keep.update(ids)
        rows = [r for r in rows if r["window_id"] in keep]
    return rows


def request_bodies(scene_json: str, label: dict[str, Any]) -> tuple[bytes, bytes, bytes]:
    fut = label["future"]
    states = [
        {"t_s": t, "x": x, "y": y, "vx": vx, "vy": vy}
        for t, x, y, vx, vy in zip(fut["t_s"], fut["x"], fut["y"], fut["vx"], fut["vy"], strict=True)
    ]
    cand = json.dumps([{"id": "actual", "states": states}], separators=(",", ":"))
    head = '{"request_id":"' + f"{label['window_id']}@{label['t0_index']}" + '","scene":' + scene_json
    pora = (head + ',"candidates":' + cand + "}").encode()
    kin = (head + ',"predictor":"kinematic","candidates":' + cand + "}").encode()
    sur = (head + ',"metrics":["ttc1","ttc2","density"],"horizon_s":5.0,"candidates":' + cand + "}").encode()
    return pora, kin, sur


def frame_scenes(corpus: Path, labels: Sequence[dict[str, Any]]) -> Iterator[tuple[dict[str, Any], str]]:
    cache: tuple[str, Any, Any] | None = None
    for lab in labels:
        wid = lab["window_id"]
        if cache is None or cache[0] != wid:
            parquet, map_file = find_sample_files(corpus / "samples" / wid)
            cache = (wid, read_scenario(parquet), read_map(map_file))
        scene = to_scene(cache[1], cache[2], t0_index=lab["t0_index"], history_steps=HISTORY_STEPS)
        yield lab, scene.model_dump_json(exclude_none=True)


def _collect(
    lab: dict[str, Any],
    calls: tuple[PendingCall[PoraResponse], PendingCall[PoraResponse], PendingCall[SurrogatesResponse]],
) -> dict[str, Any]:
    pora, kin, sur = calls[0].result(), calls[1].result(), calls[2].result()
    s = sur.results[0]
    assert s.ttc1 is not None and s.ttc2 is not None and s.density is not None
    return {
        **lab,
        "pora": pora.results[0].score,
        "pora_kinematic": kin.results[0].score,
        "ttc1": s.ttc1.risk,
        "ttc2": s.ttc2.risk,
        "density": s.density.value,
        "model": f"{pora.model.name}/{pora.model.version}",
    }


def score_frames(
    corpus: Path, labels: Sequence[dict[str, Any]], client: PoraClient, progress: bool = True
) -> list[dict[str, Any]]:
    """One row per label with the five risks added, in the labels' order."""
    from tqdm import tqdm

    out: list[dict[str, Any]] = []
    inflight: list[tuple[dict[str, Any], Any]] = []
    bar = tqdm(total=len(labels), desc="scoring", unit="frame", disable=not progress, dynamic_ncols=True)
    for lab, scene_json in frame_scenes(corpus, labels):
        pora, kin, sur = request_bodies(scene_json, lab)
        calls = (
            client.start_json("/pora", pora, PoraResponse),
            client.start_json("/pora", kin, PoraResponse),
            client.start_json("/surrogates", sur, SurrogatesResponse),
        )
        inflight.append((lab, calls))
        if len(inflight) >= IN_FLIGHT:
            out.append(_collect(*inflight.pop(0)))
            bar.update(1)
    for item in inflight:
        out.append(_collect(*item))
        bar.update(1)
    bar.close()
    return out
