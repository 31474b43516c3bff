"""One process, one event loop: uvicorn (REST) and grpc.aio (gRPC) over one inference core.

Start-up: load the model, start the core, bind both ports (health NOT_SERVING, /readyz 503),
run a warm-up request through the core, then turn ready. Shutdown (SIGTERM/SIGINT, or
`stop()`): health turns NOT_SERVING and /readyz 503 first, an optional drain pause lets load
balancers notice, then both servers stop accepting and finish what is in flight (uvicorn
waits for open requests; grpc `stop(grace)` for open RPCs), and the core drains last.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import signal
import socket
import threading
from collections.abc import Callable, Coroutine, Iterator
from dataclasses import dataclass
from typing import Any, TypeVar

import uvicorn

from service.api.app import create_app
from service.api.grpc_server import GrpcServer, build_grpc_server
from service.api.model_loader import LoadedModel, load_model
from service.api.runtime import Runtime, warmup_request
from service.api.settings import ServerSettings

__all__ = ["BackgroundServer", "Ports", "run_on_loop", "serve"]

log = logging.getLogger("pora.server")
T = TypeVar("T")


@dataclass(frozen=True)
class Ports:
    host: str
    http: int
    grpc: int

    @property
    def http_url(self) -> str:
        return f"http://{self.host}:{self.http}"

    @property
    def grpc_target(self) -> str:
        return f"{self.host}:{self.grpc}"


def run_on_loop(settings: ServerSettings, main: Coroutine[Any, Any, T]) -> T:
    """Run `main` to completion on a new event loop of the kind `settings.event_loop` names."""
    if settings.event_loop == "uvloop":
        import uvloop

        with asyncio.Runner(loop_factory=uvloop.new_event_loop) as runner:
            return runner.run(main)
    return asyncio.run(main)


class _Uvicorn(uvicorn.Server):
    """uvicorn without its own signal handling: `serve` orders the shutdown itself."""

    @contextlib.contextmanager
    def capture_signals(self) -> Iterator[None]:
        yield


def _bind(host: str, port: int) -> socket.socket:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    # proto=IPPROTO_TCP, not 0: asyncio sets TCP_NODELAY on accepted sockets only when the proto says TCP,
    # and without it Nagle plus delayed ACKs delay every small response by tens of ms. Set on the listener too
    # (Linux passes it on to accepted sockets).
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    sock.bind((host, port))
    sock.listen(2048)
    sock.set_inheritable(True)
    return sock


async def serve(
    settings: ServerSettings,
    *,
    loaded: LoadedModel | None = None,
    stop: asyncio.Event | None = None,
    on_ready: Callable[[Runtime, Ports], None] | None = None,
    handle_signals: bool = False,
    sock: socket.socket | None = None,
    process_index: int | None = None,
) -> int:
    """Run until `stop` is set (or SIGTERM/SIGINT with `handle_signals`); returns an exit code.

    `sock` and `process_index`: one of several server processes (service/api/processes.py). REST
    accepts on `sock`, the listener the parent bound before forking (every process accepts from
    its one queue); gRPC binds `settings.grpc_port` with SO_REUSEPORT beside its siblings (the
    kernel spreads connections over them). The ready line then names the process, and the
    parent announces the service once every process is ready.
    """
    stop = stop or asyncio.Event()
    rt = Runtime(settings, loaded or load_model(settings.model, settings.model_store))
    loop = asyncio.get_running_loop()
    if handle_signals:
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)
    # Bind both ports before starting anything, so a port in use fails cleanly and at once.
    sock = sock or _bind(settings.host, settings.http_port)
    try:
        grpc_srv: GrpcServer = build_grpc_server(
            rt,
            settings.host,
            settings.grpc_port,
            settings.tls_cert,
            settings.tls_key,
            reuse_port=process_index is not None,
        )
    except BaseException:
        sock.close()
        raise
    rt.core.start()
    await grpc_srv.set_serving(False)
    await grpc_srv.server.start()
    config = uvicorn.Config(
        create_app(rt),
        log_level=settings.log_level,
        access_log=False,
        lifespan="off",
        timeout_graceful_shutdown=int(settings.shutdown_grace_s),
        timeout_keep_alive=5,
        http="httptools",  # a declared dependency; uvicorn's pure-Python h11 parses large bodies slower
    )
    http = _Uvicorn(config)
    http_task = asyncio.create_task(http.serve(sockets=[sock]))
    rt.http_port, rt.grpc_port = sock.getsockname()[1], grpc_srv.port
    ports = Ports(settings.host, rt.http_port, rt.grpc_port)
    try:
        await rt.execute(warmup_request(), lambda r: r)
        # Twice, and the wait bound measures the second only: the first call of a process pays torch's
        # one-off set-up (seconds on a loaded machine, against tens of ms), which would make the bound
        # admit everything until the average forgot it.
        rt.wait.forget()
        await rt.execute(warmup_request(), lambda r: r)
        while not http.started and not http_task.done():
            await asyncio.sleep(0.01)
        if http_task.done():
            raise RuntimeError(f"the HTTP server did not start on {settings.host}:{settings.http_port}")
        # Everything loaded so far (torch, the model, the app) lives as long as the process: move it out of
        # the collector's reach, or each full collection scans it all (latency spikes: docs/server.md, Measurements).
        gc.collect()
        gc.freeze()
        await grpc_srv.set_serving(True)
        rt.set_ready(True)
        log.info("admission: %s", rt.wait.describe(rt.max_in_flight))
        if process_index is None:
            log.info(
                "ready: REST on %s, gRPC on %s (model %s)", ports.http_url, ports.grpc_target, rt.engine.model_info()
            )
        else:
            log.info("process %d serving: REST on %s, gRPC on %s", process_index, ports.http_url, ports.grpc_target)
        if on_ready is not None:
            on_ready(rt, ports)
        await stop.wait()
    finally:
        await _shutdown(rt, grpc_srv, http, http_task, settings)
        sock.close()
    return 0


async def _shutdown(
    rt: Runtime, grpc_srv: GrpcServer, http: uvicorn.Server, http_task: asyncio.Task[None], settings: ServerSettings
) -> None:
    log.info("shutting down: NOT_SERVING, then finishing in-flight requests")
    rt.set_ready(False)
    await grpc_srv.set_serving(False)
    if settings.drain_s > 0:
        await asyncio.sleep(settings.drain_s)
    http.should_exit = True
    await asyncio.gather(grpc_srv.server.stop(settings.shutdown_grace_s), http_task, return_exceptions=True)
    await asyncio.to_thread(rt.core.stop)
    rt.parser.shutdown(wait=False)
    log.info("stopped")


class BackgroundServer:
    """`serve` on its own thread and event loop: for tests and benchmarks in one process."""

    def __init__(self, settings: ServerSettings, loaded: LoadedModel | None = None):
        self.settings = settings
        self.loaded = loaded
        self.runtime: Runtime | None = None
        self.ports: Ports | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._main, name="pora-server", daemon=True)

    def _main(self) -> None:
        async def main() -> None:
            self._loop = asyncio.get_running_loop()
            self._stop = asyncio.Event()

            def ready(rt: Runtime, ports: Ports) -> None:
                self.runtime, self.ports = rt, ports
                self._ready.set()

            await serve(self.settings, loaded=self.loaded, stop=self._stop, on_ready=ready)

        try:
            run_on_loop(self.settings, main())
        except BaseException as exc:
            self._error = exc
            self._ready.set()

    def start(self, timeout_s: float = 60.0) -> BackgroundServer:
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise TimeoutError("the server did not get ready in time")
        if self._error is not None:
            raise RuntimeError("the server failed to start") from self._error
        return self

    def stop(self, timeout_s: float = 60.0) -> None:
        if self._loop is not None and self._stop is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(timeout_s)

    def __enter__(self) -> BackgroundServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
