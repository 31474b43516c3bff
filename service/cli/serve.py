"""`pora serve`: REST (uvicorn) and gRPC (grpc.aio) on one event loop per server process."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any

__all__ = ["register"]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "serve",
        help="run the REST and gRPC server",
        description=(
            "Serve POST /heatmaps, /pora, /surrogates, /encode (REST) and pora.v1.PoraService (gRPC). Each "
            "server process runs both on one event loop over one inference core; by default one single-thread "
            "process per CPU (the start-up log says the threads x processes chosen). Every flag also reads "
            "PORA_<NAME> from the environment (e.g. PORA_API_KEYS, PORA_HTTP_PORT, PORA_PROCESSES); flags win. "
            "SIGTERM: health turns NOT_SERVING, in-flight requests finish, exit 0."
        ),
    )
    p.add_argument("--host", help="address to bind (default 127.0.0.1; 0.0.0.0 in a container)")
    p.add_argument("--http-port", type=int, help="REST port (default 8000; 0 picks a free one)")
    p.add_argument("--grpc-port", type=int, help="gRPC port (default 50051; 0 picks a free one)")
    p.add_argument(
        "--model",
        help="production (the store's alias; falls back to kinematic when the store is empty), NAME/VERSION, "
        "or kinematic",
    )
    p.add_argument("--model-store", type=Path, help="the store's models directory (default: model_store/models)")
    p.add_argument("--max-batch", type=int, help="most requests per batched model call (default 8)")
    p.add_argument("--max-wait-ms", type=float, help="longest wait for a batch to fill, ms (default 2)")
    p.add_argument("--queue-size", type=int, help="queued requests before 429 / RESOURCE_EXHAUSTED (default 32)")
    p.add_argument(
        "--max-queue-wait-ms",
        type=float,
        help="refuse at once (429 with Retry-After) a request that would wait longer than this (default 0: off)",
    )
    p.add_argument(
        "--queue-wait-factor",
        type=float,
        help="the same bound in service times, measured as the server runs, less what the running request has "
        "done (default 0.5: an accepted request waits for at most about half a service time, the rest of the one "
        "in hand; 0: off, only the length bound); with both, the smaller wins",
    )
    p.add_argument(
        "--processes",
        type=int,
        help="server processes, forked after the model is loaded so they share its weights, each serving REST and "
        "gRPC on the same ports (default: one per CPU when --threads is not given, else CPUs // threads; "
        "1: no fork)",
    )
    p.add_argument("--workers", type=int, help="inference threads per process (default 1)")
    p.add_argument(
        "--threads",
        type=int,
        help="torch threads per process (default 1 with one process per CPU; with --processes P, CPUs // P)",
    )
    p.add_argument("--request-timeout-s", type=float, help="default per-request deadline, s (default 30)")
    p.add_argument("--api-key-file", type=Path, help="file of API keys, one per line (also PORA_API_KEYS)")
    p.add_argument("--tls-cert", type=Path, help="gRPC TLS certificate chain (PEM)")
    p.add_argument("--tls-key", type=Path, help="gRPC TLS private key (PEM)")
    p.add_argument("--drain-s", type=float, help="on SIGTERM, stay NOT_SERVING this long before closing (default 0)")
    p.add_argument(
        "--event-loop",
        choices=["uvloop", "asyncio"],
        help="the event loop REST and gRPC share (default uvloop: less per request than asyncio's own)",
    )
    p.add_argument("--log-level", choices=["debug", "info", "warning", "error"])
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from service.api.model_loader import load_model
    from service.api.server import run_on_loop, serve
    from service.api.settings import ServerSettings
    from service.contract.errors import BadInput

    overrides: dict[str, Any] = {k: v for k, v in vars(args).items() if k not in ("func", "command") and v is not None}
    try:
        settings = ServerSettings(**overrides)
    except ValidationError as exc:
        raise BadInput(str(exc)) from None
    layout = settings.layout()
    pid = " [%(process)d]" if layout.processes > 1 else ""
    logging.basicConfig(
        level=settings.log_level.upper(), format=f"%(asctime)s %(levelname)s %(name)s{pid}: %(message)s"
    )
    try:
        loaded = load_model(settings.model, settings.model_store)
    except Exception as exc:  # missing or refused (hash mismatch): refuse to start, with the reason
        raise BadInput(f"cannot load model {settings.model!r}: {exc}") from None
    try:
        if layout.processes > 1:
            from service.api.processes import serve_processes

            return serve_processes(settings, loaded, layout)
        logging.getLogger("pora.server").info(layout.describe())
        settings = settings.model_copy(update={"threads": layout.threads})
        return run_on_loop(settings, serve(settings, loaded=loaded, handle_signals=True))
    except (OSError, RuntimeError) as exc:  # a port in use (grpc raises RuntimeError), a bad address
        print(f"pora serve: error: {exc}", file=sys.stderr)
        return 1
