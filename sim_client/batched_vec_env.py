"""A stable-baselines3 vector env whose environments' server calls go out together, from the parent.

Each environment runs in its own subprocess (libsumo runs one simulation per process), as in
SB3's SubprocVecEnv, but holds no connection to the server: its client (`BrokerClient`) hands
every call to the parent through the pipe. The parent steps all the environments at once and
sends their calls to the server in waves, one call group from every environment per wave, all
of a wave's requests out before the first answer is read:

- wave 1 of a decision step: every environment's reward calls (`/surrogates`, and `/pora` for
  the PORA metric) on its scene before the step's motion; the environments step SUMO while the
  server computes (`PoraDrivingEnv.step` flushes them before its SUMO substeps);
- wave 2: every environment's `/encode` of its new scene (the latent observation), and the
  `/encode` of an episode start where an environment reset.

The server's inference core puts queued requests that need the same model pass (`/encode`
with the same predictor; `/pora` with the same predictor, K, dt and grid) into one batched
encoder or predictor call (`service/api/inference.py`: a worker takes the oldest job and every
queued job with the same key, and waits up to `max_wait_ms` for more once it holds two), so
n environments' scenes arriving together cost one model pass instead of n passes, one after
another, whenever they happened to arrive. The contract has no request carrying several
scenes (SPEC section 8: `/encode` and `/pora` take one scene), so a wave is n requests on n
keep-alive connections, not one body.

The environments, their seeds and the actions are those SubprocVecEnv would have; what the
server answers differs only by the float32 rounding of a batched model pass (tested:
`tests/rl/test_rl_batched.py`).
"""

from __future__ import annotations

import multiprocessing as mp
import traceback
from collections import deque
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection
from typing import Any, Generic, TypeVar

import gymnasium as gym
import numpy as np
from pydantic import BaseModel
from stable_baselines3.common.vec_env.base_vec_env import (
    CloudpickleWrapper,
    VecEnv,
    VecEnvIndices,
    VecEnvObs,
    VecEnvStepReturn,
)

from service.contract.schemas import EncodeRequest, EncodeResponse
from sim_client.clients import RIDE_OUT_A_RESTART, PoraClient, PoraError, ScoringClient

__all__ = ["BatchedVecEnv", "BrokerClient", "MakeEnv"]

M = TypeVar("M", bound=BaseModel)
# Builds an environment whose server calls go through the client it is given.
MakeEnv = Callable[[ScoringClient], gym.Env]
# An answer as it crosses the pipe: ("ok", body) or ("err", status, message, body).
Answer = tuple[Any, ...]


class _BrokerCall(Generic[M]):
    def __init__(self, client: BrokerClient, model: type[M]):
        self._client, self._model = client, model
        self.answer: Answer | None = None

    def result(self) -> M:
        if self.answer is None:
            self._client._await(self)
        assert self.answer is not None
        if self.answer[0] == "err":
            raise PoraError(self.answer[1], self.answer[2], self.answer[3])
        return self._model.model_validate_json(self.answer[1])


class BrokerClient:
    """A client that holds its calls until `flush` (or until one of them is awaited), then hands
    them to the parent as one group and reads the group's answers back in order."""

    def __init__(self, remote: Connection):
        self._remote = remote
        self._held: list[tuple[_BrokerCall[Any], str, bytes]] = []
        self._sent: deque[list[_BrokerCall[Any]]] = deque()  # groups out, answers not read yet

    def start_json(self, path: str, body: bytes, model: type[M]) -> _BrokerCall[M]:
        call = _BrokerCall(self, model)
        self._held.append((call, path, body))
        return call

    def post_json(self, path: str, body: bytes, model: type[M]) -> M:
        return self.start_json(path, body, model).result()

    def flush(self) -> None:
        if self._held:
            self._remote.send(("calls", [(path, body) for _, path, body in self._held]))
            self._sent.append([call for call, _, _ in self._held])
            self._held = []

    def _await(self, call: _BrokerCall[Any]) -> None:
        if any(c is call for c, _, _ in self._held):
            self.flush()
        while call.answer is None:
            group = self._sent.popleft()
            kind, answers = self._remote.recv()
            assert kind == "answers", kind
            for c, a in zip(group, answers, strict=True):
                c.answer = a

    def encode(self, req: EncodeRequest) -> EncodeResponse:
        return self.post_json("/encode", req.model_dump_json().encode(), EncodeResponse)

    def close(self) -> None:
        """Nothing to close: the parent holds the connections."""


def _worker(remote: Connection, parent_remote: Connection, make: CloudpickleWrapper) -> None:
    """One environment: SubprocVecEnv's commands and auto-reset, every reply preceded by the
    waves of calls the command made (each answered before the environment goes on)."""
    from stable_baselines3.common.env_util import is_wrapped

    parent_remote.close()
    client = BrokerClient(remote)
    try:
        env: gym.Env = make.var(client)
        remote.send(("done", (env.observation_space, env.action_space)))
    except Exception:
        remote.send(("fail", traceback.format_exc()))
        return
    while True:
        try:
            cmd, data = remote.recv()
        except (EOFError, KeyboardInterrupt):
            break
        try:
            if cmd == "step":
                obs, reward, terminated, truncated, info = env.step(data)
                done = terminated or truncated
                info["TimeLimit.truncated"] = truncated and not terminated
                reset_info: dict[str, Any] = {}
                if done:
                    info["terminal_observation"] = obs
                    obs, reset_info = env.reset()
                out: Any = (obs, reward, done, info, reset_info)
            elif cmd == "reset":
                seed, options = data
                out = env.reset(seed=seed, **({"options": options} if options else {}))
            elif cmd == "env_method":
                out = env.get_wrapper_attr(data[0])(*data[1], **data[2])
            elif cmd == "get_attr":
                out = env.get_wrapper_attr(data)
            elif cmd == "set_attr":
                setattr(env, data[0], data[1])
                out = None
            elif cmd == "is_wrapped":
                out = is_wrapped(env, data)
            elif cmd == "close":
                env.close()
                remote.send(("done", None))
                remote.close()
                break
            else:
                raise ValueError(f"{cmd!r} is not a command of the batched vector env's worker")
            remote.send(("done", out))
        except Exception:
            remote.send(("fail", traceback.format_exc()))


class BatchedVecEnv(VecEnv):
    """n environments in subprocesses whose server calls the parent sends together (see the module)."""

    def __init__(
        self,
        env_fns: Sequence[MakeEnv],
        server_url: str | Sequence[str],
        api_key: str | None = None,
        timeout_s: float = 10.0,
        start_method: str = "spawn",
    ):
        # The parent's client makes the calls for every environment; its retries are the ones each
        # environment's own client would have made (PoraDrivingEnv's defaults).
        self.client = PoraClient(server_url, api_key=api_key, timeout_s=timeout_s, retry=RIDE_OUT_A_RESTART)
        ctx = mp.get_context(start_method)
        self.remotes: list[Connection] = []
        self.processes: list[Any] = []
        for fn in env_fns:
            parent, child = ctx.Pipe()
            proc = ctx.Process(  # type: ignore[attr-defined]
                target=_worker, args=(child, parent, CloudpickleWrapper(fn)), daemon=True
            )
            proc.start()
            child.close()
            self.remotes.append(parent)
            self.processes.append(proc)
        self.closed = False
        self.waiting = False
        self.waves = 0  # waves sent (a step's reward calls are one, its encodes another)
        self.calls = 0  # calls sent over every wave
        spaces = self._serve(range(len(env_fns)))
        super().__init__(len(env_fns), spaces[0][0], spaces[0][1])

    # ------------------------------------------------------------------ the broker

    def _serve(self, indices: Sequence[int]) -> list[Any]:
        """Until each of `indices` replies to its command: every wave of calls they make, sent
        together; their replies in the order of `indices`."""
        replies: dict[int, Any] = {}
        active = list(indices)
        while active:
            wave: list[tuple[int, list[tuple[str, bytes]]]] = []
            for i in active:
                msg = self.remotes[i].recv()
                if msg[0] == "calls":
                    wave.append((i, msg[1]))
                elif msg[0] == "done":
                    replies[i] = msg[1]
                else:
                    raise RuntimeError(f"environment {i} failed:\n{msg[1]}")
            if wave:
                self._dispatch(wave)
            active = [i for i, _ in wave]
        return [replies[i] for i in indices]

    def _dispatch(self, wave: list[tuple[int, list[tuple[str, bytes]]]]) -> None:
        """Send every call of the wave, then read the answers: the same endpoint's calls back to
        back, so that the server's queue holds them together when its worker takes the first."""
        flat = [(path, body, i, k) for i, calls in wave for k, (path, body) in enumerate(calls)]
        flat.sort(key=lambda c: c[0])  # stable: environment order within an endpoint
        pending = [(i, k, self.client.start_json(path, body, EncodeResponse)) for path, body, i, k in flat]
        answers: dict[int, list[Answer | None]] = {i: [None] * len(calls) for i, calls in wave}
        for i, k, call in pending:
            try:
                answers[i][k] = ("ok", call.content())
            except PoraError as exc:
                answers[i][k] = ("err", exc.status, exc.message, exc.body)
        for i, _ in wave:
            self.remotes[i].send(("answers", answers[i]))
        self.waves += 1
        self.calls += len(flat)

    def _command(self, indices: Sequence[int], cmd: str, data: Sequence[Any] | None = None) -> list[Any]:
        for n, i in enumerate(indices):
            self.remotes[i].send((cmd, None if data is None else data[n]))
        return self._serve(indices)

    # ------------------------------------------------------------------ VecEnv

    def reset(self) -> VecEnvObs:
        everyone = range(self.num_envs)
        results = self._command(everyone, "reset", [(self._seeds[i], self._options[i]) for i in everyone])
        obs, infos = zip(*results, strict=True)
        self.reset_infos = list(infos)
        self._reset_seeds()
        self._reset_options()
        return np.stack(obs)

    def step_async(self, actions: np.ndarray) -> None:
        for remote, action in zip(self.remotes, actions, strict=True):
            remote.send(("step", action))
        self.waiting = True

    def step_wait(self) -> VecEnvStepReturn:
        results = self._serve(range(self.num_envs))
        self.waiting = False
        obs, rewards, dones, infos, reset_infos = zip(*results, strict=True)
        self.reset_infos = list(reset_infos)
        return np.stack(obs), np.asarray(rewards, dtype=np.float32), np.asarray(dones), list(infos)

    def close(self) -> None:
        if self.closed:
            return
        if self.waiting:
            self._serve(range(self.num_envs))
        self._command(range(self.num_envs), "close", [None] * self.num_envs)
        for proc in self.processes:
            proc.join()
        for remote in self.remotes:
            remote.close()
        self.client.close()
        self.closed = True

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        idx = list(self._get_indices(indices))
        return self._command(idx, "get_attr", [attr_name] * len(idx))

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        idx = list(self._get_indices(indices))
        self._command(idx, "set_attr", [(attr_name, value)] * len(idx))

    def env_method(
        self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any
    ) -> list[Any]:
        idx = list(self._get_indices(indices))
        return self._command(idx, "env_method", [(method_name, method_args, method_kwargs)] * len(idx))

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        idx = list(self._get_indices(indices))
        return self._command(idx, "is_wrapped", [wrapper_class] * len(idx))
