"""RL loop: environment decision steps per second with the server in the loop, per metric, and
evaluation episodes per second with 1 and 2 workers, local processes and Ray, and steps per
second per core at 1 and 4 environments with per-env and batched server calls.

Starts its own `pora serve` on free loopback ports (the model given by --model) and a small
scenario catalogue in a temporary folder. A decision step is 0.5 s of simulated time (five
SUMO steps) plus the server calls its reward needs (/surrogates for the conflict's TTC-2, and
/pora for the PORA metric); the "state" observation is used unless --observation latent.
Per metric it also reports where a step's time goes (the client's CPU, the time spent waiting
for answers, the server's own compute from `timing_ms`), the same step with the latent
observation (one more call, /encode) and two environments in SB3 subprocesses, with either
observation (two environments' /encode calls share a batched encoder pass on the server).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import machine, print_table, process_cpu_s, start_server, tree_cpu_s, write_results

TARGET_STEPS_PER_S_PER_CORE = {"pora": 100.0, "ttc1": 200.0, "ttc2": 200.0, "density": 100.0}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", default="production", help="what the server loads (production, NAME/VERSION, kinematic)")
    p.add_argument("--observation", choices=["state", "latent"], default="state")
    p.add_argument("--steps", type=int, default=200, help="decision steps timed per metric (after 5 warm-up steps)")
    p.add_argument("--episodes", type=int, default=4, help="evaluation episodes per executor configuration")
    p.add_argument("--scenario", default="gen-highway-3lane")
    p.add_argument(
        "--vec-steps",
        type=int,
        default=240,
        help="decision steps timed per vector-env case (all environments together)",
    )
    p.add_argument(
        "--vec-metrics", default="pora,ttc2", help="metrics of the 1 and 4 environment cases, comma-separated"
    )
    p.add_argument(
        "--vec-observation", choices=["state", "latent"], default="latent", help="observation of the vector-env cases"
    )
    p.add_argument("--vec-rounds", type=int, default=2, help="rounds of the four vector-env cases (medians)")
    p.add_argument("--vec-only", action="store_true", help="only the 1 and 4 environment cases, per-env and batched")


class _Waits:
    """Wraps an environment's client: time spent waiting for answers, and the server's own compute."""

    def __init__(self, client: Any) -> None:
        self.wait_s = 0.0
        self.server_ms = 0.0
        self.predict_ms = 0.0
        start = client.start_json

        def start_json(path: str, body: bytes, model: Any) -> Any:
            call = start(path, body, model)
            collect = call.result

            def result() -> Any:
                t = time.perf_counter()
                resp = collect()
                self.wait_s += time.perf_counter() - t
                timing = getattr(resp, "timing_ms", {})  # /encode reports none
                self.server_ms += float(timing.get("total", 0.0))
                self.predict_ms += float(timing.get("predict", 0.0))
                return resp

            call.result = result
            return call

        client.start_json = start_json  # post_json goes through it too


def _env_steps(cfg: Any, steps: int, server_pid: int) -> dict[str, float]:
    """One environment, the zero action: steps/s over `steps` decision steps and per-step costs (ms).

    `cpu_ms_per_step` is the client's and the server's CPU together: a step cannot cost a core
    less, so 1000 / it bounds the steps per second per core on this machine whatever runs in
    parallel (`steps_per_s_per_core_bound`).
    """
    from sim_client.env import PoraDrivingEnv

    env = PoraDrivingEnv(cfg)
    try:
        env.reset(seed=0)
        for _ in range(5):
            env.step(np.zeros(2, np.float32))
        waits = _Waits(env.client)
        zero = np.zeros(2, np.float32)
        wall = cpu = server_cpu = 0.0
        resets = 0
        for _ in range(steps):
            t, c, sc = time.perf_counter(), time.process_time(), tree_cpu_s(server_pid)
            _, _, term, trunc, _ = env.step(zero)
            wall += time.perf_counter() - t
            cpu += time.process_time() - c
            server_cpu += tree_cpu_s(server_pid) - sc  # in clock ticks (10 ms): summed over the steps
            if term or trunc:
                # An episode's start (30 s of SUMO warm-up) is not a decision step: left out of the
                # timing (and of the waits), counted in "resets"; episodes/s below include it.
                w, srv, pred = waits.wait_s, waits.server_ms, waits.predict_ms
                env.reset(seed=1 + resets)
                waits.wait_s, waits.server_ms, waits.predict_ms = w, srv, pred
                resets += 1
    finally:
        env.close()
    return {
        "steps_per_s": steps / wall,
        "wall_ms": 1e3 * wall / steps,
        "client_cpu_ms": 1e3 * cpu / steps,  # this process: SUMO, the env, serialising, sockets
        "wait_ms": 1e3 * waits.wait_s / steps,  # blocked on the server after the SUMO substeps
        "server_ms": waits.server_ms / steps,  # the server's timing_ms totals (/surrogates, /pora)
        "server_predict_ms": waits.predict_ms / steps,  # of which the model's predict (PORA, density)
        "server_cpu_ms": 1e3 * server_cpu / steps,  # the server process's CPU: every call, transport included
        "cpu_ms_per_step": 1e3 * (cpu + server_cpu) / steps,
        "steps_per_s_per_core_bound": steps / (cpu + server_cpu),
        "resets": resets,
    }


def _vec_steps(cfg: Any, steps: int, n_envs: int = 2) -> float:
    """Decision steps/s of n_envs environments in SB3 subprocesses (all of them together); SB3
    resets an ended episode inside `step`, so an episode start in the window is timed here."""
    from stable_baselines3.common.vec_env import SubprocVecEnv

    from sim_client.rl import make_env

    vec = SubprocVecEnv([make_env([cfg], i) for i in range(n_envs)], start_method="spawn")
    try:
        vec.reset()
        zero = np.zeros((n_envs, 2), np.float32)
        for _ in range(5):
            vec.step(zero)
        t = time.perf_counter()
        for _ in range(steps):
            vec.step(zero)
        return n_envs * steps / (time.perf_counter() - t)
    finally:
        vec.close()


def _batch_counts(url: str) -> tuple[float, float]:
    """(jobs, jobs in batches of one) so far, from the server's batch-size histogram (every job:
    /surrogates ones are never batched, /pora and /encode ones are when they queue together)."""
    import re

    import httpx

    text = httpx.get(f"{url}/metrics", timeout=10).text
    jobs = float(re.search(r"pora_batch_size_sum (\S+)", text).group(1))  # type: ignore[union-attr]
    alone = float(re.search(r'pora_batch_size_bucket\{le="1.0"\} (\S+)', text).group(1))  # type: ignore[union-attr]
    return jobs, alone


def _vec_rate(cfg: Any, steps: int, n_envs: int, batched: bool, server_pid: int, url: str) -> dict[str, float]:
    """n_envs environments stepped together, the zero action, for `steps` vector steps (after 5):
    decision steps/s (wall) and per core (steps per CPU second of every process in the loop: the
    environments, this one (SB3's side, and the broker when batched) and the server).

    Per-env: SB3's DummyVecEnv for one environment (what `pora rl train` runs), SubprocVecEnv for
    several, each environment calling the server itself. Batched: BatchedVecEnv, the parent
    sending every environment's calls of a wave together. Episode starts inside the window
    (SB3 resets an ended episode inside `step`) are timed with it.
    """
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv

    from sim_client.batched_vec_env import BatchedVecEnv
    from sim_client.rl import make_env

    thunks = [make_env([cfg], i) for i in range(n_envs)]
    vec: VecEnv
    if batched:
        vec = BatchedVecEnv(thunks, url)
        pids = [p.pid for p in vec.processes]
    elif n_envs == 1:
        vec = DummyVecEnv(thunks)
        pids = []
    else:
        vec = SubprocVecEnv(thunks, start_method="spawn")
        pids = [p.pid for p in vec.processes]
    try:
        vec.seed(0)
        vec.reset()
        zero = np.zeros((n_envs, 2), np.float32)
        for _ in range(5):
            vec.step(zero)
        jobs0, alone0 = _batch_counts(url)
        cpu0 = time.process_time() + sum(process_cpu_s(p) for p in pids) + tree_cpu_s(server_pid)
        t = time.perf_counter()
        for _ in range(steps):
            vec.step(zero)
        wall = time.perf_counter() - t
        cpu = time.process_time() + sum(process_cpu_s(p) for p in pids) + tree_cpu_s(server_pid) - cpu0
        jobs1, alone1 = _batch_counts(url)
    finally:
        vec.close()
    total = n_envs * steps
    jobs = jobs1 - jobs0
    # Every decision step makes one /surrogates job, which the server never batches: the rest
    # (/pora, /encode) could share a model pass.
    model_jobs = jobs - total
    return {
        "steps_per_s": total / wall,
        "steps_per_s_per_core": total / cpu,  # per CPU second of every process in the loop
        "cpu_ms_per_step": 1e3 * cpu / total,
        "server_jobs_per_step": jobs / total,
        "share_of_model_jobs_batched": (jobs - (alone1 - alone0)) / model_jobs if model_jobs > 0 else 0.0,
    }


def _vec_table(
    scen: Path, url: str, server_pid: int, steps: int, metric: str, observation: str, rounds: int
) -> dict[str, Any]:
    """1 and 4 environments, per-env and batched calls, in one run: `rounds` rounds of the four
    cases one after another, so that the machine's drifting load falls on all alike; the median
    of each figure over the rounds, and every round's."""
    cfg = _bench_config(scen, url, metric, observation)
    runs: dict[str, list[dict[str, float]]] = {}
    for _ in range(rounds):
        for n in (1, 4):
            for batched in (False, True):
                key = f"{n}_envs_{'batched' if batched else 'per_env'}"
                r = _vec_rate(cfg, max(steps // n, 10), n, batched, server_pid, url)
                r["load_avg_1"] = os.getloadavg()[0]
                runs.setdefault(key, []).append(r)
    out: dict[str, Any] = {}
    for key, rs in runs.items():
        out[key] = {k: float(np.median([r[k] for r in rs])) for k in rs[0]}
        out[key]["rounds"] = rs
    return out


def _bench_config(scen: Path, url: str, metric: str, observation: str) -> Any:
    """The environment every rl bench row steps: 30 s of warm-up, no time limit (steps are counted)."""
    from sim_client.env import EnvConfig

    return EnvConfig(
        scenario_dir=scen,
        server_url=url,
        metric=metric,  # type: ignore[arg-type]
        observation=observation,  # type: ignore[arg-type]
        warmup_s=30.0,
        max_episode_s=1e9,
    )


def main(args: argparse.Namespace) -> int:
    from sim_client.env import METRICS, EnvConfig
    from sim_client.rl import EpisodeTask, evaluate_episodes
    from sim_client.scenarios import build_catalogue

    proc, http_port, _ = start_server(args.model)
    url = f"http://127.0.0.1:{http_port}"
    rows: list[dict[str, Any]] = []
    results: dict[str, Any] = {"decision_steps": {}, "episodes": {}, "vec_envs": {}}
    started = machine()
    try:
        with tempfile.TemporaryDirectory() as tmp:
            scen = build_catalogue(Path(tmp), seed=7, only=[args.scenario], duration_s=600.0)[0].path
            for metric in () if args.vec_only else METRICS:

                def cfg(observation: str, metric: str = metric) -> EnvConfig:
                    return _bench_config(scen, url, metric, observation)

                one = _env_steps(cfg(args.observation), args.steps, proc.pid)
                other = "latent" if args.observation == "state" else "state"
                two = _env_steps(cfg(other), args.steps, proc.pid)
                one[f"{other}_steps_per_s"] = two["steps_per_s"]
                one[f"{other}_cpu_ms_per_step"] = two["cpu_ms_per_step"]
                one[f"{other}_steps_per_s_per_core_bound"] = two["steps_per_s_per_core_bound"]
                one["subproc_2_envs_steps_per_s"] = _vec_steps(cfg(args.observation), args.steps // 2)
                one[f"subproc_2_envs_{other}_steps_per_s"] = _vec_steps(cfg(other), args.steps // 2)
                results["decision_steps"][metric] = one
                rate = one["steps_per_s"]
                target = TARGET_STEPS_PER_S_PER_CORE[metric]
                rows.append(
                    {"case": f"env steps/s, metric {metric}", "value": rate, "target": target, "meets": rate >= target}
                )
                for key, label in (
                    ("client_cpu_ms", "client CPU ms/step"),
                    ("wait_ms", "waiting for the server ms/step"),
                    ("server_ms", "server compute ms/step"),
                    ("server_predict_ms", "  of which the model predict"),
                    ("server_cpu_ms", "server CPU ms/step (every call, transport included)"),
                    ("steps_per_s_per_core_bound", "bound per core: 1000 / (client + server CPU ms/step)"),
                    (f"{other}_steps_per_s", f"env steps/s, {other} observation"),
                    (f"{other}_steps_per_s_per_core_bound", f"  bound per core, {other} observation"),
                    ("subproc_2_envs_steps_per_s", "env steps/s, 2 envs in subprocesses"),
                    (f"subproc_2_envs_{other}_steps_per_s", f"env steps/s, 2 envs, {other} observation"),
                ):
                    rows.append({"case": f"  {metric}: {label}", "value": one[key]})
            tasks = [
                EpisodeTask(
                    controller="cruise",
                    policy="cruise",
                    scenario_dir=str(scen),
                    level="free",
                    seed=500 + i,
                    server_url=url,
                    observation=args.observation,
                    warmup_s=30.0,
                    max_episode_s=10.0,
                )
                for i in range(args.episodes)
            ]
            for metric in [m for m in args.vec_metrics.split(",") if m]:
                table = _vec_table(scen, url, proc.pid, args.vec_steps, metric, args.vec_observation, args.vec_rounds)
                results["vec_envs"][metric] = table
                for key, r in table.items():
                    rows.append(
                        {
                            "case": f"{metric}, {args.vec_observation}, {key.replace('_', ' ')}: steps/s per core",
                            "value": r["steps_per_s_per_core"],
                        }
                    )
                    rows.append({"case": "    steps/s (wall)", "value": r["steps_per_s"]})
                    rows.append(
                        {"case": "    share of /pora, /encode jobs batched", "value": r["share_of_model_jobs_batched"]}
                    )
                    rows.append({"case": "    load (1 min)", "value": r["load_avg_1"]})
                for n in (1, 4):
                    rows.append(
                        {
                            "case": f"{metric}: batched / per-env per core, {n} env(s)",
                            "value": table[f"{n}_envs_batched"]["steps_per_s_per_core"]
                            / table[f"{n}_envs_per_env"]["steps_per_s_per_core"],
                        }
                    )
            for executor, workers in () if args.vec_only else (("local", 1), ("local", 2), ("ray", 1), ("ray", 2)):
                t = time.perf_counter()
                evaluate_episodes(tasks, executor, workers)  # type: ignore[arg-type]
                rate = len(tasks) / (time.perf_counter() - t)
                results["episodes"][f"{executor}-{workers}"] = {"episodes_per_s": rate}
                rows.append({"case": f"eval episodes/s, {executor}, {workers} worker(s)", "value": rate})
    finally:
        proc.kill()
    if not args.vec_only:
        ratio = results["episodes"]["local-2"]["episodes_per_s"] / results["episodes"]["local-1"]["episodes_per_s"]
        rows.append({"case": "eval speed-up, 2 vs 1 local workers", "value": ratio})
    payload = {
        "benchmark": "rl",
        "machine": started,
        "load_avg_1_5_15_at_end": list(os.getloadavg()),
        "model": args.model,
        "observation": args.observation,
        "results": results,
        "targets_steps_per_s_per_core": TARGET_STEPS_PER_S_PER_CORE,
        "notes": "Decision steps: the zero action after 30 s warm-up, one environment and the server on a "
        "shared 2-core machine (load in machine and at the end); client_cpu_ms is the environment process's CPU, "
        "wait_ms the time it blocked on answers after its SUMO substeps, server_ms the server's timing_ms totals, "
        "server_cpu_ms the server process's CPU (from /proc, 10 ms ticks summed over the steps); "
        "steps_per_s_per_core_bound = 1000 / (client_cpu_ms + server_cpu_ms), the most one core could do. "
        "Episodes: 10 s of the cruise policy; Ray timings include starting a local cluster. "
        "vec_envs: 1 and 4 environments stepped together (zero action), per-env calls (DummyVecEnv / SubprocVecEnv) "
        "against BatchedVecEnv (the parent sends every environment's calls of a wave together); steps_per_s_per_core "
        "= decision steps per CPU second of every process in the loop (environments, parent, server); "
        "share_of_model_jobs_batched: the /pora and /encode jobs that shared a model batch (/surrogates never do); "
        "medians over vec_rounds rounds, every round kept.",
    }
    path = write_results("rl_vec" if args.vec_only else "rl", payload)
    print_table(rows, ["case", "value", "target", "meets"])
    print(f"machine: {payload['machine']['cpu']}, {payload['machine']['cores']} cores; results: {path}")
    return 0
