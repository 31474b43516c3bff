"""PPO controllers trained against the served risk, and their Monte Carlo evaluation.

Training (`train`) is stable-baselines3 PPO on the environment's observation (the frozen
encoder's latent, the same for every metric: the paper's fairness rule, plus the AV's own
state), checkpointed and resumable. Evaluation (`evaluate_episodes`) runs seeded episodes of
each controller in each scenario and level, locally over processes or on Ray, and returns one
record per episode; `sim_client.evaluation` turns them into the paper's table.
"""

from __future__ import annotations

import csv
import json
import re
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Literal, cast, get_args

import gymnasium as gym
import numpy as np

from sim_client.clients import ScoringClient
from sim_client.env import EnvConfig, Metric, Observation, PoraDrivingEnv, RewardWeights
from sim_client.stress import StressSpec

__all__ = [
    "DEFAULT_TRAINING_SCENARIOS",
    "EpisodeRecord",
    "EpisodeTask",
    "MultiScenarioEnv",
    "TrainConfig",
    "action_limits",
    "check_episodes",
    "evaluate_episodes",
    "latest_checkpoint",
    "load_normalizer",
    "normalizer_path",
    "run_episode",
    "train",
]


# The scenarios the RL study trains on (`pora rl study`, `pora sim scenarios` names): one urban,
# one highway. The reward's test shows on each that standing still earns less than SUMO's driver.
DEFAULT_TRAINING_SCENARIOS: tuple[str, ...] = ("gen-signalised-4way", "gen-highway-3lane")


ScenarioChoice = Literal["episodes", "steps"]


class MultiScenarioEnv(gym.Env[np.ndarray, np.ndarray]):
    """Each episode in one of several scenarios, chosen by the env's own seeded RNG: `choice`
    "episodes" draws each episode's uniformly; "steps" takes the scenario that has had the fewest
    decision steps so far (ties drawn), so that every scenario gets the same share of the experience.
    Why "steps": a 3 km highway episode is 200-250 decision steps and an urban one 25-160, so with
    episodes drawn alike the junction was about a tenth of what a controller learned from
    (docs/results/rl_study.md, "Sixth sitting"). `client`, if given, makes every scenario's server
    calls (a broker's, in a batched vector env)."""

    def __init__(
        self, configs: Sequence[EnvConfig], client: ScoringClient | None = None, choice: ScenarioChoice = "episodes"
    ):
        super().__init__()
        if not configs:
            raise ValueError("no scenarios")
        if choice not in get_args(ScenarioChoice):
            raise ValueError(f"scenario choice: {choice!r}; one of episodes, steps")
        self.configs = list(configs)
        self.choice = choice
        self.steps_in = [0] * len(self.configs)  # decision steps taken in each scenario by this env
        self.client = client
        self.envs: dict[int, PoraDrivingEnv] = {}
        first = self._env(0)
        self.observation_space = first.observation_space
        self.action_space = first.action_space
        self.current: PoraDrivingEnv = first
        self.index = 0

    def _env(self, i: int) -> PoraDrivingEnv:
        if i not in self.envs:
            self.envs[i] = PoraDrivingEnv(self.configs[i], client=self.client)
        return self.envs[i]

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        if self.choice == "steps":
            fewest = min(self.steps_in)
            ties = [k for k, n in enumerate(self.steps_in) if n == fewest]
            i = ties[int(self.np_random.integers(len(ties)))]
        else:
            i = int(self.np_random.integers(len(self.configs)))
        self.index = i
        if self.current is not self._env(i):
            self.current._close_session()  # libsumo: one simulation per process
        self.current = self._env(i)
        return self.current.reset(seed=int(self.np_random.integers(0, 2**31 - 1)), options=options)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.steps_in[self.index] += 1
        return self.current.step(action)

    def close(self) -> None:
        for env in self.envs.values():
            env.close()


@dataclass
class TrainConfig:
    """PPO against the server; every hyperparameter documented (CleanRL style)."""

    metric: Metric = "pora"  # the risk R in the reward
    scenarios: list[Path] = field(default_factory=list)  # catalogue folders
    # How each episode's scenario is chosen (MultiScenarioEnv): "episodes" alike, or "steps": the one
    # with the fewest decision steps so far, so each scenario is the same share of the experience.
    scenario_choice: ScenarioChoice = "episodes"
    level: str = "free"  # demand level
    timesteps: int = 20_000  # decision steps in total (0.5 s each)
    seed: int = 0
    server_url: str = "http://127.0.0.1:8000"
    api_key: str | None = None
    out_dir: Path = Path("runs/rl")
    observation: Observation = "latent"  # sim_client.env.OBSERVATIONS
    n_envs: int = 1  # parallel environments (subprocesses: libsumo runs one simulation per process)
    # Where the environments run: subprocesses each calling the server ("local"), subprocesses whose
    # calls the parent sends together, one wave for every environment ("batched", BatchedVecEnv),
    # or Ray actors ("ray").
    executor: Literal["local", "batched", "ray"] = "local"
    ray_address: str | None = None  # an existing Ray cluster (default: start a local one)
    n_steps: int = 256  # rollout length per env before each update
    batch_size: int = 64
    n_epochs: int = 5
    learning_rate: float = 3e-4
    gamma: float = 0.99  # discount
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.0  # the entropy bonus (CleanRL's continuous PPO: 0); a run resumes only with its own
    net_arch: tuple[int, ...] = (64, 64)
    log_std_init: float = -0.5  # initial exploration noise, std = exp(-0.5) ~ 0.6 of the action range
    # Running mean and variance of the observations and of the discounted return (SB3's VecNormalize,
    # as CleanRL's continuous PPO normalises both). Why: the latent's informative part varies by a
    # std of ~0.17 around offsets up to 1.3, and returns span hundreds of reward units; unnormalised,
    # the 50,000-step controllers drove open loop (docs/results/rl_study.md). The observation
    # statistics travel with the model (vecnormalize.pkl beside model.zip) and are frozen at evaluation.
    normalize_observation: bool = True
    normalize_reward: bool = True
    clip_normalized: float = 10.0  # normalised observations and rewards are clipped to +-this
    checkpoint_every: int = 2_048  # decision steps between checkpoints
    warmup_s: float = 60.0  # s of traffic before the AV enters
    max_episode_s: float | None = None  # s, the time limit; None: 2 x SUMO's driver's expected time for the route
    depart_speed_mps: float = 5.0  # the AV's speed when it enters
    # m/s², the throttle's +1 and -1 (EnvConfig; env.throttle_accel). The controller is evaluated with
    # the limits it was trained with (action_limits reads them from the run's config.json).
    max_accel_mps2: float = EnvConfig.max_accel_mps2
    max_decel_mps2: float = EnvConfig.max_decel_mps2
    weights: RewardWeights = field(default_factory=RewardWeights)

    def env_configs(self) -> list[EnvConfig]:
        return [
            EnvConfig(
                scenario_dir=Path(s),
                level=self.level,
                server_url=self.server_url,
                api_key=self.api_key,
                metric=self.metric,
                observation=self.observation,
                weights=self.weights,
                warmup_s=self.warmup_s,
                max_episode_s=self.max_episode_s,
                depart_speed_mps=self.depart_speed_mps,
                max_accel_mps2=self.max_accel_mps2,
                max_decel_mps2=self.max_decel_mps2,
            )
            for s in self.scenarios
        ]


NORMALIZER_FILE = "vecnormalize.pkl"  # the observation/return statistics beside a model.zip


def normalizer_path(model: Path) -> Path:
    """Where a model's VecNormalize statistics are: beside it, as NORMALIZER_FILE for a final
    model.zip and as SB3's CheckpointCallback names them (ppo_vecnormalize_N_steps.pkl) for a checkpoint."""
    m = re.match(r"(.*)_(\d+)_steps\.zip$", model.name)
    if m:
        return model.with_name(f"{m.group(1)}_vecnormalize_{m.group(2)}_steps.pkl")
    return model.with_name(NORMALIZER_FILE)


def _unchanged(obs: np.ndarray) -> np.ndarray:
    return obs


def load_normalizer(model: Path) -> Callable[[np.ndarray], np.ndarray]:
    """The observation transform a controller was trained with: its frozen VecNormalize statistics,
    or the identity for one trained without (no statistics beside it)."""
    path = normalizer_path(model)
    if not path.exists():
        return _unchanged
    import pickle

    with path.open("rb") as f:
        norm = pickle.load(f)  # a VecNormalize without its venv: normalize_obs needs only the statistics
    norm.training = False

    def normalize(obs: np.ndarray) -> np.ndarray:
        return np.asarray(norm.normalize_obs(obs), dtype=np.float32)

    return normalize


def action_limits(model: Path) -> tuple[float, float]:
    """(max_accel_mps2, max_decel_mps2) a controller was trained with, from its run's config.json
    (beside a final model.zip, one folder up from a checkpoint); TrainConfig's defaults for a run
    from before they were recorded, or a model with no run folder."""
    for folder in (model.parent, model.parent.parent):
        path = folder / "config.json"
        if path.exists():
            return _saved_limits(json.loads(path.read_text()))
    return _saved_limits({})


def _saved_limits(saved: dict[str, Any]) -> tuple[float, float]:
    """The throttle limits of a run's saved config (TrainConfig's defaults where it has none)."""
    return (
        float(saved.get("max_accel_mps2", TrainConfig.max_accel_mps2)),
        float(saved.get("max_decel_mps2", TrainConfig.max_decel_mps2)),
    )


def latest_checkpoint(folder: Path) -> tuple[Path, int] | None:
    best: tuple[Path, int] | None = None
    for p in folder.glob("ppo_*_steps.zip"):
        m = re.match(r"ppo_(\d+)_steps\.zip", p.name)
        if m and (best is None or int(m.group(1)) > best[1]):
            best = (p, int(m.group(1)))
    return best


def make_env(configs: list[EnvConfig], seed: int, choice: ScenarioChoice = "episodes") -> Callable[..., gym.Env]:
    """A picklable thunk building a monitored multi-scenario env, seeded, for any vector env:
    called with no argument (SB3's, Ray's) it makes its own server connections; called with a
    client (BatchedVecEnv's broker) it makes its calls through that one."""

    def thunk(client: ScoringClient | None = None) -> gym.Env:
        from stable_baselines3.common.monitor import Monitor

        env = Monitor(MultiScenarioEnv(configs, client=client, choice=choice), info_keywords=())
        env.reset(seed=seed)
        return env

    return thunk


def train(cfg: TrainConfig, progress: bool = True) -> Path:
    """Train (or resume) a PPO controller; returns the final model's path. Holdout scenarios
    (scenario.json "holdout": true) are evaluation only: training on one is refused."""
    metas = [Path(s) / "scenario.json" for s in cfg.scenarios]
    held = [m.parent.name for m in metas if m.exists() and json.loads(m.read_text()).get("holdout")]
    if held:
        raise ValueError(f"refusing to train on holdout scenarios (evaluation only): {', '.join(held)}")
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv, VecNormalize

    out = Path(cfg.out_dir)
    ckpt_dir = out / "checkpoints"
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    meta = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()}
    meta["scenarios"] = [str(s) for s in cfg.scenarios]
    meta["out_dir"] = str(out)
    if latest_checkpoint(ckpt_dir) is not None and (out / "config.json").exists():
        # A run resumes with the reward it was trained with: its weights are in its config.json
        # (a weight missing there, from before it existed, had its default).
        saved = json.loads((out / "config.json").read_text())
        was = {**asdict(RewardWeights()), **saved.get("weights", {})}
        changed = sorted(k for k, v in asdict(cfg.weights).items() if was.get(k) != v)
        if changed:
            raise ValueError(
                f"{out}: trained with reward weights {', '.join(f'{k}={was.get(k)}' for k in changed)}; "
                "resume it with the same weights (or train a new run)"
            )
        # The checkpoint carries its PPO settings, and SB3 loads those: another entropy bonus asked
        # for here would be silently ignored, so it is refused (a run from before the field had 0).
        if saved.get("ent_coef", 0.0) != cfg.ent_coef:
            raise ValueError(
                f"{out}: trained with ent_coef={saved.get('ent_coef', 0.0)}; "
                "resume it with the same (or train a new run)"
            )
        # A policy's actions mean what its throttle limits made them mean in training.
        was_limits = _saved_limits(saved)
        if was_limits != (cfg.max_accel_mps2, cfg.max_decel_mps2):
            raise ValueError(
                f"{out}: trained with max_accel_mps2={was_limits[0]}, max_decel_mps2={was_limits[1]}; "
                "resume it with the same (or train a new run)"
            )
    (out / "config.json").write_text(json.dumps(meta, indent=2, default=str) + "\n")

    configs = cfg.env_configs()
    thunks = [make_env(configs, cfg.seed * 1000 + i, cfg.scenario_choice) for i in range(cfg.n_envs)]
    vec: VecEnv
    if cfg.executor == "ray":
        from sim_client.ray_vec_env import RayVecEnv

        vec = RayVecEnv(thunks, address=cfg.ray_address)
    elif cfg.executor == "batched":
        from sim_client.batched_vec_env import BatchedVecEnv

        vec = BatchedVecEnv(thunks, cfg.server_url, api_key=cfg.api_key)
    elif cfg.n_envs > 1:
        vec = SubprocVecEnv(thunks, start_method="spawn")
    else:
        vec = DummyVecEnv(thunks)
    vec.seed(cfg.seed)
    resume = latest_checkpoint(ckpt_dir)
    normalized = cfg.normalize_observation or cfg.normalize_reward
    stats = None
    if resume is not None:
        # A run resumes the way it was trained: its checkpoint has statistics beside it exactly when it was normalised.
        stats = normalizer_path(resume[0])
        if stats.exists() != normalized:
            vec.close()
            raise ValueError(
                f"{resume[0]}: trained with normalisation: resume it with normalisation on"
                if stats.exists()
                else f"{resume[0]}: no normalisation statistics beside the checkpoint ({stats.name}): "
                "it was trained without normalisation; resume it with normalize_observation and "
                "normalize_reward off (--no-normalize)"
            )
    if normalized and stats is not None:
        vec = VecNormalize.load(str(stats), vec)
        vec.training = True
    elif normalized:
        vec = VecNormalize(
            vec,
            norm_obs=cfg.normalize_observation,
            norm_reward=cfg.normalize_reward,
            clip_obs=cfg.clip_normalized,
            clip_reward=cfg.clip_normalized,
            gamma=cfg.gamma,
        )

    class CurveLogger(BaseCallback):
        """Per rollout ("epoch"): mean and minimum episode return and conflicts, to curves.csv."""

        def __init__(self, path: Path):
            super().__init__()
            self.path = path
            self.buf: list[dict[str, float]] = []

        def _on_step(self) -> bool:
            for info in self.locals.get("infos", []):
                if "pora_episode" in info:
                    self.buf.append(info["pora_episode"])
            return True

        def _on_rollout_end(self) -> None:
            if not self.buf:
                return
            new = not self.path.exists()
            with self.path.open("a", newline="") as f:
                w = csv.writer(f)
                if new:
                    w.writerow(
                        [
                            "timesteps",
                            "episodes",
                            "mean_return",
                            "min_return",
                            "mean_conflicts",
                            "collisions",
                            "route_completion",
                            "mean_speed_mps",
                            "arrived",
                        ]
                    )
                rets = [e["return"] for e in self.buf]
                w.writerow(
                    [
                        self.num_timesteps,
                        len(self.buf),
                        float(np.mean(rets)),
                        float(np.min(rets)),
                        float(np.mean([e["conflicts"] for e in self.buf])),
                        int(sum(bool(e["collision"]) for e in self.buf)),
                        float(np.mean([e["route_completion"] for e in self.buf])),
                        float(np.mean([e["mean_speed_mps"] for e in self.buf])),
                        float(np.mean([bool(e["arrived"]) for e in self.buf])),
                    ]
                )
            self.buf = []

    if resume is not None:
        model = PPO.load(resume[0], env=vec, device="cpu")
        done = resume[1]
    else:
        model = PPO(
            "MlpPolicy",
            vec,
            n_steps=cfg.n_steps,
            batch_size=cfg.batch_size,
            n_epochs=cfg.n_epochs,
            learning_rate=cfg.learning_rate,
            gamma=cfg.gamma,
            gae_lambda=cfg.gae_lambda,
            clip_range=cfg.clip_range,
            ent_coef=cfg.ent_coef,
            policy_kwargs={"net_arch": list(cfg.net_arch), "log_std_init": cfg.log_std_init},
            seed=cfg.seed,
            device="cpu",
            verbose=0,
        )
        done = 0
    formats = ["csv"]
    try:
        import tensorboard  # noqa: F401

        formats.append("tensorboard")
    except ImportError:
        pass
    model.set_logger(configure(str(out / "logs"), formats))
    callbacks = CallbackList(
        [
            CheckpointCallback(
                max(cfg.checkpoint_every // cfg.n_envs, 1), str(ckpt_dir), name_prefix="ppo", save_vecnormalize=True
            ),
            CurveLogger(out / "curves.csv"),
        ]
    )
    remaining = max(cfg.timesteps - done, 0)
    if remaining:
        model.learn(remaining, callback=callbacks, reset_num_timesteps=resume is None, progress_bar=progress)
    final = out / "model.zip"
    model.save(final)
    if isinstance(vec, VecNormalize):
        vec.save(str(normalizer_path(final)))
    vec.close()
    return final


# ----------------------------------------------------------------------------- evaluation


@dataclass(frozen=True)
class EpisodeTask:
    controller: str  # a name
    policy: str  # a PPO .zip, "sumo" (SUMO's driver) or "cruise" (zero action: follow the route)
    scenario_dir: str
    level: str
    seed: int
    server_url: str
    observation: str = "latent"
    api_key: str | None = None
    warmup_s: float = 60.0
    max_episode_s: float | None = None  # None: 2 x SUMO's driver's expected time for the route
    # A stress family acted out in the episode's traffic ("none": the plain demand), with its
    # severity and frequency in [0, 1] (sim_client.stress; the draws come from the episode's seed).
    family: str = "none"
    severity: float = 0.8
    frequency: float = 0.1
    # AV penetration (sim_client.penetration): None drives the AV alone; a share in [0, 1] has the
    # same policy drive that share of the passenger cars too (decided when first within
    # penetration_radius_m of the AV; None: anywhere). Needs a PPO policy (or "cruise").
    penetration: float | None = None
    penetration_radius_m: float | None = None
    # The AV's route: an index into the scenario's sorted OD pairs (modulo their number; the study's
    # --routes cycled), or None: drawn from the seed, as before the field existed (task_key leaves
    # a None out, so episodes recorded before keep their keys).
    route: int | None = None


@dataclass(frozen=True)
class EpisodeRecord:
    controller: str
    scenario: str
    kind: str  # urban | highway (from scenario.json)
    level: str
    seed: int
    episode_return: float  # the metric-free evaluation reward: w_p progress - alpha T - delta C - collision - w_p left
    conflicts: int
    collision: bool
    steps: int
    arrived: bool
    # What a low conflict count alone cannot tell apart: a safe driver and a stopped one.
    route_completion: float  # share of the route driven, in [0, 1]
    mean_speed_mps: float  # m/s, distance driven / episode time
    route_m: float  # m, the episode's route from where the AV entered
    time_s: float  # s, the episode's length
    family: str = "none"  # the stress family of the episode's traffic
    severity: float = 0.0  # its severity (0 for the plain demand)
    penetration: float = -1.0  # share of the cars the policy drove besides the AV (-1: the AV alone)
    candidates: int = 0  # with penetration: passenger cars decided, and of them driven by the policy
    controlled: int = 0
    # Why it ended (sim_client.env.EPISODE_ENDS; "" in records written before it was kept).
    end: str = ""
    # The AV's actions within the episode, as applied (clipped to [-1, 1]): a policy whose actions
    # hardly move is driving open loop, whatever its scores; None for SUMO's driver, the cruise
    # policy and older records (None, not NaN: records compare equal when their episodes are).
    throttle_mean: float | None = None
    throttle_std: float | None = None
    offset_std: float | None = None
    route: str = ""  # the AV's route as "source>sink" edges ("" in records written before it was kept)


def run_episode(task: EpisodeTask) -> EpisodeRecord:
    """One evaluation episode, deterministic for its seed (the evaluation reward has no risk term,
    so every controller is judged on the same scale)."""
    scen = Path(task.scenario_dir)
    kind = json.loads((scen / "scenario.json").read_text()).get("kind", "urban")
    control: Literal["agent", "sumo"] = "sumo" if task.policy == "sumo" else "agent"
    obs_kind = cast(Observation, task.observation)  # PoraDrivingEnv refuses one not in OBSERVATIONS
    cfg = EnvConfig(
        scenario_dir=scen,
        level=task.level,
        server_url=task.server_url,
        api_key=task.api_key,
        metric=None,
        control=control,
        observation=obs_kind,
        warmup_s=task.warmup_s,
        max_episode_s=task.max_episode_s,
        stress=None if task.family == "none" else StressSpec((task.family,), task.severity, task.frequency),
        # Controlled cars far from the AV need their own neighbours: SUMO reports every vehicle.
        sumo_states="all" if task.penetration is not None else "around_av",
    )
    if task.penetration is not None and task.policy == "sumo":
        raise ValueError("AV penetration needs a policy to drive the cars: a PPO .zip or cruise")
    model = None
    normalize: Callable[[np.ndarray], np.ndarray] = _unchanged
    if task.policy not in ("sumo", "cruise"):
        from stable_baselines3 import PPO

        model = PPO.load(task.policy, device="cpu")
        normalize = load_normalizer(Path(task.policy))
        accel, decel = action_limits(Path(task.policy))
        cfg = replace(cfg, max_accel_mps2=accel, max_decel_mps2=decel)
    driving = PoraDrivingEnv(cfg)
    env: gym.Env = driving
    if task.penetration is not None:
        from sim_client.penetration import PenetrationSpec, PenetrationWrapper

        def fleet_policy(obs: np.ndarray) -> np.ndarray:
            """The AV's policy for every controlled car at once (cruise: the zero action)."""
            if model is None:
                return np.zeros((len(obs), 2), dtype=np.float32)
            return np.asarray(model.predict(normalize(obs), deterministic=True)[0])

        env = PenetrationWrapper(driving, fleet_policy, PenetrationSpec(task.penetration, task.penetration_radius_m))
    try:
        obs, start = env.reset(seed=task.seed, options=None if task.route is None else {"route": task.route})
        info: dict[str, Any] = {}
        actions: list[np.ndarray] = []
        while True:
            if model is not None:
                action, _ = model.predict(normalize(obs), deterministic=True)
                actions.append(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[:2], -1.0, 1.0))
            else:
                action = np.zeros(2, dtype=np.float32)
            obs, _r, term, trunc, info = env.step(action)
            if term or trunc:
                break
        acts = np.array(actions) if actions else None
        ep = info["pora_episode"]
        fleet = info.get("penetration", {})
        return EpisodeRecord(
            task.controller,
            scen.name,
            kind,
            task.level,
            task.seed,
            float(ep["return"]),
            int(ep["conflicts"]),
            bool(ep["collision"]),
            int(ep["steps"]),
            bool(info["arrived"]),
            float(ep["route_completion"]),
            float(ep["mean_speed_mps"]),
            float(ep["route_m"]),
            float(ep["time_s"]),
            task.family,
            task.severity if task.family != "none" else 0.0,
            -1.0 if task.penetration is None else float(task.penetration),
            int(fleet.get("candidates", 0)),
            int(fleet.get("controlled", 0)),
            str(ep["end"]),
            None if acts is None else float(acts[:, 0].mean()),
            None if acts is None else float(acts[:, 0].std()),
            None if acts is None else float(acts[:, 1].std()),
            str(start["route"]),
        )
    finally:
        env.close()


def check_episodes(model: Path, cfg: TrainConfig, episodes: int = 1, seed: int = 1000) -> list[EpisodeRecord]:
    """`episodes` seeded evaluation episodes of a trained controller per training scenario, at the
    training level: its route completion and mean speed beside its conflicts, so that a policy
    that learned to stop shows as one before anyone reads its conflict count."""
    tasks = [
        EpisodeTask(
            controller=cfg.metric,
            policy=str(model),
            scenario_dir=str(s),
            level=cfg.level,
            seed=seed + i,
            server_url=cfg.server_url,
            observation=cfg.observation,
            api_key=cfg.api_key,
            warmup_s=cfg.warmup_s,
            max_episode_s=cfg.max_episode_s,
        )
        for s in cfg.scenarios
        for i in range(episodes)
    ]
    return evaluate_episodes(tasks)


def evaluate_episodes(
    tasks: Sequence[EpisodeTask],
    executor: Literal["local", "ray"] = "local",
    workers: int = 1,
    address: str | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> list[EpisodeRecord]:
    """Run every task; results come back in task order whichever executor runs them."""
    out: list[EpisodeRecord | None] = [None] * len(tasks)
    if executor == "ray":
        from sim_client.ray_exec import run_tasks

        def report(i: int, rec: EpisodeRecord) -> None:
            out[i] = rec
            if progress:
                progress(sum(r is not None for r in out), len(tasks))

        run_tasks(run_episode, [(t,) for t in tasks], workers, address, report)
    elif workers <= 1:
        for i, t in enumerate(tasks):
            out[i] = run_episode(t)
            if progress:
                progress(i + 1, len(tasks))
    else:
        with ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as pool:
            futures = {pool.submit(run_episode, t): i for i, t in enumerate(tasks)}
            for n, fut in enumerate(futures, 1):
                out[futures[fut]] = fut.result()
                if progress:
                    progress(n, len(tasks))
    return [r for r in out if r is not None]
