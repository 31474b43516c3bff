"""What one running server holds, and the transport-neutral way a request becomes an answer.

Both transports call `Runtime.execute(request, render, timeout_s)`: limits are checked, the
request is planned into an optional batched prediction plus the `Engine` use case that
finishes it, and the whole of it (with `render`, which turns the pydantic response into
JSON bytes, a PNG, or a proto message) runs on the inference core's threads.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import logging
import time
from collections.abc import Callable, Iterator
from typing import Any, NoReturn, TypeVar

from pydantic import BaseModel

from service.api.auth import ApiKeys, load_keys
from service.api.collector import CollectorGate, collector_paused
from service.api.inference import Batched, InferenceCore, PredictSpec, QueueFull
from service.api.metrics import ServerMetrics
from service.api.model_loader import LoadedModel
from service.api.settings import ServerSettings
from service.api.wait_bound import WaitBound
from service.contract.limits import check_limits
from service.contract.schemas import (
    EncodeRequest,
    EncodeResponse,
    HeatmapsRequest,
    PoraRequest,
    PoraResponse,
    Scene,
    SurrogatesRequest,
    SurrogatesResponse,
)
from service.occupancy.polylines import admit_map

__all__ = ["INLINE_ALONE_BYTES", "INLINE_PARSE_BYTES", "Request", "Runtime", "warmup_request"]

log = logging.getLogger("pora.server")
T = TypeVar("T")
Request = PoraRequest | SurrogatesRequest | HeatmapsRequest | EncodeRequest
# Bodies up to this size convert on the loop (a thread hop costs more); larger ones on the parsing thread,
# unless the request is the only one in flight and its body is a planner request's size: then nothing
# else waits on the loop meanwhile, and the loop is held for milliseconds (a 16 MiB heatmap upload would
# hold it for a few hundred, so health checks would wait: those still go to the thread).
INLINE_PARSE_BYTES = 64 * 1024
INLINE_ALONE_BYTES = 1024 * 1024


def _with_batch_timing(resp: PoraResponse | SurrogatesResponse, share: Batched) -> None:
    """The engine timed a prediction it was handed (about 0); report the batched model call instead."""
    if share.prediction is None or "predict" not in resp.timing_ms:
        return
    resp.timing_ms["total"] += share.predict_ms - resp.timing_ms["predict"]
    resp.timing_ms["predict"] = share.predict_ms
    resp.timing_ms["batch_size"] = float(share.batch_size)


class Runtime:
    def __init__(self, settings: ServerSettings, loaded: LoadedModel):
        self.settings = settings
        self.loaded = loaded
        self.engine = loaded.engine
        self.metrics = ServerMetrics()
        self.core = InferenceCore(
            self.engine,
            max_batch=settings.max_batch,
            max_wait_ms=settings.max_wait_ms,
            # The admission bound (below) is the real one; the core's, equal to it, is a backstop.
            queue_size=settings.queue_size + settings.workers * settings.max_batch,
            workers=settings.workers,
            torch_threads=settings.threads,
            default_timeout_s=settings.request_timeout_s,
            stats=self.metrics.core_stats(),
        )
        # One thread converts large bodies for both transports, in arrival order. Converting holds the GIL
        # throughout (pydantic-core, protobuf), so more threads would not convert faster: under load six of
        # asyncio's default pool did it at once and each took the GIL from the inference worker between
        # its torch calls (c=32: 23 requests/s against 33 with one thread, measured here).
        self.parser = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="pora-parse")
        # Both transports hold it around each request with a body (service/api/collector.py).
        self.gate = CollectorGate()
        self.keys = ApiKeys(load_keys(settings.api_keys, settings.api_key_file))
        self.limits = settings.limits()
        self.ready = False
        # Queued plus what the workers can hold at once.
        self.max_in_flight = settings.queue_size + settings.workers * settings.max_batch
        self.in_flight = 0
        self.wait = WaitBound(settings.workers, settings.max_queue_wait_ms, settings.queue_wait_factor)
        self.http_port: int | None = None
        self.grpc_port: int | None = None
        info = self.engine.model_info()
        self.metrics.set_model(info.name, info.version, loaded.source, loaded.requested)

    def _elapsed_s(self) -> float:
        """How far the requests being computed have got, each credited up to half a service time (WaitBound.check)."""
        return self.core.running_elapsed_s(0.5 * (self.wait.service_s or 0.0))

    def at_capacity(self) -> bool:
        if self.in_flight >= self.max_in_flight:
            return True
        try:
            self.wait.check(self.in_flight, self._elapsed_s())
        except QueueFull:
            return True
        return False

    def refuse(self) -> NoReturn:
        self.metrics.rejected.labels("queue_full").inc()
        # Over the wait bound: refused with its expected wait (Retry-After).
        self.wait.check(self.in_flight, self._elapsed_s())
        raise QueueFull(
            f"the server is at capacity ({self.in_flight} requests in flight, at most {self.max_in_flight}); "
            "retry later"
        )

    @contextlib.contextmanager
    def admission(self) -> Iterator[None]:
        """Count a request from before its body is parsed until it is answered; refuse when too many are.

        The core's queue bound alone would let an overloaded server spend its CPU parsing bodies
        it then refuses; admitting first makes a refusal cost nothing. Only the event loop calls
        this (both transports run on it), so a plain counter needs no lock.
        """
        if self.at_capacity():
            self.refuse()
        self.in_flight += 1
        try:
            yield
        finally:
            self.in_flight -= 1

    async def convert(self, fn: Callable[..., T], size: int, *args: Any) -> T:
        """`fn(*args)`: a body's parse or conversion, on the loop when small or alone, else on the parsing thread.

        Alone (the only admitted request, which both transports count before converting), the hop to the
        parsing thread and back would only add its cost (docs/server.md, Measurements).
        """
        if size <= INLINE_PARSE_BYTES or (self.in_flight <= 1 and size <= INLINE_ALONE_BYTES):
            return collector_paused(fn, *args)
        return await asyncio.get_running_loop().run_in_executor(self.parser, collector_paused, fn, *args)

    def set_ready(self, ready: bool) -> None:
        self.ready = ready
        self.metrics.ready.set(1 if ready else 0)

    def timeout(self, client_s: float | None) -> float:
        """A client may ask for a shorter deadline than the server's default, never a longer one."""
        default = self.settings.request_timeout_s
        return default if client_s is None else max(min(client_s, default), 0.0)

    # ------------------------------------------------------------------ planning

    def _spec(self, scene: Scene, predictor: str | None, **kw: Any) -> PredictSpec:
        name = self.engine.predictor(predictor).name  # unknown names fail here, before queueing
        return PredictSpec(scene, name if predictor else self.engine.default, **kw)

    def plan(self, req: Request) -> tuple[PredictSpec | None, Callable[[Batched], BaseModel]]:
        engine = self.engine
        if isinstance(req, PoraRequest):
            spec = None
            if req.scene is not None:
                spec = self._spec(req.scene, req.predictor, steps=req.steps, dt_s=req.dt_s, grid=req.grid)

            def run_pora(share: Batched) -> BaseModel:
                resp = engine.pora(req, prediction=share.prediction)
                _with_batch_timing(resp, share)
                return resp

            return spec, run_pora
        if isinstance(req, SurrogatesRequest):
            spec = self._spec(req.scene, req.predictor) if "density" in req.metrics else None

            def run_surrogates(share: Batched) -> BaseModel:
                resp = engine.surrogates(req, prediction=share.prediction)
                _with_batch_timing(resp, share)
                return resp

            return spec, run_surrogates
        if isinstance(req, HeatmapsRequest):
            spec = self._spec(req.scene, req.predictor, steps=req.steps, dt_s=req.dt_s, grid=req.grid)
            return spec, lambda share: engine.heatmaps(req, prediction=share.prediction)

        def run_encode(share: Batched) -> BaseModel:
            assert share.latent is not None
            return EncodeResponse(
                request_id=req.request_id,
                model=engine.model_info(req.predictor),
                latent=share.latent.tolist(),
            )

        # Batched like predictions: RL environments stepping in lockstep ask for their latents together.
        return self._spec(req.scene, req.predictor, encode=True), run_encode

    async def execute(self, req: Request, render: Callable[[Any], T], timeout_s: float | None = None) -> T:
        """Check limits, plan, run on the inference core, render there; raises what `fault_for` maps."""
        check_limits(req, self.limits)
        req = admit_map(req, self.limits)
        spec, finish = self.plan(req)

        def job(share: Batched) -> T:
            t0 = time.perf_counter()
            out = render(finish(share))
            # The request's service time: its own work and its share of the batch's model call.
            self.wait.observe(time.perf_counter() - t0 + share.predict_ms / 1e3 / max(share.batch_size, 1))
            return out

        return await self.core.run(job, spec, self.timeout(timeout_s))


def warmup_request() -> PoraRequest:
    """A small but complete request (prediction and PORA on the default grid) run once before ready."""
    track = [{"t_s": 0.1 * i, "x": 1.4 * i, "y": 0.0, "vx": 14.0, "vy": 0.0} for i in range(11)]
    other = [{"t_s": 0.1 * i, "x": 20.0 + 1.0 * i, "y": 3.5, "vx": 10.0, "vy": 0.0} for i in range(11)]
    states = [{"t_s": 1.0 + 0.5 * k, "x": 14.0 + 7.0 * k, "y": 0.0, "vx": 14.0, "vy": 0.0} for k in range(1, 7)]
    return PoraRequest.model_validate(
        {
            "request_id": "warm-up",
            "scene": {
                "ego_id": "av",
                "participants": [{"id": "av", "track": track}, {"id": "o1", "track": other}],
            },
            "candidates": [{"id": "keep", "states": states}],
        }
    )
