"""One table from errors to HTTP statuses and gRPC codes, so both transports refuse alike."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import grpc
from pydantic import BaseModel, ValidationError

from service.api.inference import DeadlineExceeded, QueueFull, ShuttingDown
from service.contract.errors import EncoderUnavailable, LimitExceeded, RequestError, field_errors

__all__ = ["ErrorBody", "Fault", "FieldError", "fault_for", "request_validation_fault"]


class FieldError(BaseModel):
    field: str  # e.g. scene.participants[1].track
    message: str


class ErrorBody(BaseModel):
    """Every non-2xx REST answer: a code (the gRPC code's name, lower case), a message, the fields."""

    code: str
    message: str
    errors: list[FieldError] = []
    limit: str | None = None  # the limit's name when a size limit was exceeded


@dataclass(frozen=True)
class Fault:
    http_status: int
    grpc_code: grpc.StatusCode
    body: ErrorBody


def request_validation_fault(errors: Sequence[Any]) -> Fault:
    """FastAPI's body errors (loc starts with 'body') named the way the CLI names them."""
    located = []
    for e in errors:
        loc = list(e.get("loc", ()))
        if loc and loc[0] == "body":
            loc = loc[1:]
        if e.get("type") == "json_invalid":
            loc = []  # a JSON syntax error has a character offset, not a field
        located.append({**e, "loc": loc})
    fields = _field_errors(located)
    return _fault(422, grpc.StatusCode.INVALID_ARGUMENT, "; ".join(f"{f.field}: {f.message}" for f in fields), fields)


def _field_errors(errors: Sequence[Any]) -> list[FieldError]:
    # The same field naming as the offline CLI (`pora score` prints these very strings).
    return [FieldError(field=e["field"], message=e["message"]) for e in field_errors(errors)]


def _fault(
    status: int, code: grpc.StatusCode, message: str, errors: list[FieldError] | None = None, limit: str | None = None
) -> Fault:
    return Fault(status, code, ErrorBody(code=code.name.lower(), message=message, errors=errors or [], limit=limit))


def fault_for(exc: BaseException) -> Fault:
    """The status, code and body that answer `exc` (anything unknown is a 500 / INTERNAL)."""
    if isinstance(exc, ValidationError):
        errs = _field_errors(exc.errors())
        return _fault(422, grpc.StatusCode.INVALID_ARGUMENT, "; ".join(f"{e.field}: {e.message}" for e in errs), errs)
    if isinstance(exc, LimitExceeded):
        status = 413 if exc.limit == "max_body_bytes" else 422
        return _fault(
            status,
            grpc.StatusCode.INVALID_ARGUMENT,
            str(exc),
            [FieldError(field=exc.field, message=exc.message)],
            exc.limit,
        )
    if isinstance(exc, RequestError):
        return _fault(
            422, grpc.StatusCode.INVALID_ARGUMENT, str(exc), [FieldError(field=exc.field, message=exc.message)]
        )
    if isinstance(exc, EncoderUnavailable):
        return _fault(409, grpc.StatusCode.FAILED_PRECONDITION, str(exc))
    if isinstance(exc, QueueFull):
        return _fault(429, grpc.StatusCode.RESOURCE_EXHAUSTED, str(exc))
    if isinstance(exc, DeadlineExceeded):
        return _fault(504, grpc.StatusCode.DEADLINE_EXCEEDED, str(exc))
    if isinstance(exc, ShuttingDown):
        return _fault(503, grpc.StatusCode.UNAVAILABLE, str(exc))
    return _fault(500, grpc.StatusCode.INTERNAL, "internal error")
