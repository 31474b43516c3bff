"""One shape for the offline commands that read a request body and print a response body."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from typing import TypeVar

from pydantic import BaseModel

from service.cli.io import load_request
from service.cli.serving_engine import add_model_argument, engine_from_args
from service.engine import Engine

__all__ = ["register_body_command"]

Req = TypeVar("Req", bound=BaseModel)


def register_body_command(
    sub: argparse._SubParsersAction,
    name: str,
    help_text: str,
    description: str,
    request_model: type[Req],
    handle: Callable[[Engine, Req], BaseModel],
) -> None:
    """`pora NAME REQUEST.json`: validate the body, serve it with the same engine `pora serve` loads,
    print the response JSON; bad input is exit code 2 with the field named on stderr."""
    p = sub.add_parser(name, help=help_text, description=description)
    p.add_argument("request", help="request JSON file, or - for standard input")
    p.add_argument("--indent", type=int, default=2, help="JSON indentation (0 for one line)")
    add_model_argument(p)

    def run(args: argparse.Namespace) -> int:
        req = load_request(args.request, request_model)
        resp = handle(engine_from_args(args), req)
        sys.stdout.write(resp.model_dump_json(indent=args.indent or None) + "\n")
        return 0

    p.set_defaults(func=run)
