"""`pora serve --processes N`: N server processes forked after the model is loaded, sharing its weights.

The parent loads and verifies the model once, runs a warm-up call with torch at one thread,
freezes what it loaded out of the collector's reach (`gc.freeze`, so no collection writes to
those pages and they stay shared copy-on-write), binds the REST listener, reserves the gRPC
port, and forks. Each child runs the whole one-process server (`server.serve`: its own event
loop, inference core, wait bound, health) with `threads` torch threads: REST accepts from the
parent's listener (one accept queue; an idle process takes the next connection), gRPC binds the
port with SO_REUSEPORT beside its siblings (the kernel spreads connections over them). A request
never crosses a process boundary, so there is no IPC on its path.

Never before the fork: grpc (no server or channel exists in the parent; grpc's core is not
fork-safe once started), OpenMP threads (the parent runs torch at one thread, so no pool exists
to be lost in the child), the inference and parsing threads (each child starts its own).

Admission is per process: each admits `queue_size + workers x max_batch` in flight and applies
its own wait bound, with its own measured service time, so the service as a whole admits N times
that, and a request's wait is bounded by the process that holds it, as in one process.

Supervision: a child that exits while the service runs is logged and forked again from the
parent (which still holds the loaded model and both sockets, so no connection is refused
meanwhile: the listener's queue holds REST connections, the other processes take gRPC ones);
more than `MAX_RESTARTS` exits within `RESTART_WINDOW_S`, or a child that fails before it was
ever ready, ends the service with exit code 1 (the failure is a bug or the machine, not bad
luck). SIGTERM or SIGINT: the parent passes SIGTERM to every child, each shuts down as one
process does (NOT_SERVING, drain, finish in flight), and the parent exits 0 once all exited 0.
A child dies with its parent (PR_SET_PDEATHSIG), so a killed parent leaves no orphans.
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import logging
import os
import select
import shutil
import signal
import socket
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import torch

from service.api.metrics import MULTIPROC_ENV
from service.api.model_loader import LoadedModel
from service.api.runtime import warmup_request
from service.api.settings import Layout, ServerSettings

__all__ = ["MAX_RESTARTS", "RESTART_WINDOW_S", "serve_processes"]

log = logging.getLogger("pora.server")
MAX_RESTARTS = 5  # exits of children within RESTART_WINDOW_S before the service gives up
RESTART_WINDOW_S = 60.0
_PR_SET_PDEATHSIG = 1


@dataclass
class _Child:
    index: int
    pid: int
    ready_fd: int  # read end of the pipe the child writes one byte to once ready
    ready: bool = False
    started_at: float = field(default_factory=time.monotonic)


def _bind_rest(host: str, port: int) -> socket.socket:
    from service.api.server import _bind

    return _bind(host, port)


def _reserve_grpc_port(host: str, port: int) -> socket.socket:
    """Hold the gRPC port for the children: a bound, never listening, SO_REUSEPORT socket.

    First bound without SO_REUSEPORT and released: a port another program (or another `pora serve`)
    already uses is refused here, at once, instead of being silently shared. Held, it keeps the
    port (and, with port 0, the number picked) while children start and restart; it never listens,
    so it takes no connections.
    """
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind((host, port))
        except OSError as exc:  # what grpc itself says for a busy port in one process
            raise OSError(exc.errno, f"Failed to bind to address {host}:{port} for gRPC: {exc.strerror}") from None
        port = probe.getsockname()[1]
    held = socket.socket(family, socket.SOCK_STREAM)
    held.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    held.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    held.bind((host, port))
    return held


def _warm_up(loaded: LoadedModel) -> None:
    """One call through the engine before the fork: torch's one-off set-up and numba's compiling, paid once."""
    t0 = time.perf_counter()
    loaded.engine.pora(warmup_request())
    log.info("parent warm-up before the fork: %.0f ms", (time.perf_counter() - t0) * 1e3)


def _die_with_parent() -> None:
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)


def _child_main(
    index: int, settings: ServerSettings, loaded: LoadedModel, rest: socket.socket, ready_w: int, parent: int
) -> int:
    from service.api.server import run_on_loop, serve

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, signal.SIG_DFL)  # until the child's own loop handles them
    _die_with_parent()
    if os.getppid() != parent:  # the parent died before the line above took effect
        return 1

    def ready(*_: object) -> None:
        os.write(ready_w, b"r")
        os.close(ready_w)

    return run_on_loop(
        settings, serve(settings, loaded=loaded, on_ready=ready, handle_signals=True, sock=rest, process_index=index)
    )


class _Supervisor:
    def __init__(self, settings: ServerSettings, loaded: LoadedModel, layout: Layout):
        self.settings = settings.model_copy(update={"threads": layout.threads})
        self.loaded = loaded
        self.layout = layout
        self.children: dict[int, _Child] = {}  # by pid
        self.stopping = False
        self.exits: list[float] = []
        self.announced = False
        self.code = 0

    # ------------------------------------------------------------------ processes

    def fork(self, index: int) -> None:
        ready_r, ready_w = os.pipe()
        for h in logging.getLogger().handlers:
            h.flush()
        parent = os.getpid()
        pid = os.fork()
        if pid == 0:  # the child: never returns into the parent's code
            os.close(ready_r)
            code = 1
            try:
                code = _child_main(index, self.settings, self.loaded, self.rest, ready_w, parent)
            except BaseException:
                traceback.print_exc()
            finally:
                logging.shutdown()
                sys.stdout.flush()
                sys.stderr.flush()
                os._exit(code)
        os.close(ready_w)
        self.children[pid] = _Child(index, pid, ready_r)
        log.info("process %d started (pid %d)", index, pid)
        if self.stopping:  # a stop signal arrived while this one was being forked
            os.kill(pid, signal.SIGTERM)

    def signal_all(self, sig: int) -> None:
        for pid in list(self.children):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, sig)

    def reap(self) -> None:
        while self.children:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                return
            if pid == 0:
                return
            child = self.children.pop(pid, None)
            if child is None:
                continue
            os.close(child.ready_fd)
            self._mark_dead(pid)
            code = os.waitstatus_to_exitcode(status)
            if self.stopping:
                log.info("process %d (pid %d) exited with %d", child.index, pid, code)
                if code != 0:
                    self.code = 1
                continue
            log.error("process %d (pid %d) exited with %d while serving", child.index, pid, code)
            now = time.monotonic()
            self.exits = [t for t in self.exits if now - t < RESTART_WINDOW_S] + [now]
            if not child.ready:
                self.fail(f"process {child.index} failed before it was ready (exit code {code})")
            elif len(self.exits) > MAX_RESTARTS:
                self.fail(f"{len(self.exits)} processes exited within {RESTART_WINDOW_S:.0f} s")
            else:
                log.warning("restarting process %d", child.index)
                self.fork(child.index)

    def _mark_dead(self, pid: int) -> None:
        from prometheus_client import multiprocess

        with contextlib.suppress(OSError):
            multiprocess.mark_process_dead(pid, self.metrics_dir)

    def fail(self, why: str) -> None:
        log.error("stopping the service: %s", why)
        self.code = 1
        self.stop()

    def stop(self) -> None:
        if not self.stopping:
            self.stopping = True
            self.stop_deadline = time.monotonic() + self.settings.drain_s + self.settings.shutdown_grace_s + 30
        self.signal_all(signal.SIGTERM)
        # No process will be forked again: the listener now lives only in the children, so once the last
        # of them stops accepting, new connections are refused at once rather than queued until we exit.
        self.rest.close()

    def poll_ready(self, timeout_s: float) -> None:
        fds = {c.ready_fd: c for c in self.children.values() if not c.ready}
        if not fds:
            time.sleep(timeout_s)
            return
        with contextlib.suppress(InterruptedError):
            readable, _, _ = select.select(list(fds), [], [], timeout_s)
            for fd in readable:
                child = fds[fd]
                if os.read(fd, 1):
                    child.ready = True
                    log.info("process %d (pid %d) ready", child.index, child.pid)
        if not self.announced and self.children and all(c.ready for c in self.children.values()):
            self.announced = True
            log.info(
                "ready: REST on %s, gRPC on %s (model %s; %d processes x %d torch threads, pids %s)",
                f"http://{self.settings.host}:{self.http_port}",
                f"{self.settings.host}:{self.settings.grpc_port}",
                self.loaded.engine.model_info(),
                self.layout.processes,
                self.layout.threads,
                " ".join(str(p) for p in sorted(self.children)),
            )

    # ------------------------------------------------------------------ the service

    def run(self) -> int:
        s = self.settings
        log.info(self.layout.describe())
        # One thread in the parent: a multi-thread OpenMP pool made here would not exist in the children.
        torch.set_num_threads(1)
        _warm_up(self.loaded)
        self.rest = _bind_rest(s.host, s.http_port)
        self.http_port = self.rest.getsockname()[1]
        try:
            held = _reserve_grpc_port(s.host, s.grpc_port)
        except BaseException:
            self.rest.close()
            raise
        self.settings = s = s.model_copy(update={"grpc_port": held.getsockname()[1]})
        own_dir = os.environ.get(MULTIPROC_ENV) is None
        self.metrics_dir = os.environ.get(MULTIPROC_ENV) or tempfile.mkdtemp(prefix="pora-metrics-")
        for stale in Path(self.metrics_dir).glob("*.db"):  # a previous run's values (prometheus' advice)
            stale.unlink()
        os.environ[MULTIPROC_ENV] = self.metrics_dir
        from prometheus_client import values

        values.ValueClass = values.get_value_class()  # in case prometheus_client was imported before the env was set
        gc.collect()
        gc.freeze()  # what the parent loaded stays out of every collection, so its pages stay shared
        previous = {sig: signal.signal(sig, lambda *_: self.stop()) for sig in (signal.SIGTERM, signal.SIGINT)}
        try:
            for i in range(self.layout.processes):
                self.fork(i)
            while self.children:
                self.poll_ready(0.2)
                self.reap()
                if self.stopping and time.monotonic() > self.stop_deadline:
                    log.error("processes still running after the shutdown grace: killing them")
                    self.signal_all(signal.SIGKILL)
                    self.code = 1
                    self.stop_deadline = float("inf")
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
            if self.children:  # an error in the parent itself: take the children down with it
                self.signal_all(signal.SIGKILL)
            self.rest.close()
            held.close()
            if own_dir:
                shutil.rmtree(self.metrics_dir, ignore_errors=True)
        log.info("stopped (exit code %d)", self.code)
        return self.code


def serve_processes(settings: ServerSettings, loaded: LoadedModel, layout: Layout) -> int:
    """Run `layout.processes` server processes until SIGTERM/SIGINT; the service's exit code."""
    if layout.processes < 2:
        raise ValueError("serve_processes is for two or more processes; one runs server.serve itself")
    return _Supervisor(settings, loaded, layout).run()
