"""Errors the transports map to their codes (HTTP 422/413, gRPC INVALID_ARGUMENT, CLI exit 2),
and the one naming of a validation error's field that REST, gRPC and the CLI all print."""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

__all__ = ["BadInput", "EncoderUnavailable", "LimitExceeded", "RequestError", "field_errors", "field_path"]

# Steps of pydantic's error location that are validators and union branches, not fields.
_NOT_FIELDS = {"str", "list[any]", "records", "columns"}  # union tags of the two state forms
_SUB_PATH = re.compile(r"[A-Za-z_]\w*(\[\d+\])*(\.[A-Za-z_]\w*(\[\d+\])*)*")


class BadInput(ValueError):
    """Input the user of a `pora` command must fix (a file, an option, a body), named in the message.

    The CLI's one error convention: a subcommand raises this (or a `RequestError`), and `pora`
    prints it on stderr as `pora COMMAND: error: ...` and exits 2, never with a traceback.
    """


class RequestError(ValueError):
    """A request that is well-formed JSON but cannot be served; `field` names where."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


class LimitExceeded(RequestError):
    """A request over a configured size limit (HTTP 413 for the body, 422 otherwise)."""

    def __init__(self, field: str, limit: str, value: int, maximum: int):
        super().__init__(field, f"{value} exceeds the limit {limit}={maximum}")
        self.limit = limit
        self.value = value
        self.maximum = maximum


class EncoderUnavailable(RuntimeError):
    """The loaded predictor has no encoder (HTTP 409, gRPC FAILED_PRECONDITION)."""

    def __init__(self, predictor: str):
        super().__init__(f"predictor {predictor!r} has no encoder; load a learned model to use /encode")
        self.predictor = predictor


def field_path(loc: Sequence[int | str]) -> str:
    """pydantic's loc ('scene', 'participants', 1, 'track') -> 'scene.participants[1].track' ('body' if empty)."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif part.startswith(("function-", "tagged-union")) or part in _NOT_FIELDS:
            continue
        else:
            out += f".{part}" if out else part
    return out or "body"


def field_errors(errors: Iterable[Mapping[str, Any]]) -> list[dict[str, str]]:
    """pydantic's error details as [{'field': 'scene.participants[1].track', 'message': ...}]."""
    out = []
    for err in errors:
        msg = str(err.get("msg", "invalid value")).removeprefix("Value error, ")
        field = field_path(err.get("loc", ()))
        # Model-level checks name their sub-field as a "name: reason" prefix (or a path below the model,
        # "participants[2].track: reason"); fold it into the path.
        head, sep, rest = msg.partition(": ")
        if sep and _SUB_PATH.fullmatch(head):
            field, msg = f"{field}.{head}" if field != "body" else head, rest
        out.append({"field": field, "message": msg})
    return out
