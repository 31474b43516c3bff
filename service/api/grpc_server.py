"""The gRPC servicer (package pora.v1) over the same `Runtime.execute` as REST, plus health and reflection.

Unary RPCs convert the message to the pydantic body (the same validation as REST, so the
same field names in INVALID_ARGUMENT), run on the inference core, and render the proto
answer there. `StreamScores` answers frames strictly in order, one at a time per stream; a
reader task keeps taking frames meanwhile, so with `latest_only` a frame is skipped when a
newer one is already waiting, and the next answer lists it in `dropped_frame_ids`.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from pathlib import Path
from typing import Any, TypeVar

import grpc
from google.protobuf.message import Message
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from service.api.faults import fault_for
from service.api.runtime import Runtime
from service.api.wait_bound import Overloaded, WaitBound
from service.contract.errors import RequestError
from service.contract.grpc_stubs import pora_pb2 as pb
from service.contract.grpc_stubs import pora_pb2_grpc as pb_grpc
from service.contract.proto_convert import request_from_proto, to_proto
from service.contract.schemas import EncodeRequest, HeatmapsRequest, PoraRequest, SurrogatesRequest

__all__ = ["SERVICE_NAME", "GrpcServer", "build_grpc_server"]

log = logging.getLogger("pora.grpc")
SERVICE_NAME = pb.DESCRIPTOR.services_by_name["PoraService"].full_name
# Open with auth on: health (load balancers) and reflection (the contract is public anyway).
_OPEN_PREFIXES = ("/grpc.health.v1.Health/", "/grpc.reflection.")
P = TypeVar("P", bound=Message)


class _AuthInterceptor(grpc.aio.ServerInterceptor):
    """UNAUTHENTICATED unless `authorization: Bearer KEY` (or a bare key) matches a configured key.

    Then, for a unary scoring call, admission: a call the server is at capacity for is refused here,
    after its key was checked (as REST refuses: 401 first) and before its message is parsed.
    """

    def __init__(self, rt: Runtime):
        self.rt = rt

    async def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], Awaitable[grpc.RpcMethodHandler]],
        details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler:
        handler = await continuation(details)
        if handler is None or details.method.startswith(_OPEN_PREFIXES):
            return handler
        if self.rt.keys.enabled:
            meta = {k.lower(): v for k, v in (details.invocation_metadata or ())}
            raw = meta.get("authorization")
            key = None
            if isinstance(raw, str):
                scheme, _, token = raw.strip().partition(" ")
                key = token.strip() if scheme.lower() == "bearer" else raw.strip()
            if not self.rt.keys.valid(key):
                return _refusal(handler)
        route = details.method.rpartition("/")[2]
        if route in _UNARY_ROUTES and self.rt.at_capacity():
            return _overloaded(self.rt, route)
        return handler


# The unary scoring RPCs, refused from their metadata when the server is at capacity (a stream's frames are
# admitted one by one, in `_frame`).
_UNARY_ROUTES = frozenset({"PredictHeatmaps", "ScorePora", "ScoreSurrogates", "Encode"})


def _overloaded(rt: Runtime, route: str) -> grpc.RpcMethodHandler:
    """RESOURCE_EXHAUSTED (with `retry-after`) for a call the server has no room for, its message never parsed.

    The handler takes the raw bytes (no deserializer): parsing a 140 KiB planner request only to refuse it
    was work the overloaded server's event loop did for nothing, as reading refused bodies was on REST
    (docs/server.md, "Overload bounded in time").
    """

    async def refuse(request: bytes, context: grpc.aio.ServicerContext) -> Any:
        t0 = time.perf_counter()
        try:
            rt.refuse()
        except Exception as exc:
            fault = fault_for(exc)
            context.set_trailing_metadata((("retry-after", WaitBound.retry_after_header(exc)),))
            rt.metrics.observe("grpc", route, fault.grpc_code.name, (time.perf_counter() - t0) * 1e3)
            await context.abort(fault.grpc_code, fault.body.message)

    return grpc.unary_unary_rpc_method_handler(refuse)


def _refusal(handler: grpc.RpcMethodHandler) -> grpc.RpcMethodHandler:
    async def deny_unary(request: Any, context: grpc.aio.ServicerContext) -> Any:
        await context.abort(grpc.StatusCode.UNAUTHENTICATED, "a valid API key is required in 'authorization'")

    async def deny_stream(request_iterator: Any, context: grpc.aio.ServicerContext) -> AsyncIterator[Any]:
        await context.abort(grpc.StatusCode.UNAUTHENTICATED, "a valid API key is required in 'authorization'")
        yield  # pragma: no cover  (makes this an async generator)

    kw = {"request_deserializer": handler.request_deserializer, "response_serializer": handler.response_serializer}
    if handler.stream_stream:
        return grpc.stream_stream_rpc_method_handler(deny_stream, **kw)
    return grpc.unary_unary_rpc_method_handler(deny_unary, **kw)


async def _convert(rt: Runtime, msg: Message, body_type: type[Any]) -> Any:
    """Proto -> pydantic (validation included); large messages on the runtime's parsing thread."""
    return await rt.convert(request_from_proto, msg.ByteSize(), msg, body_type)


def _deadline(context: grpc.aio.ServicerContext) -> float | None:
    remaining = context.time_remaining()
    return None if remaining is None else max(float(remaining), 0.0)


class _Kept:
    """What a unary RPC keeps alive until it is over: the collector gate entered, its parsed body held."""

    def __init__(self, rt: Runtime):
        self.rt = rt
        self.body: object = None
        self.released = False
        rt.gate.enter()

    def hold(self, body: object) -> None:
        self.body = body

    def release(self, _: object = None) -> None:
        if not self.released:  # grpc calls each done callback once; the guard keeps the gate's count right anyway
            self.released = True
            self.body = None
            self.rt.gate.exit()


class PoraServicer(pb_grpc.PoraServiceServicer):
    def __init__(self, rt: Runtime):
        self.rt = rt

    async def _unary(
        self,
        route: str,
        msg: Message,
        context: grpc.aio.ServicerContext,
        body_type: type[Any],
        reply_type: type[P],
    ) -> P:
        t0 = time.perf_counter()
        code = grpc.StatusCode.OK
        # The parsed body is freed once the RPC is over (its reply sent), inside the collector gate: freeing
        # a planner request would otherwise delay the reply (see RequestMetrics for REST).
        keep = _Kept(self.rt)
        context.add_done_callback(keep.release)
        try:
            with self.rt.admission():
                body = await _convert(self.rt, msg, body_type)
                keep.hold(body)
                reply: P = await self.rt.execute(body, lambda resp: to_proto(resp, reply_type), _deadline(context))
                del body
            return reply
        except Exception as exc:
            fault = fault_for(exc)
            code = fault.grpc_code
            if code == grpc.StatusCode.INTERNAL:
                log.exception("%s failed", route)
            if isinstance(exc, Overloaded):  # when to come back, as REST's Retry-After says it
                context.set_trailing_metadata((("retry-after", WaitBound.retry_after_header(exc)),))
            await context.abort(code, fault.body.message)
            raise  # abort raises; this line is never reached
        finally:
            self.rt.metrics.observe("grpc", route, code.name, (time.perf_counter() - t0) * 1e3)

    async def PredictHeatmaps(self, request: pb.HeatmapsRequest, context: grpc.aio.ServicerContext) -> Any:
        return await self._unary("PredictHeatmaps", request, context, HeatmapsRequest, pb.HeatmapsResponse)

    async def ScorePora(self, request: pb.PoraRequest, context: grpc.aio.ServicerContext) -> Any:
        return await self._unary("ScorePora", request, context, PoraRequest, pb.PoraResponse)

    async def ScoreSurrogates(self, request: pb.SurrogatesRequest, context: grpc.aio.ServicerContext) -> Any:
        return await self._unary("ScoreSurrogates", request, context, SurrogatesRequest, pb.SurrogatesResponse)

    async def Encode(self, request: pb.EncodeRequest, context: grpc.aio.ServicerContext) -> Any:
        return await self._unary("Encode", request, context, EncodeRequest, pb.EncodeResponse)

    async def StreamScores(
        self, request_iterator: AsyncIterator[pb.StreamFrame], context: grpc.aio.ServicerContext
    ) -> AsyncIterator[pb.StreamReply]:
        pending: collections.deque[pb.StreamFrame] = collections.deque()
        arrived = asyncio.Event()
        done = False

        async def read() -> None:
            nonlocal done
            try:
                async for frame in request_iterator:
                    pending.append(frame)
                    arrived.set()
            finally:
                done = True
                arrived.set()

        reader = asyncio.create_task(read())
        dropped: list[int] = []
        try:
            while True:
                while not pending and not done:
                    arrived.clear()
                    await arrived.wait()
                if not pending:
                    break
                frame = pending.popleft()
                if frame.latest_only and pending:
                    dropped.append(frame.frame_id)  # stale: a newer frame is already waiting
                    self.rt.metrics.stream_dropped.inc()
                    continue
                reply = await self._frame(frame, context)
                reply.dropped_frame_ids.extend(dropped)
                dropped.clear()
                yield reply
        finally:
            reader.cancel()

    async def _frame(self, frame: pb.StreamFrame, context: grpc.aio.ServicerContext) -> pb.StreamReply:
        t0 = time.perf_counter()
        try:
            with self.rt.gate.held(), self.rt.admission():
                body = await _convert(self.rt, frame.request, PoraRequest)
                response = await self.rt.execute(body, lambda resp: to_proto(resp, pb.PoraResponse), _deadline(context))
                del body  # freed inside the gate, so no collection scans it on the way out
            status = "OK"
            return pb.StreamReply(frame_id=frame.frame_id, response=response)
        except Exception as exc:
            fault = fault_for(exc)
            status = fault.grpc_code.name
            field = fault.body.errors[0].field if fault.body.errors else ""
            if isinstance(exc, RequestError):
                field = exc.field
            err = pb.StreamError(code=fault.grpc_code.name, field=field, message=fault.body.message)
            return pb.StreamReply(frame_id=frame.frame_id, error=err)
        finally:
            self.rt.metrics.observe("grpc", "StreamScores.frame", status, (time.perf_counter() - t0) * 1e3)


class GrpcServer:
    """The grpc.aio server with its health servicer; `set_serving` flips both service names."""

    def __init__(self, server: grpc.aio.Server, health_servicer: health.aio.HealthServicer, port: int):
        self.server = server
        self.health = health_servicer
        self.port = port

    async def set_serving(self, serving: bool) -> None:
        status = health_pb2.HealthCheckResponse.SERVING if serving else health_pb2.HealthCheckResponse.NOT_SERVING
        for name in ("", SERVICE_NAME):
            await self.health.set(name, status)


def build_grpc_server(
    rt: Runtime,
    host: str,
    port: int,
    tls_cert: Path | None = None,
    tls_key: Path | None = None,
    *,
    reuse_port: bool = False,
) -> GrpcServer:
    """The server, bound (not started). `reuse_port`: share the port with sibling server processes."""
    if (tls_cert is None) != (tls_key is None):
        raise ValueError("gRPC TLS needs both --tls-cert and --tls-key")
    max_msg = rt.limits.max_body_bytes
    server = grpc.aio.server(
        interceptors=[_AuthInterceptor(rt)],
        options=[
            ("grpc.max_receive_message_length", max_msg),
            ("grpc.max_send_message_length", 64 * 1024 * 1024),
            # grpc sets SO_REUSEPORT by default: a second server on a busy port would start and share it. Only
            # sibling processes of one `pora serve --processes N` share it (their parent checked it was free).
            ("grpc.so_reuseport", 1 if reuse_port else 0),
        ],
    )
    pb_grpc.add_PoraServiceServicer_to_server(PoraServicer(rt), server)
    health_servicer = health.aio.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    reflection.enable_server_reflection((SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME), server)
    address = f"{host}:{port}"
    if tls_cert is not None and tls_key is not None:
        creds = grpc.ssl_server_credentials([(tls_key.read_bytes(), tls_cert.read_bytes())])
        bound = server.add_secure_port(address, creds)
    else:
        bound = server.add_insecure_port(address)
    return GrpcServer(server, health_servicer, bound)
