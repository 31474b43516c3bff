"""Monte Carlo over scenarios x demand levels x seeds (x w_risk) for every metric's planner and
SUMO's own driver on the same seeds; episodes.csv, the choice of w_risk on calibration seeds, and
the table in the paper's layout (mixed, urban, highway).

Resumable: each finished episode is appended to episodes.csv at once, and a rerun of the same
command skips the episodes already there (the key: metric, scenario, level, family, seed, w_risk).
The rows are rewritten in task order at the end, so a local and a Ray run of the same command
write the same file (with lockstep timing, where an episode depends on its seed only); rows of
episodes outside this plan (another phase's, a larger run's) are kept after them, never dropped.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from sim_client.evaluation import mean_ci, wilson
from sim_client.planner.loop import EpisodeResult, PlannerConfig, as_driver, run_episode
from sim_client.stress import StressSpec

__all__ = [
    "ConfigMismatch",
    "EvalPlan",
    "best_w_risk",
    "evaluate",
    "read_rows",
    "summarise",
    "write_table",
]

KEY = ("metric", "scenario", "level", "family", "seed", "w_risk")
FIELDS = [f.name for f in dataclasses.fields(EpisodeResult)]


@dataclass(frozen=True)
class EvalPlan:
    """What to run: every metric at every w_risk, SUMO's driver once, on the same seeds."""

    base: PlannerConfig  # the shared settings (server, timing, lattice, other weights)
    scenarios: tuple[Path, ...]
    levels: tuple[str, ...]
    seeds: tuple[int, ...]
    metrics: tuple[str, ...]
    w_risks: tuple[float, ...]
    sumo_baseline: bool = True
    # Stress families ("none": the plain demand), each run on every seed, scenario and level, with
    # the shared severity and frequency (sim_client.stress).
    families: tuple[str, ...] = ("none",)
    severity: float = 0.8
    frequency: float = 0.1
    # Two phases: the seeds in `calibration_seeds` run the whole w_risk sweep; every other seed
    # runs each metric at its `chosen` w_risk alone (None: every seed runs the sweep).
    calibration_seeds: tuple[int, ...] = ()
    chosen: Mapping[str, float] | None = None

    def _stress(self, family: str) -> StressSpec | None:
        return None if family == "none" else StressSpec((family,), self.severity, self.frequency)

    def tasks(self) -> list[PlannerConfig]:
        out = []
        # Seeds outermost: a run stopped part-way holds whole seeds of every scenario and level.
        for seed in self.seeds:
            for scen in self.scenarios:
                for level in self.levels:
                    for family in self.families:
                        if self.chosen is not None and seed not in self.calibration_seeds:
                            drivers = [(m, self.chosen[m]) for m in self.metrics if m in self.chosen]
                        else:
                            drivers = [(m, w) for m in self.metrics for w in self.w_risks]
                        if self.sumo_baseline:
                            drivers.append(("sumo", self.base.weights.w_risk))
                        for m, w in drivers:
                            weights = dataclasses.replace(self.base.weights, w_risk=w)
                            out.append(
                                dataclasses.replace(
                                    self.base,
                                    scenario_dir=scen,
                                    level=level,
                                    seed=seed,
                                    driver=as_driver(m),
                                    weights=weights,
                                    stress=self._stress(family),
                                )
                            )
        return out


# What varies from task to task (the key, the table) or does not change an episode's outcome.
_PER_TASK = ("scenario_dir", "level", "driver", "seed", "stress", "grpc_target", "api_key", "keep_decisions")


def shared_config(plan: EvalPlan) -> dict[str, Any]:
    """The settings every episode of a plan shares (w_risk aside), as config.json holds them."""
    base = {k: v for k, v in dataclasses.asdict(plan.base).items() if k not in _PER_TASK}
    base["weights"] = {k: v for k, v in base["weights"].items() if k != "w_risk"}
    base.update(severity=plan.severity, frequency=plan.frequency)
    return json.loads(json.dumps(base, default=str))


class ConfigMismatch(ValueError):
    """OUT holds episodes run with other shared settings."""


def check_config(out_dir: Path, plan: EvalPlan) -> None:
    """Write OUT/config.json on the first run; later runs must share it (ValueError naming what differs)."""
    path = out_dir / "config.json"
    now = shared_config(plan)
    if not path.exists():
        path.write_text(json.dumps(now, indent=1, sort_keys=True) + "\n")
        return
    before = json.loads(path.read_text())
    diff = sorted(k for k in now.keys() | before.keys() if now.get(k) != before.get(k))
    if diff:
        said = "; ".join(f"{k} {before.get(k)!r} then, {now.get(k)!r} now" for k in diff)
        raise ConfigMismatch(f"{out_dir} holds episodes run with other settings ({said}): use another folder")


def task_key(cfg: PlannerConfig) -> tuple[str, ...]:
    return (cfg.driver, cfg.scenario_dir.name, cfg.level, cfg.family, str(cfg.seed), f"{cfg.weights.w_risk:g}")


def row_key(row: dict[str, Any]) -> tuple[str, ...]:
    return (
        str(row["metric"]),
        str(row["scenario"]),
        str(row["level"]),
        str(row["family"]),
        str(int(row["seed"])),
        f"{float(row['w_risk']):g}",
    )


def read_rows(path: Path) -> list[dict[str, Any]]:
    """episodes.csv as typed rows."""
    if not path.exists():
        return []
    types = {f.name: f.type for f in dataclasses.fields(EpisodeResult)}
    out = []
    with path.open() as f:
        for raw in csv.DictReader(f):
            row: dict[str, Any] = {}
            for k, v in raw.items():
                t = str(types.get(k, "str"))
                if t == "int":
                    row[k] = int(v)
                elif t == "float":
                    row[k] = float(v) if v not in ("", None) else math.nan  # a column added later
                elif t == "bool":
                    row[k] = v == "True"
                else:
                    row[k] = v
            for k in FIELDS:  # a column added after the file was written: empty
                if k not in row:
                    row[k] = math.nan if str(types[k]) == "float" else ""
            out.append(row)
    return out


def _episode_row(cfg: PlannerConfig) -> dict[str, Any]:
    """One task, run in whichever process the executor picked (a Ray task or this one)."""
    r = run_episode(cfg).result
    row = dataclasses.asdict(r)
    row["arrived"] = bool(row["arrived"])
    row["off_road"] = bool(row["off_road"])
    return row


def evaluate(
    plan: EvalPlan,
    out_dir: Path,
    executor: Literal["local", "ray"] = "local",
    workers: int = 1,
    address: str | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> list[dict[str, Any]]:
    """Run what episodes.csv lacks; the rows of every task, in task order. ConfigMismatch when OUT was
    run with other shared settings (config.json): resuming would mix two experiments."""
    out_dir.mkdir(parents=True, exist_ok=True)
    check_config(out_dir, plan)
    path = out_dir / "episodes.csv"
    done = {row_key(r): r for r in read_rows(path)}
    tasks = plan.tasks()
    todo = [t for t in tasks if task_key(t) not in done]
    if done and _header(path) != FIELDS:  # written before a column was added: rewrite it first
        _write(path, list(done.values()))
    new_file = not path.exists()
    with path.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=FIELDS)
        if new_file:
            writer.writeheader()
            f.flush()

        def record(_i: int, row: dict[str, Any]) -> None:
            writer.writerow(row)
            f.flush()  # a killed run keeps every finished episode
            done[row_key(row)] = row
            if progress is not None:
                progress(len(tasks) - len(todo) + sum(1 for t in todo if task_key(t) in done), len(tasks))

        if progress is not None:
            progress(len(tasks) - len(todo), len(tasks))
        if executor == "ray" and todo:
            from sim_client.ray_exec import run_tasks

            run_tasks(_episode_row, [(t,) for t in todo], workers, address, record)
        else:
            for i, t in enumerate(todo):
                record(i, _episode_row(t))
    rows = [done[task_key(t)] for t in tasks]
    planned = {task_key(t) for t in tasks}
    _write(path, rows + [r for k, r in done.items() if k not in planned])  # task order first
    return rows


def _header(path: Path) -> list[str]:
    with path.open(newline="") as f:
        return next(csv.reader(f), [])


def _write(path: Path, rows: Sequence[dict[str, Any]]) -> None:
    """episodes.csv with today's columns (a column a row lacks is left empty)."""
    tmp = path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    tmp.replace(path)  # a run killed while rewriting keeps the appended file


# ----------------------------------------------------------------------------- statistics


def summarise(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The table's cells of a set of episodes."""
    n = len(rows)
    col = sum(int(r["collisions"]) > 0 for r in rows)
    lo, hi = wilson(col, n)
    out: dict[str, Any] = {"episodes": n, "collisions_per_100": 100.0 * col / n if n else float("nan")}
    out["collisions_lo"], out["collisions_hi"] = 100 * lo, 100 * hi
    for name in ("conflicts", "ssm_conflicts", "route_completion", "mean_speed_mps", "decision_misses"):
        out[name], out[name + "_ci95"] = mean_ci([float(r[name]) for r in rows])
    decided = [r for r in rows if int(r["decisions"]) > 0]
    out["miss_share"] = (
        sum(int(r["decision_misses"]) for r in decided) / max(sum(int(r["decisions"]) for r in decided), 1)
        if decided
        else float("nan")
    )
    p50 = [float(r["decision_ms_p50"]) for r in decided if math.isfinite(float(r["decision_ms_p50"]))]
    out["decision_ms_p50"] = float(np.median(p50)) if p50 else float("nan")
    return out


def best_w_risk(rows: Sequence[dict[str, Any]], metric: str, seeds: set[int]) -> float | None:
    """The w_risk a metric does best with on the calibration seeds: the fewest collisions plus
    conflicts per episode among the weights whose route completion is at least half SUMO's
    driver's on the same seeds (all weights if none is), ties to the larger route completion."""
    cal = [r for r in rows if int(r["seed"]) in seeds]
    mine = [r for r in cal if r["metric"] == metric]
    if not mine:
        return None
    sumo = [float(r["route_completion"]) for r in cal if r["metric"] == "sumo"]
    floor = 0.5 * float(np.mean(sumo)) if sumo else 0.0
    scored = []
    for w in sorted({float(r["w_risk"]) for r in mine}):
        sel = [r for r in mine if float(r["w_risk"]) == w]
        comp = float(np.mean([float(r["route_completion"]) for r in sel]))
        harm = float(np.mean([int(r["collisions"]) + int(r["conflicts"]) for r in sel]))
        scored.append((comp < floor, harm, -comp, w))
    return min(scored)[3]


def _who_hit_whom(test_rows: Sequence[dict[str, Any]], chosen: Mapping[str, float]) -> list[str]:
    """Each driver's collisions on the test seeds (every family) by the AV's role, the other's
    side in the AV's frame and its type, with the AV's speed at the moment."""
    drivers: list[tuple[str, float | None]] = [*chosen.items(), ("sumo", None)]
    out = [
        "## who hit whom (test seeds, every family)",
        "",
        "The AV's role as SUMO reported it (collider: the AV ran into the other; victim: the other into "
        "the AV; overlap: footprints overlapped and SUMO reported nothing), where the other was in the "
        "AV's frame (front / rear / left / right, 90 deg sectors), and its type; rows written before "
        "these columns existed count as unattributed.",
        "",
        "| driver | collisions | collider / victim / overlap | front / rear / left / right | other's type "
        "| AV speed at impact (m/s) | unattributed |",
        "| --- | ---: | --- | --- | --- | ---: | ---: |",
    ]
    for m, w in drivers:
        hits = [
            r
            for r in test_rows
            if r["metric"] == m and (w is None or float(r["w_risk"]) == w) and int(r["collisions"]) > 0
        ]
        if not hits:
            continue
        known = [r for r in hits if r["collision_av_role"]]  # read_rows gives older rows ""
        roles = " / ".join(_count(known, "collision_av_role", ("collider", "victim", "overlap")))
        sides = " / ".join(_count(known, "collision_side", ("front", "rear", "left", "right")))
        types: dict[str, int] = {}
        for r in known:
            t = str(r["collision_party"]) or "gone"
            types[t] = types.get(t, 0) + 1
        speeds = [v for r in known if math.isfinite(v := float(r["collision_av_speed_mps"]))]
        speed = _fmt(*mean_ci(speeds), 1) if speeds else "-"
        kinds = ", ".join(f"{t} {n}" for t, n in sorted(types.items())) or "-"
        out.append(f"| {m} | {len(hits)} | {roles} | {sides} | {kinds} | {speed} | {len(hits) - len(known)} |")
    if out[-1].startswith("| ---"):  # nobody collided: say so rather than draw an empty table
        out[-3:] = ["No driver collided on the test seeds."]
    out.append("")
    return out


def _count(rows: Sequence[dict[str, Any]], column: str, values: Sequence[str]) -> list[str]:
    return [str(sum(r[column] == v for r in rows)) for v in values]


def _fmt(m: float, half: float, digits: int = 2) -> str:
    if not math.isfinite(m):
        return "-"
    return f"{m:.{digits}f}" if not math.isfinite(half) else f"{m:.{digits}f} ± {half:.{digits}f}"


def write_table(
    rows: Sequence[dict[str, Any]], out: Path, calibration_seeds: set[int], title: str, notes: Sequence[str] = ()
) -> tuple[Path, dict[str, float]]:
    """results.md: per metric at its best w_risk (chosen on the calibration seeds), on the test
    seeds, in the paper's layout; then every w_risk on every seed (the sweep). Also summary.csv."""
    metrics = [m for m in ("pora", "ttc1", "ttc2", "density") if any(r["metric"] == m for r in rows)]
    chosen = {m: w for m in metrics if (w := best_w_risk(rows, m, calibration_seeds)) is not None}
    for m in metrics:  # no calibration seeds: a metric run at one weight is reported at it
        weights = {float(r["w_risk"]) for r in rows if r["metric"] == m}
        if m not in chosen and len(weights) == 1:
            chosen[m] = weights.pop()
    all_seeds = {int(r["seed"]) for r in rows}
    test_seeds = all_seeds - calibration_seeds or all_seeds
    lines = [f"# {title}", ""]
    lines += list(notes)
    lines += [
        "",
        f"Calibration seeds {sorted(calibration_seeds) or 'none'}; test seeds {sorted(test_seeds)}. Each "
        "metric's w_risk is the one with the fewest collisions + conflicts per episode on the calibration "
        "seeds among those whose route completion is at least half SUMO's driver's: "
        + ", ".join(f"{m} {w:g}" for m, w in chosen.items())
        + ". Collisions per 100 episodes with a Wilson 95 % interval; means ± 95 % Student's t half-widths.",
        "",
    ]
    header = (
        "| driver | w_risk | episodes | collisions / 100 | conflicts / episode | SUMO ssm conflicts / episode "
        "| route completion | mean speed (m/s) | missed decisions |\n"
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"
    )
    summary_rows: list[dict[str, Any]] = []

    def line(name: str, w: str, sel: Sequence[dict[str, Any]], part: str, kind: str) -> str:
        s = summarise(sel)
        summary_rows.append({"part": part, "kind": kind, "driver": name, "w_risk": w, **s})
        miss = "-" if name == "sumo" else f"{100 * s['miss_share']:.1f} %"
        return (
            f"| {name} | {w} | {s['episodes']} | {s['collisions_per_100']:.1f} "
            f"[{s['collisions_lo']:.1f}, {s['collisions_hi']:.1f}] | {_fmt(s['conflicts'], s['conflicts_ci95'])} | "
            f"{_fmt(s['ssm_conflicts'], s['ssm_conflicts_ci95'])} | "
            f"{_fmt(s['route_completion'], s['route_completion_ci95'])} | "
            f"{_fmt(s['mean_speed_mps'], s['mean_speed_mps_ci95'], 1)} | {miss} |"
        )

    test_rows = [r for r in rows if int(r["seed"]) in test_seeds]
    families = sorted({str(r["family"]) for r in rows})
    parts: list[tuple[str, str, list[dict[str, Any]]]] = [
        (kind, f"{kind} (test seeds)", [r for r in test_rows if kind == "mixed" or r["kind"] == kind])
        for kind in ("mixed", "urban", "highway")
    ]
    if families != ["none"]:  # a stressed run: every family apart, mixed kinds
        parts += [
            (f"family={fam}", f"stress family {fam} (test seeds, mixed)", [r for r in test_rows if r["family"] == fam])
            for fam in families
        ]
    for kind, heading, sel_kind in parts:
        if not sel_kind:
            continue
        lines += [f"## {heading}", "", header]
        for m, w in chosen.items():
            sel = [r for r in sel_kind if r["metric"] == m and float(r["w_risk"]) == w]
            if sel:  # a run stopped part-way may not have reached this metric's test episodes
                lines.append(line(m, f"{w:g}", sel, "test", kind))
        sumo = [r for r in sel_kind if r["metric"] == "sumo"]
        if sumo:
            lines.append(line("sumo", "-", sumo, "test", kind))
        lines.append("")
    lines += _who_hit_whom(test_rows, chosen)
    # The sweep on the calibration seeds (where every weight ran), or on every seed without a split.
    swept = [r for r in rows if int(r["seed"]) in calibration_seeds] or list(rows)
    where = "calibration seeds" if calibration_seeds else "every seed"
    lines += [f"## the w_risk sweep ({where}, mixed)", "", header]
    for m in metrics:
        for w in sorted({float(r["w_risk"]) for r in swept if r["metric"] == m}):
            sel = [r for r in swept if r["metric"] == m and float(r["w_risk"]) == w]
            lines.append(line(m, f"{w:g}", sel, "sweep", "mixed"))
    lines.append("")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n")
    if summary_rows:
        with (out.parent / "summary.csv").open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(summary_rows[0].keys()))
            writer.writeheader()
            writer.writerows(summary_rows)
    return out, chosen
