"""The generated gRPC stubs (part of the contract), built from the .proto on first import."""

from __future__ import annotations

from service.contract.protogen import ensure_stubs

ensure_stubs()

from service.contract._proto.pora.v1 import pora_pb2, pora_pb2_grpc  # noqa: E402

__all__ = ["pora_pb2", "pora_pb2_grpc"]
