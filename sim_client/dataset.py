"""Datasets: trigger-point samples cut from SUMO runs, written in the Argoverse 2 layout.

One job = one (scenario, demand level) simulation. A job simulates at 10 Hz, and every
`stride` seconds (after a warm-up) takes the last 11 s as a window; in each window it picks up
to `focal_per_window` focal vehicles present throughout, spreading the picks over the trigger
kinds present (junction approach, merge zone, straight segment) and not re-using a vehicle as
focal within `cooldown_s`. Each (window, focal) pair is one sample:

    OUT/<sample_id>/scenario_<sample_id>.parquet
    OUT/<sample_id>/log_map_archive_<sample_id>.json
    OUT/manifest.json            counts per scenario, level and trigger; seed; content hash

A (scenario, level) whose quota exceeds `chunk_samples` is split into chunks: chunk c
simulates its own slice of the demand's hour (SUMO `--begin` at the slice start, a fresh
warm-up, samples until the slice ends), with its own SUMO seed. So a 50,000-sample build is
many short jobs, each resumable on its own, and its samples spread over the whole demand
instead of its first minutes.

A finished job leaves `OUT/.jobs/<job>.json`; a rerun skips finished jobs (resumable) and
re-creates unfinished ones identically (everything is seeded). Jobs run in parallel over
processes (libsumo runs one simulation per process).

Persons are simulated and exported (SPEC `pedestrian`), as are bicycles (`cyclist`); only a
motor vehicle is ever the AV or the focal track. Holdout scenarios never mix with training
ones, and a scenario whose source lies under a `holdout` folder must say so.
"""

from __future__ import annotations

import hashlib
import json
import math
import multiprocessing as mp
import os
import queue
import time
import zlib
from collections import Counter
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from service.occupancy.av2_format import scenario_table
from sim_client.runner import SessionConfig, SumoSession, footprint_overlaps
from sim_client.scenarios import Scenario, holdout_names, load_scenarios
from sim_client.sumo_map import NetMap
from sim_client.triggers import TRIGGERS, LaneTriggers
from sim_client.windows import T0_ROW, WINDOW_STEPS, WindowBuffer, cut_sample

__all__ = ["MOTOR_TYPES", "DatasetConfig", "Job", "SampleCutter", "build_dataset", "plan_jobs", "run_job"]

# The participant types that may be the AV (and the focal track): an automated vehicle's peers.
MOTOR_TYPES = frozenset({"vehicle", "truck", "bus", "motorcyclist"})


@dataclass(frozen=True)
class DatasetConfig:
    samples: int
    levels: tuple[str, ...] = ("low", "free", "congested")
    seed: int = 0
    workers: int = 1
    stride_s: float = 2.0
    focal_per_window: int = 3
    cooldown_s: float = 5.0
    warmup_s: float = 60.0
    max_sim_s: float = 3600.0
    radius_m: float = 100.0
    # At most this many samples per job: a larger quota is split over slices of the demand.
    chunk_samples: int = 400


@dataclass(frozen=True)
class Job:
    scenario: str
    scenario_dir: str
    level: str
    seed: int
    quota: int
    stride_steps: int
    focal_per_window: int
    cooldown_steps: int
    warmup_s: float
    max_sim_s: float
    radius_m: float
    chunk: int = 0
    begin_s: float = 0.0  # SUMO --begin: the slice of the demand this chunk simulates

    @property
    def key(self) -> str:
        # Chunk 0 keeps the unchunked key (and so its SUMO seed and sample ids).
        return f"{self.scenario}__{self.level}__s{self.seed}" + (f"__c{self.chunk}" if self.chunk else "")

    def sim_seed(self) -> int:
        return zlib.crc32(self.key.encode()) & 0x7FFFFFFF


def plan_jobs(scenarios: Sequence[Scenario], cfg: DatasetConfig) -> list[Job]:
    """One job per (scenario, level, chunk). The chunks of a pair split its quota evenly and
    the simulated horizon (`max_sim_s`, or the demand's duration if shorter) into equal
    slices; the last chunk may run on to `max_sim_s`."""
    pairs = [(s, lv) for s in scenarios for lv in cfg.levels]
    if not pairs:
        raise ValueError("no scenarios and levels to build from")
    quota = math.ceil(cfg.samples / len(pairs))
    chunks = max(1, math.ceil(quota / cfg.chunk_samples))
    per_chunk = math.ceil(quota / chunks)
    jobs = []
    for s, lv in pairs:
        horizon = min(cfg.max_sim_s, float(s.meta.get("duration_s", cfg.max_sim_s)))
        span = horizon / chunks
        if chunks > 1 and span <= cfg.warmup_s:
            raise ValueError(
                f"{s.name}: {chunks} chunks of {span:.0f} s leave no time after the {cfg.warmup_s:.0f} s warm-up; "
                "build the catalogue with a longer --duration or raise --chunk"
            )
        for c in range(chunks):
            jobs.append(
                Job(
                    s.name,
                    str(s.path),
                    lv,
                    cfg.seed,
                    per_chunk,
                    max(1, round(cfg.stride_s * 10)),
                    cfg.focal_per_window,
                    round(cfg.cooldown_s * 10),
                    cfg.warmup_s,
                    cfg.max_sim_s if c == chunks - 1 else round((c + 1) * span, 1),
                    cfg.radius_m,
                    c,
                    round(c * span, 1),
                )
            )
    return jobs


def _parquet_bytes(table: pa.Table) -> bytes:
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, compression="zstd")
    return bytes(sink.getvalue().to_pybytes())


def _pick_focal(rng: np.random.Generator, labels: dict[int, str], k: int) -> list[int]:
    """Up to k slots, one per trigger kind in turn (kinds in random order), random within a kind."""
    by_kind: dict[str, list[int]] = {}
    for slot, lab in labels.items():
        by_kind.setdefault(lab, []).append(slot)
    for v in by_kind.values():
        rng.shuffle(v)
    kinds = list(by_kind)
    rng.shuffle(kinds)
    picked: list[int] = []
    while len(picked) < k and any(by_kind.values()):
        for kind in kinds:
            if by_kind[kind] and len(picked) < k:
                picked.append(by_kind[kind].pop())
    return picked


class SampleCutter:
    """Cuts samples out of a `WindowBuffer` as the simulation (or an FCD file) advances."""

    def __init__(
        self,
        out: Path,
        net_file: Path,
        scenario: str,
        level: str,
        seed: int,
        rng: np.random.Generator,
        stride_steps: int,
        focal_per_window: int,
        cooldown_steps: int,
        warmup_s: float,
        radius_m: float,
        netmap: NetMap | None = None,
    ) -> None:
        self.out = out
        self.netmap = netmap or NetMap(net_file)
        self.triggers = LaneTriggers(net_file)
        self.scenario, self.level, self.seed, self.rng = scenario, level, seed, rng
        self.stride_steps, self.focal_per_window = stride_steps, focal_per_window
        self.cooldown_steps, self.warmup_s, self.radius_m = cooldown_steps, warmup_s, radius_m
        self.map_id = zlib.crc32(scenario.encode())
        self.last_focal: dict[str, int] = {}
        # Which run made the samples (Monte Carlo rebuilds its states from these).
        self.job_key = f"{scenario}__{level}__s{seed}"
        self.begin_s = 0.0

    def due(self, buf: WindowBuffer, time_s: float) -> bool:
        return buf.full and time_s >= self.warmup_s and (buf.rows - WINDOW_STEPS) % self.stride_steps == 0

    def cut(self, buf: WindowBuffer, time_s: float, limit: int | None = None) -> list[dict[str, Any]]:
        """Samples of the window ending at `time_s` (at most `limit`); written to disk."""
        w = buf.window(time_s)
        full = np.flatnonzero(w.present.all(axis=0))
        labels: dict[int, str] = {}
        for slot in full:
            s = int(slot)
            if w.types[s] not in MOTOR_TYPES:
                continue
            vid = w.ids[s]
            if buf.rows - self.last_focal.get(vid, -(10**9)) < self.cooldown_steps:
                continue
            li = w.lane[T0_ROW, s]
            labels[s] = self.triggers.label(buf.lane_names[li] if li >= 0 else "", w.lane_pos[T0_ROW, s])
        k = self.focal_per_window if limit is None else min(limit, self.focal_per_window)
        made: list[dict[str, Any]] = []
        for s in _pick_focal(self.rng, labels, k):
            vid = w.ids[s]
            self.last_focal[vid] = buf.rows
            t0 = w.t0_time_s
            sid = f"{self.scenario}-{self.level}-s{self.seed}-t{round(t0 * 10):07d}-{vid}"
            tracks = cut_sample(
                w,
                s,
                sid,
                city=self.scenario,
                radius_m=self.radius_m,
                start_timestamp_ns=round((time_s - (WINDOW_STEPS - 1) * 0.1) * 1e9),
                focal_types=MOTOR_TYPES,
            )
            if len(tracks.tracks) < 2:
                continue
            tracks.map_id = self.map_id
            tracks.slice_id = self.level
            cx, cy = w.x[T0_ROW, s], w.y[T0_ROW, s]
            r = self.radius_m
            map_text = self.netmap.archive_json(np.array([cx - r, cy - r, cx + r, cy + r]))
            pbytes = _parquet_bytes(scenario_table(tracks))
            folder = self.out / sid
            folder.mkdir(parents=True, exist_ok=True)
            (folder / f"scenario_{sid}.parquet").write_bytes(pbytes)
            (folder / f"log_map_archive_{sid}.json").write_text(map_text)
            made.append(
                {
                    "id": sid,
                    "scenario": self.scenario,
                    "level": self.level,
                    "trigger": labels[s],
                    "t0_sim_s": t0,
                    "focal_vehicle": vid,
                    "tracks": len(tracks.tracks),
                    "track_types": dict(sorted(Counter(t.object_type for t in tracks.tracks).items())),
                    "job": self.job_key,
                    "begin_s": self.begin_s,
                    "sha256": hashlib.sha256(pbytes + map_text.encode()).hexdigest(),
                }
            )
        return made


def run_job(job: Job, out: Path, progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Simulate one (scenario, level) and write its samples; returns the job record."""
    t_start = time.perf_counter()
    scen = load_scenarios(Path(job.scenario_dir).parent, [job.scenario])[0]
    rng = np.random.default_rng([job.seed, job.sim_seed()])
    cutter = SampleCutter(
        out,
        scen.net_file,
        job.scenario,
        job.level,
        job.seed,
        rng,
        job.stride_steps,
        job.focal_per_window,
        job.cooldown_steps,
        job.begin_s + job.warmup_s,
        job.radius_m,
    )
    cutter.job_key, cutter.begin_s = job.key, job.begin_s
    buf = WindowBuffer()
    cfg = SessionConfig(
        scen.net_file,
        [scen.route_file(job.level)],
        seed=job.sim_seed(),
        begin=job.begin_s,
        collision_action="warn",
        persons=True,
    )
    samples: list[dict[str, Any]] = []
    collisions: list[dict[str, Any]] = []
    steps = 0
    sim_wall = 0.0
    with SumoSession(cfg) as sess:
        while len(samples) < job.quota and sess.time < job.max_sim_s:
            t_sim = time.perf_counter()
            st = sess.step()
            sim_wall += time.perf_counter() - t_sim
            steps += 1
            if len(collisions) < len(sess.collisions):
                overl = set(footprint_overlaps(st))
                for c in sess.collisions[len(collisions) :]:
                    collisions.append(
                        {
                            "time_s": c.time_s,
                            "collider": c.collider,
                            "victim": c.victim,
                            "type": c.kind,
                            "lane": c.lane,
                            "footprints_overlap": (c.collider, c.victim) in overl or (c.victim, c.collider) in overl,
                        }
                    )
            buf.push(st.ids, st.xy, st.heading, st.speed, st.lane, st.lane_pos, st.length, st.width, st.types)
            if not st.ids and sess.expected_remaining() == 0:
                break
            if cutter.due(buf, st.time_s):
                made = cutter.cut(buf, st.time_s, limit=job.quota - len(samples))
                samples += made
                if progress and made:
                    progress(len(made))
        end_time = sess.time
    return {
        "job": asdict(job),
        "key": job.key,
        "samples": samples,
        "produced": len(samples),
        "shortfall": max(0, job.quota - len(samples)),
        "sim_end_s": end_time,
        "steps": steps,
        "sim_steps_per_s": steps / sim_wall if sim_wall else None,
        "wall_s": round(time.perf_counter() - t_start, 3),
        "collisions": collisions,
    }


# ----------------------------------------------------------------------------- orchestration


def _job_file(out: Path, job: Job) -> Path:
    return out / ".jobs" / f"{job.key}.json"


def _finished(out: Path, job: Job) -> dict[str, Any] | None:
    f = _job_file(out, job)
    if not f.exists():
        return None
    rec: dict[str, Any] = json.loads(f.read_text())
    return rec if rec.get("job") == asdict(job) else None


def _save(out: Path, rec: dict[str, Any], job: Job) -> None:
    f = _job_file(out, job)
    f.parent.mkdir(parents=True, exist_ok=True)
    tmp = f.with_suffix(".tmp")
    tmp.write_text(json.dumps(rec))
    os.replace(tmp, f)


def _worker(job: Job, out: str, q: Any) -> dict[str, Any]:
    return run_job(job, Path(out), progress=lambda n: q.put(n))


def write_manifest(
    out: Path, records: Sequence[dict[str, Any]], cfg: DatasetConfig, scenarios: Sequence[Scenario]
) -> dict[str, Any]:
    counts: dict[str, dict[str, int]] = {}
    triggers: dict[str, int] = dict.fromkeys(TRIGGERS, 0)
    track_types: Counter[str] = Counter()
    samples = []
    for rec in sorted(records, key=lambda r: r["key"]):
        for s in rec["samples"]:
            counts.setdefault(s["scenario"], {}).setdefault(s["level"], 0)
            counts[s["scenario"]][s["level"]] += 1
            triggers[s["trigger"]] = triggers.get(s["trigger"], 0) + 1
            track_types.update(s.get("track_types", {}))
            samples.append(s)
    h = hashlib.sha256()
    for s in sorted(samples, key=lambda s: s["id"]):
        h.update(f"{s['id']} {s['sha256']}\n".encode())
    manifest = {
        "format": "argoverse2-motion-forecasting+footprints",
        "seed": cfg.seed,
        "config": asdict(cfg),
        "holdout": any(s.holdout for s in scenarios),
        "scenarios": {
            s.name: {"kind": s.kind, "source": s.meta["source"], "path": str(s.path.resolve())} for s in scenarios
        },
        "samples_total": len(samples),
        "counts": counts,
        "triggers": triggers,
        # Tracks per Argoverse 2 object type over all samples (pedestrian and cyclist shares).
        "track_types": dict(sorted(track_types.items())),
        "samples_with": {
            t: sum(1 for s in samples if s.get("track_types", {}).get(t)) for t in ("pedestrian", "cyclist")
        },
        "collisions": sum(len(r["collisions"]) for r in records),
        # SUMO's own list, so that collision episodes can be labelled with its times (beta calibration).
        "collision_events": [
            {"job": r["key"], **c} for r in sorted(records, key=lambda r: r["key"]) for c in r["collisions"]
        ],
        "jobs": [
            {k: r[k] for k in ("key", "produced", "shortfall", "sim_end_s", "steps", "sim_steps_per_s", "wall_s")}
            for r in records
        ],
        "content_hash": h.hexdigest(),
        "samples": samples,
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    return manifest


def _refuse_unmarked_holdout(scenarios: Sequence[Scenario]) -> None:
    """A training scenario built from holdout data (a copied or edited scenario.json, a network
    named as a holdout one) is refused: the holdout flag must not be lost on the way."""
    held = holdout_names()
    for s in scenarios:
        if s.holdout:
            continue
        src = s.meta.get("source", {})
        path = src.get("file") or src.get("folder") or ""
        if "holdout" in Path(path).parts or s.name in held:
            raise ValueError(
                f"{s.name}: built from holdout data ({path or s.name}) but not marked holdout: evaluation only, "
                "never training data"
            )


def build_dataset(
    scenarios: Sequence[Scenario],
    out: Path,
    cfg: DatasetConfig,
    progress_bar: bool = True,
    executor: str = "local",
    address: str | None = None,
) -> dict[str, Any]:
    """Build (or resume) a dataset; returns the manifest. `executor="ray"` runs the jobs on a Ray
    cluster (a local one unless `address` names one) instead of local processes."""
    from tqdm import tqdm

    holdout = {s.holdout for s in scenarios}
    if len(holdout) > 1:
        raise ValueError("holdout and training scenarios cannot be mixed in one dataset")
    _refuse_unmarked_holdout(scenarios)
    out.mkdir(parents=True, exist_ok=True)
    jobs = plan_jobs(scenarios, cfg)
    records: list[dict[str, Any]] = []
    todo: list[Job] = []
    for job in jobs:
        rec = _finished(out, job)
        if rec is None:
            todo.append(job)
        else:
            records.append(rec)
    done_before = sum(r["produced"] for r in records)
    total = sum(j.quota for j in jobs)
    bar = tqdm(
        total=total, initial=done_before, unit="sample", desc="dataset", disable=not progress_bar, dynamic_ncols=True
    )
    if executor == "ray":

        def finished(job: Job, rec: dict[str, Any]) -> None:
            _save(out, rec, job)
            records.append(rec)
            bar.update(job.quota)

        from sim_client.ray_exec import run_tasks

        run_tasks(run_job, [(job, out) for job in todo], cfg.workers, address, lambda i, rec: finished(todo[i], rec))
    elif cfg.workers <= 1:
        for job in todo:
            rec = run_job(job, out, progress=bar.update)
            _save(out, rec, job)
            records.append(rec)
            bar.update(job.quota - rec["produced"])  # a short job's gap
    else:
        ctx = mp.get_context("spawn")
        with ctx.Manager() as manager:
            q = manager.Queue()
            with ProcessPoolExecutor(max_workers=cfg.workers, mp_context=ctx) as pool:
                futs: dict[Future[dict[str, Any]], Job] = {pool.submit(_worker, job, str(out), q): job for job in todo}
                pending = set(futs)
                while pending:
                    done, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
                    try:
                        while True:
                            bar.update(q.get_nowait())
                    except queue.Empty:
                        pass
                    for f in done:
                        job = futs[f]
                        rec = f.result()
                        _save(out, rec, job)
                        records.append(rec)
                        bar.update(job.quota - rec["produced"])
    bar.close()
    return write_manifest(out, records, cfg, scenarios)
