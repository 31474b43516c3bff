"""The labelled episode corpus: crash windows and matched safe windows in the Argoverse 2 layout.

For every collision SUMO reports (first collision of each vehicle), the vehicle is the ego of a
crash window: 110 steps at 10 Hz, from 8.0 s before the collision to 2.9 s after it, written as
an Argoverse 2 sample whose "AV" track is the ego. Its frames are the timesteps 20..79, the
6.0 .. 0.1 s before the collision (each with 2 s of history and the ego's actual 3 s future,
the candidate scored). For each crash window a matched safe window is cut at the same moment
of the same simulation (same network, demand and stress) around a vehicle drawn at random
among those present throughout that have no collision within 6 s after any of its frames.

    OUT/samples/<window id>/scenario_<window id>.parquet, log_map_archive_<window id>.json
    OUT/labels.jsonl   one line per frame: episode_id, family, network, level, window_id, kind
                       (crash | safe), ego_id, t0_index, t_s, time_to_collision_s (null for
                       safe), future {t_s, x, y, vx, vy} (the ego's next 3 s at 10 Hz)
    OUT/manifest.json  config, episodes (with their collisions), counts
    OUT/episodes/<episode id>.json  each episode's checkpoint (its record and windows): a rerun
                       skips the episodes it finds, so a stopped run resumes and more --episodes extend
"""

from __future__ import annotations

import io
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from service.occupancy.av2_format import scenario_table
from sim_client.runner import StepStates, SumoSession
from sim_client.scenarios import Scenario
from sim_client.stress import StressSpec
from sim_client.study.episodes import Episode, PersonStates, run_episode
from sim_client.sumo_map import NetMap
from sim_client.windows import WINDOW_STEPS, Window, WindowBuffer, cut_sample

__all__ = ["CorpusConfig", "build_corpus", "plan_episodes"]

STEP_S = 0.1
COLLISION_ROW = 80  # the window row of the collision step: rows 0..109 span t_c - 8.0 .. t_c + 2.9
FIRST_FRAME, LAST_FRAME = 20, 79  # 6.0 .. 0.1 s before the collision
FUTURE_STEPS = 30  # 3 s of the ego's own future: the candidate (K = 6, dt = 0.5 s)
SAFE_HORIZON_S = 6.0
RADIUS_M = 100.0


@dataclass(frozen=True)
class CorpusConfig:
    episodes: int
    seed: int = 0
    sim_s: float = 300.0
    families: tuple[str, ...] = ()  # empty: the plain demand ("none")
    severity: float = 0.8
    frequency: float = 0.1
    levels: tuple[str, ...] = ("free", "congested")


def plan_episodes(scenarios: Sequence[Scenario], cfg: CorpusConfig) -> list[Episode]:
    """Episodes cycle over networks, then families, then levels; each has its own SUMO seed."""
    fams = cfg.families or ("none",)
    out = []
    for i in range(cfg.episodes):
        scen = scenarios[i % len(scenarios)]
        fam = fams[(i // len(scenarios)) % len(fams)]
        level = cfg.levels[(i // (len(scenarios) * len(fams))) % len(cfg.levels)]
        seed = cfg.seed * 100_003 + i
        spec = StressSpec((fam,) if fam != "none" else (), cfg.severity, cfg.frequency, seed)
        out.append(Episode(f"e{i:04d}-{scen.name}-{level}-{fam}", scen, level, fam, spec, seed))
    return out


def _parquet_bytes(table: Any) -> bytes:
    sink = io.BytesIO()
    pq.write_table(table, sink, compression="zstd")
    return sink.getvalue()


class _Recorder:
    """Per-step ring buffer of vehicles and persons; cuts crash and safe windows."""

    def __init__(self, ep: Episode, out: Path, netmap: NetMap, rng: np.random.Generator) -> None:
        self.ep, self.out, self.netmap, self.rng = ep, out, netmap, rng
        self.buf = WindowBuffer()
        self.pending: list[tuple[int, str, float]] = []  # (buffer rows at which to cut, ego, t_collision)
        self.collided: dict[str, float] = {}  # vehicle -> time of its first collision
        self.n_seen = 0
        self.windows: list[dict[str, Any]] = []  # crash and (unconfirmed) safe windows
        self.skipped: dict[str, int] = {"ego_not_present_8s_before": 0, "episode_ended": 0, "no_safe_vehicle": 0}

    def on_step(self, sess: SumoSession, st: StepStates, persons: PersonStates) -> None:
        ids = st.ids + persons.ids
        n_p = len(persons.ids)
        self.buf.push(
            ids,
            np.concatenate([st.xy, persons.xy]),
            np.concatenate([st.heading, persons.heading]),
            np.concatenate([st.speed, persons.speed]),
            st.lane + [""] * n_p,
            np.concatenate([st.lane_pos, np.zeros(n_p)]),
            np.concatenate([st.length, np.full(n_p, 0.6)]),
            np.concatenate([st.width, np.full(n_p, 0.6)]),
            st.types + ["pedestrian"] * n_p,
        )
        vehicles = set(st.ids)
        for c in sess.collisions[self.n_seen :]:
            for v in (c.collider, c.victim):
                if v in self.collided:
                    continue
                self.collided[v] = c.time_s
                if v in vehicles:
                    self.pending.append((self.buf.rows + (WINDOW_STEPS - 1 - COLLISION_ROW), v, c.time_s))
        self.n_seen = len(sess.collisions)
        due = [p for p in self.pending if p[0] == self.buf.rows]
        self.pending = [p for p in self.pending if p[0] != self.buf.rows]
        for _rows, ego, t_c in due:
            self._cut(self.buf.window(st.time_s), ego, t_c, st.time_s)

    def _cut(self, w: Window, ego: str, t_c: float, t_end: float) -> None:
        slot = w.ids.index(ego) if ego in w.ids else -1
        if slot < 0 or not w.present[:, slot].all():
            self.skipped["ego_not_present_8s_before"] += 1
            return
        self._write(w, slot, "crash", t_end, t_c)
        full = [
            s
            for s in np.flatnonzero(w.present.all(axis=0)).tolist()
            if s != slot and w.ids[s] not in self.collided and w.types[s] != "pedestrian"
        ]
        if not full:
            self.skipped["no_safe_vehicle"] += 1
            return
        self._write(w, int(self.rng.choice(full)), "safe", t_end, None)

    def _write(self, w: Window, slot: int, kind: str, t_end: float, t_c: float | None) -> None:
        ego = w.ids[slot]
        wid = f"{self.ep.episode_id}-{kind}-{ego}-t{round(t_end * 10):06d}"
        tracks = cut_sample(
            w, slot, wid, city=self.ep.scenario.name, radius_m=RADIUS_M, start_timestamp_ns=round((t_end - 10.9) * 1e9)
        )
        tracks.slice_id = self.ep.level
        cx, cy = w.x[LAST_FRAME, slot], w.y[LAST_FRAME, slot]
        folder = self.out / "samples" / wid
        folder.mkdir(parents=True, exist_ok=True)
        (folder / f"scenario_{wid}.parquet").write_bytes(_parquet_bytes(scenario_table(tracks)))
        box = np.array([cx - RADIUS_M, cy - RADIUS_M, cx + RADIUS_M, cy + RADIUS_M])
        (folder / f"log_map_archive_{wid}.json").write_text(self.netmap.archive_json(box))
        frames = []
        h, v = w.heading[:, slot], w.speed[:, slot]
        for row in range(FIRST_FRAME, LAST_FRAME + 1):
            fut = slice(row + 1, row + 1 + FUTURE_STEPS)
            frames.append(
                {
                    "episode_id": self.ep.episode_id,
                    "family": self.ep.family,
                    "network": self.ep.scenario.name,
                    "level": self.ep.level,
                    "window_id": wid,
                    "kind": kind,
                    "ego_id": ego,
                    "t0_index": row,
                    "t_s": round(row * STEP_S, 1),
                    "sim_time_s": round(t_end - (WINDOW_STEPS - 1 - row) * STEP_S, 1),
                    "time_to_collision_s": round((COLLISION_ROW - row) * STEP_S, 1) if t_c is not None else None,
                    "future": {
                        "t_s": [round(r * STEP_S, 1) for r in range(fut.start, fut.stop)],
                        "x": [round(float(a), 4) for a in w.x[fut, slot]],
                        "y": [round(float(a), 4) for a in w.y[fut, slot]],
                        "vx": [round(float(a), 4) for a in v[fut] * np.cos(h[fut])],
                        "vy": [round(float(a), 4) for a in v[fut] * np.sin(h[fut])],
                    },
                }
            )
        self.windows.append({"window_id": wid, "kind": kind, "ego_id": ego, "t_end": t_end, "frames": frames})

    def confirmed(self, sim_end: float) -> list[dict[str, Any]]:
        """Crash windows, and the safe windows whose ego did not collide within 6 s after a frame."""
        keep = []
        for win in self.windows:
            if win["kind"] == "safe":
                last = win["t_end"] - (WINDOW_STEPS - 1 - LAST_FRAME) * STEP_S + SAFE_HORIZON_S
                t_hit = self.collided.get(win["ego_id"])
                if last > sim_end or (t_hit is not None and t_hit <= last + 1e-9):
                    _remove(self.out / "samples" / win["window_id"])
                    continue
            keep.append(win)
        self.skipped["episode_ended"] += len(self.pending)
        return keep


def _remove(folder: Path) -> None:
    for f in folder.iterdir():
        f.unlink()
    folder.rmdir()


def _config_key(scenarios: Sequence[Scenario], cfg: CorpusConfig) -> dict[str, Any]:
    """What an episode's content depends on (not the episode count: episode i is the same in any run)."""
    return {
        "seed": cfg.seed,
        "sim_s": cfg.sim_s,
        "families": list(cfg.families) or ["none"],
        "severity": cfg.severity,
        "frequency": cfg.frequency,
        "levels": list(cfg.levels),
        "networks": [s.name for s in scenarios],
    }


def _episode_done(out: Path, ep: Episode) -> dict[str, Any] | None:
    f = out / "episodes" / f"{ep.episode_id}.json"
    return json.loads(f.read_text()) if f.exists() else None


def build_corpus(scenarios: Sequence[Scenario], out: Path, cfg: CorpusConfig, progress: bool = True) -> dict[str, Any]:
    """Run the episodes OUT lacks and assemble labels.jsonl and manifest.json from every episode's
    checkpoint (OUT/episodes/<id>.json, written as each episode ends): a stopped run resumes where it
    stopped, and a rerun with more --episodes extends the corpus."""
    from tqdm import tqdm

    out.mkdir(parents=True, exist_ok=True)
    key = _config_key(scenarios, cfg)
    key_file = out / "corpus_config.json"
    if key_file.exists() and json.loads(key_file.read_text()) != key:
        raise ValueError(
            f"--out {out}: holds a corpus built with other settings ({key_file}); use a new folder to change them"
        )
    key_file.write_text(json.dumps(key, indent=1) + "\n")
    (out / "episodes").mkdir(exist_ok=True)
    episodes = plan_episodes(scenarios, cfg)
    maps: dict[str, NetMap] = {}
    records, lines = [], []
    counts = {"crash_windows": 0, "safe_windows": 0, "frames": 0}
    skipped: dict[str, int] = {}
    for ep in tqdm(episodes, desc="corpus", unit="episode", disable=not progress, dynamic_ncols=True):
        done = _episode_done(out, ep)
        if done is None:
            # An episode stopped part-way may have left window folders: they are redone whole.
            for stale in (out / "samples").glob(f"{ep.episode_id}-*"):
                _remove(stale)
            netmap = maps.setdefault(ep.scenario.name, NetMap(ep.scenario.net_file))
            rec = _Recorder(ep, out, netmap, np.random.default_rng([cfg.seed, ep.seed, 7]))
            res = run_episode(ep, out / "routes", cfg.sim_s, rec.on_step)
            wins = rec.confirmed(res.sim_s)
            done = {
                "record": {**res.as_dict(), "windows": [w["window_id"] for w in wins], "skipped": rec.skipped},
                "windows": [{"kind": w["kind"], "frames": w["frames"]} for w in wins],
            }
            tmp = out / "episodes" / f"{ep.episode_id}.json.tmp"
            tmp.write_text(json.dumps(done, separators=(",", ":")))
            tmp.replace(out / "episodes" / f"{ep.episode_id}.json")  # atomic: no half checkpoint
        for k, n in done["record"]["skipped"].items():
            skipped[k] = skipped.get(k, 0) + n
        for win in done["windows"]:
            counts[f"{win['kind']}_windows"] += 1
            counts["frames"] += len(win["frames"])
            lines += [json.dumps(f, separators=(",", ":")) for f in win["frames"]]
        records.append(done["record"])
    (out / "labels.jsonl").write_text("\n".join(lines) + ("\n" if lines else ""))
    manifest = {
        "config": {"episodes": cfg.episodes, **key},
        "counts": counts,
        "skipped": skipped,
        "episodes": records,
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    return manifest
