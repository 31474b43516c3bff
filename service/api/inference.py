"""The inference core both transports share: a bounded queue, micro-batching, dedicated threads.

Every CPU-bound step (prediction, PORA, surrogates, serialising the response) runs on the
core's own worker threads, never on the event loop. Requests that need a prediction with
the same (predictor, K, dt, grid) are batched into one `Engine.predict` call, and requests for
the encoder's latent with the same predictor into one `Engine.encode` call: a worker
takes the oldest job, then every queued job with the same key, up to `max_batch`; it waits
up to `max_wait_ms` for more only when the queue already shows concurrency (a batch of at
least two), so a lone request is never delayed. A full queue refuses at once (`QueueFull`,
429 / RESOURCE_EXHAUSTED) so latency stays bounded under overload; a job whose deadline
passed while it waited is dropped without being computed (`DeadlineExceeded`, 504).
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import logging
import os
import threading
import time
from collections.abc import Callable, Hashable
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

import numpy as np
import torch

from service.contract.schemas import GridParams, Scene
from service.engine import Engine
from service.occupancy.prediction import Prediction

__all__ = [
    "Batched",
    "CoreStats",
    "DeadlineExceeded",
    "InferenceCore",
    "PredictSpec",
    "QueueFull",
    "ShuttingDown",
]

log = logging.getLogger("pora.inference")
T = TypeVar("T")


class QueueFull(RuntimeError):
    """The bounded queue is full: refuse now rather than let latency grow (429 / RESOURCE_EXHAUSTED)."""


class DeadlineExceeded(TimeoutError):
    """The request's deadline passed before its answer was ready (504 / DEADLINE_EXCEEDED)."""


class ShuttingDown(RuntimeError):
    """The core stopped accepting work (503 / UNAVAILABLE)."""


@dataclass(frozen=True)
class PredictSpec:
    """What a job needs from the model; jobs with equal `key` share one batched model call.

    `encode`: the encoder's latent of the scene (`Engine.encode`) instead of its heatmaps.
    """

    scene: Scene
    predictor: str
    steps: int | None = None
    dt_s: float | None = None
    grid: GridParams | None = None
    encode: bool = False

    @property
    def key(self) -> Hashable:
        grid = None if self.grid is None else self.grid.model_dump_json()
        return (self.predictor, self.steps, self.dt_s, grid, self.encode)


@dataclass(frozen=True)
class Batched:
    """A job's share of a batched model call: its heatmaps (or latent), the batch's model time and size."""

    prediction: Prediction | None
    predict_ms: float = 0.0
    batch_size: int = 0
    latent: np.ndarray | None = None  # [d] for an encode job


@dataclass
class _Job(Generic[T]):
    fn: Callable[[Batched], T]
    spec: PredictSpec | None
    deadline: float  # time.monotonic()
    future: concurrent.futures.Future[T] = field(default_factory=concurrent.futures.Future)


@dataclass
class CoreStats:
    """Hooks for metrics; the core calls them from worker threads (prometheus objects are thread-safe)."""

    on_queue_depth: Callable[[int], None] = lambda n: None
    on_batch: Callable[[int], None] = lambda n: None
    on_reject: Callable[[str], None] = lambda reason: None


class InferenceCore:
    def __init__(
        self,
        engine: Engine,
        *,
        max_batch: int = 8,
        max_wait_ms: float = 2.0,
        queue_size: int = 64,
        workers: int = 1,
        torch_threads: int | None = None,
        default_timeout_s: float = 30.0,
        stats: CoreStats | None = None,
    ):
        if max_batch < 1 or queue_size < 1 or workers < 1:
            raise ValueError("max_batch, queue_size and workers must be at least 1")
        self.engine = engine
        self.max_batch = max_batch
        self.max_wait_s = max(max_wait_ms, 0.0) / 1e3
        self.queue_size = queue_size
        self.default_timeout_s = default_timeout_s
        self.stats = stats or CoreStats()
        self._torch_threads = torch_threads
        self._pending: collections.deque[_Job[Any]] = collections.deque()
        self._cond = threading.Condition()
        self._accepting = False
        self._stopping = False
        self._threads = [
            threading.Thread(target=self._worker, args=(i,), name=f"pora-infer-{i}", daemon=True)
            for i in range(workers)
        ]
        self._busy = 0
        # When each worker's batch started (time.monotonic()), None while it waits: how far the work in hand
        # has got, for the wait bound (service/api/wait_bound.py). Written by its worker, read by the loop.
        self._started: list[float | None] = [None] * workers

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        # Always explicit: the CPUs this process may run on (a container's cpuset), not the host's count.
        torch.set_num_threads(self._torch_threads or len(os.sched_getaffinity(0)))
        with self._cond:
            self._accepting = True
        for t in self._threads:
            t.start()
        log.info(
            "inference core: %d worker(s), torch threads %d, max batch %d, max wait %.1f ms, queue %d",
            len(self._threads),
            torch.get_num_threads(),
            self.max_batch,
            self.max_wait_s * 1e3,
            self.queue_size,
        )

    def stop_accepting(self) -> None:
        with self._cond:
            self._accepting = False

    def stop(self, timeout_s: float = 30.0) -> None:
        """Stop accepting, finish every queued job, then end the workers."""
        with self._cond:
            self._accepting = False
            self._stopping = True
            self._cond.notify_all()
        for t in self._threads:
            if t.is_alive():
                t.join(timeout_s)

    @property
    def depth(self) -> int:
        return len(self._pending)

    def running_elapsed_s(self, cap_s: float) -> float:
        """How long the batches running now have run, summed over the workers, each counted up to `cap_s`."""
        now = time.monotonic()
        return sum(min(now - t, cap_s) for t in self._started if t is not None)

    # ------------------------------------------------------------------ submitting

    def submit(self, fn: Callable[[Batched], T], spec: PredictSpec | None, timeout_s: float | None) -> _Job[T]:
        """Queue a job or refuse at once; `fn` runs on a worker with the job's share of a batch."""
        timeout = self.default_timeout_s if timeout_s is None else timeout_s
        job: _Job[T] = _Job(fn, spec, time.monotonic() + timeout)
        with self._cond:
            if not self._accepting:
                self.stats.on_reject("shutting_down")
                raise ShuttingDown("the server is shutting down")
            if len(self._pending) >= self.queue_size:
                self.stats.on_reject("queue_full")
                raise QueueFull(f"the inference queue is full ({self.queue_size} waiting); retry later")
            self._pending.append(job)
            self.stats.on_queue_depth(len(self._pending))
            self._cond.notify()
        return job

    async def run(
        self, fn: Callable[[Batched], T], spec: PredictSpec | None = None, timeout_s: float | None = None
    ) -> T:
        """Submit and await the answer, honouring the deadline (DeadlineExceeded when it passes)."""
        job = self.submit(fn, spec, timeout_s)
        remaining = max(job.deadline - time.monotonic(), 0.0)
        try:
            return await asyncio.wait_for(asyncio.wrap_future(job.future), timeout=remaining)
        except TimeoutError:
            job.future.cancel()  # a queued job is then skipped; a running one finishes and is discarded
            self.stats.on_reject("deadline")
            raise DeadlineExceeded(f"no answer within the deadline of {remaining:.3f} s") from None

    # ------------------------------------------------------------------ workers

    def _take_batch(self) -> list[_Job[Any]] | None:
        with self._cond:
            while not self._pending:
                if self._stopping:
                    return None
                self._cond.wait()
            first = self._pending.popleft()
            batch = [first]
            if first.spec is not None and self.max_batch > 1:
                key = first.spec.key
                self._gather(batch, key)
                wait_until = time.monotonic() + self.max_wait_s
                # Wait for stragglers only when the queue already shows concurrency.
                while len(batch) >= 2 and len(batch) < self.max_batch and not self._stopping:
                    left = wait_until - time.monotonic()
                    if left <= 0:
                        break
                    self._cond.wait(left)
                    self._gather(batch, key)
            self._busy += 1
            self.stats.on_queue_depth(len(self._pending))
            return batch

    def _gather(self, batch: list[_Job[Any]], key: Hashable) -> None:
        """Move queued jobs with `key` into `batch` (caller holds the lock), oldest first."""
        if len(batch) >= self.max_batch:
            return
        keep: collections.deque[_Job[Any]] = collections.deque()
        while self._pending:
            job = self._pending.popleft()
            if len(batch) < self.max_batch and job.spec is not None and job.spec.key == key:
                batch.append(job)
            else:
                keep.append(job)
        self._pending = keep

    def _worker(self, index: int) -> None:
        while True:
            batch = self._take_batch()
            if batch is None:
                return
            self._started[index] = time.monotonic()
            try:
                self._run_batch(batch)
            except BaseException:  # a bug here must not kill the worker and hang every caller
                log.exception("inference batch failed")
                for job in batch:
                    if not job.future.done():
                        job.future.set_exception(RuntimeError("internal error in the inference core"))
            finally:
                # Let go of the jobs now: held until the next batch, the last reference to a request made
                # the worker free its ~10,000 objects at the start of the next one.
                del batch
                self._started[index] = None
                with self._cond:
                    self._busy -= 1

    def _run_batch(self, batch: list[_Job[Any]]) -> None:
        now = time.monotonic()
        live: list[_Job[Any]] = []
        for job in batch:
            if not job.future.set_running_or_notify_cancel():
                continue  # the caller gave up (deadline or disconnect)
            if job.deadline <= now:
                job.future.set_exception(DeadlineExceeded("the deadline passed while the request was queued"))
                continue
            live.append(job)
        if not live:
            return
        self.stats.on_batch(len(live))
        shares = self._predict(live)
        for job, share in zip(live, shares, strict=True):
            if isinstance(share, BaseException):
                job.future.set_exception(share)
                continue
            try:
                job.future.set_result(job.fn(share))
            except Exception as exc:
                job.future.set_exception(exc)

    def _predict(self, jobs: list[_Job[Any]]) -> list[Batched | BaseException]:
        spec = jobs[0].spec
        if spec is None:
            return [Batched(None)]
        scenes = [j.spec.scene for j in jobs if j.spec is not None]
        t0 = time.perf_counter()
        try:
            if spec.encode:
                latents = self.engine.encode(scenes, spec.predictor)
            else:
                preds = self.engine.predict(scenes, spec.predictor, spec.steps, spec.dt_s, spec.grid)
        except Exception as exc:
            if len(jobs) == 1:
                return [exc]
            # One bad scene must not fail its batch-mates: fall back to one call each.
            return [r for j in jobs for r in self._predict([j])]
        ms = (time.perf_counter() - t0) * 1e3
        if spec.encode:
            return [Batched(None, ms, len(jobs), latent=row) for row in latents]
        return [Batched(p, ms, len(jobs)) for p in preds]
