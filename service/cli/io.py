"""Shared plumbing of the offline subcommands: read a body and validate it; bad input is `BadInput`."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import TypeVar

from pydantic import BaseModel, ValidationError

from service.contract.errors import BadInput, RequestError, field_errors
from service.contract.limits import Limits, check_limits

__all__ = ["invalid_request", "load_request", "read_json"]

M = TypeVar("M", bound=BaseModel)


def invalid_request(exc: ValidationError) -> BadInput:
    """A body that failed validation, one line per field (the fields REST and gRPC name too)."""
    lines = [f"{e['field']}: {e['message']}" for e in field_errors(exc.errors())]
    return BadInput("invalid request:\n  " + "\n  ".join(lines))


def read_json(path: str, limits: Limits | None = None) -> object:
    """JSON from a file (or '-' for stdin), refusing bodies over the size limit."""
    try:
        text = sys.stdin.read() if path == "-" else Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise BadInput(f"cannot read {path}: {exc.strerror}") from None
    lim = limits or Limits()
    size = len(text.encode("utf-8"))
    if size > lim.max_body_bytes:
        raise BadInput(f"body: {size} bytes exceeds the limit max_body_bytes={lim.max_body_bytes}")
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise BadInput(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})") from None


def load_request(path: str, model: type[M], limits: Limits | None = None) -> M:
    """Parse and validate a request body from a file (or '-' for stdin)."""
    lim = limits or Limits()
    raw = read_json(path, lim)
    try:
        obj = model.model_validate(raw)
    except ValidationError as exc:
        raise invalid_request(exc) from None
    try:
        check_limits(obj, lim)
    except RequestError as exc:
        raise BadInput(str(exc)) from None
    return obj
