"""The RL study (issue 18, item 3) as one resumable run: `pora rl study`.

Every metric x seed gets the same frozen encoder (the server's), budget, scenarios and PPO
settings; SUMO's driver is the fixed baseline. Phases, each resumable across sittings:

1. catalogues: the training scenarios (`pora sim scenarios --only`) and the holdout cities
   (`build_holdout_catalogue`, evaluation only), built once under OUT unless given;
2. trainings: `OUT/runs/<metric>-seed<k>`, `sim_client.rl.train` (it resumes from its latest
   checkpoint); a finished one leaves `done.json` with its steps and is skipped;
3. episodes: every evaluation task of every table (`plan_episodes`), run where missing, each
   appended to `OUT/episodes.jsonl` as it finishes (a sitting killed mid-way loses at most the
   episodes in flight; a torn last line is ignored);
4. tables: `sim_client.rl_study_tables` writes results.md, results.json, one CSV per table and
   the learning curves from everything finished (rerunning gives the same tables).

An episode's key is its task without the server's address (a study moved to another port
resumes) plus the trained steps of its policy (a longer budget evaluates the longer training).
"""

from __future__ import annotations

import json
import zipfile
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field, replace
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Literal

from sim_client.env import METRICS, EnvConfig, Metric, Observation, RewardWeights
from sim_client.rl import (
    DEFAULT_TRAINING_SCENARIOS,
    EpisodeRecord,
    EpisodeTask,
    ScenarioChoice,
    TrainConfig,
    run_episode,
    train,
)
from sim_client.stress import FAMILIES

__all__ = [
    "SECTIONS",
    "StudyConfig",
    "StudyRun",
    "is_holdout",
    "load_records",
    "plan_episodes",
    "plan_trainings",
    "prepare_catalogues",
    "risk_gammas",
    "run_study",
]

# The tables' episode sets, in the order they run.
SECTIONS: tuple[str, ...] = ("check", "main", "zero_shot", "stress", "penetration")
BASELINE = "sumo"  # SUMO's driver as the AV: the fixed baseline of every table but penetration


@dataclass
class StudyConfig:
    """Everything the study depends on; the defaults are issue 18's study."""

    out: Path  # the study folder: catalogues, runs, episodes.jsonl, tables
    server_url: str = "http://127.0.0.1:8000"  # a running `pora serve` (its encoder: the frozen one)
    api_key: str | None = None
    catalogue: Path | None = None  # training catalogue root (None: built under OUT/catalogue, seed 0)
    holdout: Path | None = None  # holdout catalogue root (None: built under OUT/holdout from data/holdout)
    scenarios: tuple[str, ...] = DEFAULT_TRAINING_SCENARIOS  # training scenarios, by catalogue name
    metrics: tuple[Metric, ...] = METRICS
    seeds: int = 3  # training seeds 0..seeds-1 per metric
    timesteps: int = 50_000  # decision steps per training (the same for every metric)
    observation: Observation = "latent"  # sim_client.env.OBSERVATIONS
    normalize: bool = True  # VecNormalize of observations and returns (TrainConfig), the same for every metric
    speed_cap: float | None = None  # RewardWeights.speed_cap in training, the same for every metric
    scenario_choice: ScenarioChoice = "episodes"  # TrainConfig.scenario_choice, the same for every metric
    ent_coef: float = 0.0  # TrainConfig.ent_coef (PPO's entropy bonus), the same for every metric
    max_accel_mps2: float = EnvConfig.max_accel_mps2  # m/s², the throttle's +1, the same for every metric
    max_decel_mps2: float = EnvConfig.max_decel_mps2  # m/s², the throttle's -1, the same for every metric
    # Each metric's gamma set so that its risk costs SUMO's driver this share of its progress pay on the
    # training scenarios (sim_client.risk_calibration, OUT/risk_calibration.json); None: gamma 1 for all.
    risk_share: float | None = None
    calibration_episodes: int = 3  # per training scenario, at the training level
    calibration_seed: int = 500  # the first calibration episode's seed (apart from eval_seed's)
    train_level: str = "free"
    n_envs: int = 1
    train_executor: Literal["local", "batched", "ray"] = "local"
    n_steps: int = 256  # PPO rollout length per environment
    checkpoint_every: int = 2_048
    levels: tuple[str, ...] = ("low", "free", "congested")  # main table's demand levels
    episodes: int = 10  # main table: per controller seed, scenario and level
    eval_seed: int = 1000  # first episode seed, the same for every controller
    zero_shot_episodes: int = 5  # per controller seed and holdout city, at the training level
    stress: tuple[str, ...] = FAMILIES
    severities: tuple[float, ...] = (0.5, 0.9)
    frequency: float = 0.1
    stress_episodes: int = 5  # per controller seed, training scenario, family and severity
    penetration: tuple[float, ...] = (0.0, 0.25, 0.5)  # shares of the cars the policy drives
    penetration_radius_m: float | None = 100.0  # decide cars within this distance of the AV (None: all)
    penetration_episodes: int = 5  # per controller seed, training scenario and share
    check_episodes: int = 1  # per controller seed and training scenario, at the training level
    warmup_s: float = 60.0
    max_episode_s: float | None = None  # None: 2 x SUMO's driver's expected time for the route
    executor: Literal["local", "ray"] = "local"  # evaluation episodes
    workers: int = 1
    ray_address: str | None = None
    holdout_data: Path | None = None  # the reference-data folder for the holdout build (default ../shared/data)
    catalogue_duration_s: float = 3600.0  # s of demand in the catalogues the study builds
    # The tables whose missing episodes this sitting runs (the tables are written from every
    # finished episode either way): e.g. ("check", "main") to have the main table first.
    sections: tuple[str, ...] = SECTIONS
    # "drawn": each episode's route drawn from its seed (so a scenario's levels share the seeds'
    # routes, and ten seeds on the 12-route junction drove six); "cycled": episode i of a table's
    # scenario drives route i (modulo the scenario's routes), so n episodes cover min(n, routes).
    routes: Literal["drawn", "cycled"] = "drawn"


@dataclass
class StudyRun:
    """What `run_study` did, for the caller's report."""

    trained: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    episodes_run: int = 0
    episodes_kept: int = 0
    tables: Path | None = None


def is_holdout(scenario_dir: Path) -> bool:
    return bool(json.loads((Path(scenario_dir) / "scenario.json").read_text()).get("holdout", False))


def _built(root: Path) -> list[Path]:
    return sorted(p.parent for p in root.glob("*/scenario.json"))


def prepare_catalogues(cfg: StudyConfig) -> tuple[list[Path], list[Path]]:
    """(training scenario folders, holdout city folders), building what is missing. Training on a
    holdout scenario and evaluating zero-shot on a training one are refused."""
    from sim_client.scenarios import build_catalogue, build_holdout_catalogue

    cat = cfg.catalogue or cfg.out / "catalogue"
    have = {p.name for p in _built(cat)}
    if cfg.catalogue is None and not set(cfg.scenarios) <= have:
        build_catalogue(
            cat, seed=0, only=[s for s in cfg.scenarios if s not in have], duration_s=cfg.catalogue_duration_s
        )
    train_dirs = [cat / s for s in cfg.scenarios]
    missing = [str(p) for p in train_dirs if not (p / "scenario.json").exists()]
    if missing:
        raise ValueError(f"--scenarios: no such scenario in {cat}: {', '.join(missing)}")
    held = [p.name for p in train_dirs if is_holdout(p)]
    if held:
        raise ValueError(f"--scenarios: {', '.join(held)} are holdout scenarios (evaluation only): refusing to train")
    hold = cfg.holdout or cfg.out / "holdout"
    if cfg.holdout is None and not _built(hold):
        build_holdout_catalogue(hold, seed=0, data_dir=cfg.holdout_data, duration_s=cfg.catalogue_duration_s)
    hold_dirs = _built(hold)
    if not hold_dirs:
        raise ValueError(f"--holdout {hold}: no scenario (build it with `pora sim scenarios --holdout`)")
    not_held = [p.name for p in hold_dirs if not is_holdout(p)]
    if not_held:
        raise ValueError(f"--holdout {hold}: {', '.join(not_held)} are not holdout scenarios (training data)")
    return train_dirs, hold_dirs


def plan_trainings(
    cfg: StudyConfig, train_dirs: Sequence[Path], gammas: Mapping[str, float] | None = None
) -> list[TrainConfig]:
    """Every metric x seed's training; `gammas`: each metric's risk weight (default 1 for all)."""
    return [
        TrainConfig(
            metric=m,
            scenarios=list(train_dirs),
            level=cfg.train_level,
            timesteps=cfg.timesteps,
            seed=k,
            server_url=cfg.server_url,
            api_key=cfg.api_key,
            out_dir=cfg.out / "runs" / f"{m}-seed{k}",
            observation=cfg.observation,
            normalize_observation=cfg.normalize,
            normalize_reward=cfg.normalize,
            weights=RewardWeights(gamma=(gammas or {}).get(m, 1.0), speed_cap=cfg.speed_cap),
            scenario_choice=cfg.scenario_choice,
            ent_coef=cfg.ent_coef,
            max_accel_mps2=cfg.max_accel_mps2,
            max_decel_mps2=cfg.max_decel_mps2,
            n_envs=cfg.n_envs,
            executor=cfg.train_executor,
            n_steps=cfg.n_steps,
            checkpoint_every=cfg.checkpoint_every,
            warmup_s=cfg.warmup_s,
            max_episode_s=cfg.max_episode_s,
        )
        for m in cfg.metrics
        for k in range(cfg.seeds)
    ]


def risk_gammas(cfg: StudyConfig, train_dirs: Sequence[Path], log: Callable[[str], None] = print) -> dict[str, float]:
    """The study's calibrated risk weights (cfg.risk_share set), measured once into OUT/risk_calibration.json."""
    from sim_client.risk_calibration import CalibrationInputs, calibrated_gammas

    assert cfg.risk_share is not None
    inputs = CalibrationInputs(
        share=cfg.risk_share,
        scenarios=tuple(str(d) for d in train_dirs),
        level=cfg.train_level,
        episodes=cfg.calibration_episodes,
        seed=cfg.calibration_seed,
        warmup_s=cfg.warmup_s,
        max_episode_s=cfg.max_episode_s,
    )
    gammas = calibrated_gammas(inputs, cfg.out / "risk_calibration.json", cfg.server_url, cfg.api_key, cfg.metrics, log)
    log("pora rl study: risk weights " + ", ".join(f"{m} {g:.3g}" for m, g in gammas.items()))
    return gammas


def _done_steps(run: Path) -> int:
    f = run / "done.json"
    return int(json.loads(f.read_text())["timesteps"]) if f.exists() else -1


def _model_steps(model: Path) -> int:
    """The decision steps a saved SB3 model was trained for (its zip's "data", without torch)."""
    try:
        with zipfile.ZipFile(model) as z:
            return int(json.loads(z.read("data"))["num_timesteps"])
    except (OSError, KeyError, ValueError, zipfile.BadZipFile):
        return -1


def _finished(tc: TrainConfig) -> bool:
    """done.json says so, or (a sitting killed between saving the model and writing done.json)
    the final model.zip holds the whole budget: then done.json is written now, and the model is
    not overwritten by a retrain from an earlier checkpoint."""
    if _done_steps(tc.out_dir) >= tc.timesteps and (tc.out_dir / "model.zip").exists():
        return True
    if _model_steps(tc.out_dir / "model.zip") >= tc.timesteps:
        (tc.out_dir / "done.json").write_text(json.dumps({"timesteps": tc.timesteps}) + "\n")
        return True
    return False


def plan_episodes(
    cfg: StudyConfig, train_dirs: Sequence[Path], hold_dirs: Sequence[Path]
) -> list[tuple[str, EpisodeTask]]:
    """(section, task) for every episode of every table. Controllers are named `<metric>/seed<k>`
    (the tables pool a metric's seeds and show each) and `sumo`."""
    base = EpisodeTask(
        controller="",
        policy="",
        scenario_dir="",
        level=cfg.train_level,
        seed=cfg.eval_seed,
        server_url=cfg.server_url,
        observation=cfg.observation,
        api_key=cfg.api_key,
        warmup_s=cfg.warmup_s,
        max_episode_s=cfg.max_episode_s,
        frequency=cfg.frequency,
    )
    trained = [
        (f"{m}/seed{k}", str(cfg.out / "runs" / f"{m}-seed{k}" / "model.zip"))
        for m in cfg.metrics
        for k in range(cfg.seeds)
    ]
    every = [*trained, (BASELINE, "sumo")]
    out: list[tuple[str, EpisodeTask]] = []

    def add(section: str, controllers: Sequence[tuple[str, str]], scenarios: Sequence[Path], n: int, **kw: Any) -> None:
        for name, policy in controllers:
            for s in scenarios:
                for i in range(n):
                    task = replace(
                        base,
                        controller=name,
                        policy=policy,
                        scenario_dir=str(s),
                        seed=cfg.eval_seed + i,
                        route=i if cfg.routes == "cycled" else None,
                    )
                    out.append((section, replace(task, **kw)))

    add("check", every, train_dirs, cfg.check_episodes)
    for lv in cfg.levels:
        add("main", every, train_dirs, cfg.episodes, level=lv)
    add("zero_shot", every, hold_dirs, cfg.zero_shot_episodes)
    for fam in cfg.stress:
        for sev in cfg.severities:
            add("stress", every, train_dirs, cfg.stress_episodes, family=fam, severity=sev)
    if cfg.stress:
        # The plain traffic on the same seeds: a stressed episode is its plain one but for the
        # family (sim_client.env), so the stress table reads as the difference, paired on seeds.
        add("stress", every, train_dirs, cfg.stress_episodes)
    for share in cfg.penetration:
        add(
            "penetration",
            trained,
            train_dirs,
            cfg.penetration_episodes,
            penetration=share,
            penetration_radius_m=cfg.penetration_radius_m,
        )
    return out


def task_key(section: str, task: EpisodeTask, trained_steps: int) -> str:
    d = asdict(task)
    d.pop("server_url")
    d.pop("api_key")
    if d["route"] is None:  # drawn from the seed: the key episodes had before the field existed
        d.pop("route")
    return json.dumps({"section": section, "task": d, "trained_steps": trained_steps}, sort_keys=True)


def load_records(path: Path) -> dict[str, EpisodeRecord]:
    """The finished episodes by key (a torn last line, from a sitting killed mid-write, is skipped)."""
    out: dict[str, EpisodeRecord] = {}
    if not path.exists():
        return out
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        out[row["key"]] = EpisodeRecord(**row["record"])
    return out


def _run_missing(
    tasks: Sequence[EpisodeTask],
    cfg: StudyConfig,
    on_record: Callable[[int, EpisodeRecord], None],
) -> None:
    if cfg.executor == "ray":
        from sim_client.ray_exec import run_tasks

        run_tasks(run_episode, [(t,) for t in tasks], cfg.workers, cfg.ray_address, on_record)
    elif cfg.workers <= 1:
        for i, t in enumerate(tasks):
            on_record(i, run_episode(t))
    else:
        with ProcessPoolExecutor(cfg.workers, mp_context=get_context("spawn")) as pool:
            futures = {pool.submit(run_episode, t): i for i, t in enumerate(tasks)}
            for fut in as_completed(futures):
                on_record(futures[fut], fut.result())


def run_study(
    cfg: StudyConfig,
    progress: bool = True,
    tables_only: bool = False,
    log: Callable[[str], None] = print,
    train_missing: bool = True,
) -> StudyRun:
    """Train what is unfinished, evaluate what is missing, write the tables (see the module doc).

    `train_missing=False` trains nothing and evaluates only the controllers already trained (and
    SUMO's driver): a sitting beside another that is still training, so that the finished
    controllers' tables need not wait for the last training. Both append to the same
    episodes.jsonl (one line per write, with O_APPEND, so lines do not interleave); an episode
    both happen to run is kept once (the key is the same)."""
    bad = [s for s in cfg.sections if s not in SECTIONS]
    if bad or not cfg.sections:
        raise ValueError(f"--sections: {', '.join(bad) or 'none given'}: choose from {', '.join(SECTIONS)}")
    from tqdm import tqdm

    from sim_client.rl_study_tables import write_study_tables

    cfg.out.mkdir(parents=True, exist_ok=True)
    report = StudyRun()
    train_dirs, hold_dirs = prepare_catalogues(cfg)
    trainings = plan_trainings(cfg, train_dirs)
    if not tables_only and train_missing and cfg.risk_share is not None and not all(map(_finished, trainings)):
        trainings = plan_trainings(cfg, train_dirs, risk_gammas(cfg, train_dirs, log))
    if not tables_only and train_missing:
        for i, tc in enumerate(trainings, 1):
            name = tc.out_dir.name
            if _finished(tc):
                report.skipped.append(name)
                continue
            log(f"pora rl study: training {i}/{len(trainings)} {name} ({cfg.timesteps} steps)")
            train(tc, progress=progress)
            (tc.out_dir / "done.json").write_text(json.dumps({"timesteps": cfg.timesteps}) + "\n")
            report.trained.append(name)
    steps = {str(tc.out_dir / "model.zip"): _done_steps(tc.out_dir) for tc in trainings}
    planned = plan_episodes(cfg, train_dirs, hold_dirs)
    keys = [task_key(sec, t, steps.get(t.policy, 0)) for sec, t in planned]
    path = cfg.out / "episodes.jsonl"
    done = load_records(path)
    todo = [i for i, k in enumerate(keys) if k not in done]
    ready = [
        i
        for i in todo
        if planned[i][0] in cfg.sections
        and (planned[i][1].policy == "sumo" or steps.get(planned[i][1].policy, -1) >= cfg.timesteps)
    ]
    report.episodes_kept = len(keys) - len(todo)
    if not tables_only and ready:
        bar = tqdm(
            total=len(keys), initial=report.episodes_kept, desc="study episodes", unit="ep", disable=not progress
        )
        with path.open("a") as f:
            if path.stat().st_size and not path.read_bytes().endswith(b"\n"):
                f.write("\n")  # after a torn last line (a sitting killed mid-write): a line of its own

            def record(j: int, rec: EpisodeRecord) -> None:
                i = ready[j]
                f.write(json.dumps({"key": keys[i], "section": planned[i][0], "record": asdict(rec)}) + "\n")
                f.flush()
                done[keys[i]] = rec
                report.episodes_run += 1
                bar.update(1)

            _run_missing([planned[i][1] for i in ready], cfg, record)
        bar.close()
    sections: dict[str, list[EpisodeRecord]] = {s: [] for s in SECTIONS}
    for (sec, _t), k in zip(planned, keys, strict=True):
        if k in done:
            sections[sec].append(done[k])
    missing = len(keys) - sum(len(v) for v in sections.values())
    report.tables = write_study_tables(
        sections,
        cfg,
        {tc.out_dir.name: tc.out_dir / "curves.csv" for tc in trainings},
        missing=missing,
    )
    return report
