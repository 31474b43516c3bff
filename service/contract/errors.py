"""Errors the transports map to their codes (HTTP 422/413, gRPC INVALID_ARGUMENT, CLI exit 2)."""

from __future__ import annotations

__all__ = ["EncoderUnavailable", "LimitExceeded", "RequestError"]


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
