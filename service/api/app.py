"""The REST app: thin routes over `Runtime.execute`; bodies are the pydantic contract.

Routes parse and validate the body (FastAPI, on the event loop: bounded by the body limit)
and hand everything else, serialisation included, to the inference core. They return the
JSON bytes the core rendered, so FastAPI does not validate and serialise the response a
second time on the loop; `response_model` still documents it in /openapi.json.
"""

from __future__ import annotations

import math
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import replace
from typing import Annotated, Any, TypeVar

from fastapi import Depends, FastAPI, Header, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse, Response
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel, ValidationError
from starlette.datastructures import Headers
from starlette.requests import ClientDisconnect
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.api.auth import ApiKeys
from service.api.faults import ErrorBody, fault_for, request_validation_fault
from service.api.inference import DeadlineExceeded, QueueFull, ShuttingDown
from service.api.model_loader import ModelsResponse
from service.api.runtime import Runtime
from service.api.wait_bound import WaitBound
from service.contract import binary
from service.contract.errors import EncoderUnavailable, LimitExceeded, RequestError
from service.contract.grpc_stubs import pora_pb2  # noqa: F401  (generated at import: a fresh clone builds here)
from service.contract.schemas import (
    RAW_ENCODINGS,
    EncodeRequest,
    EncodeResponse,
    HeatmapsRequest,
    HeatmapsResponse,
    PoraRequest,
    PoraResponse,
    SurrogatesRequest,
    SurrogatesResponse,
)
from service.occupancy.grid import GridSpec
from service.occupancy.plot import heatmaps_png

__all__ = ["create_app"]

KEEP_KEY = "pora.keep"  # scope key: what a request keeps alive until its answer is sent
ROUTES = {"/pora", "/surrogates", "/heatmaps", "/encode", "/healthz", "/readyz", "/models", "/metrics"}
# Every status a scoring route can answer, so the document is the whole contract (schemathesis checks it).
_ERRORS: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorBody, "description": what}
    for code, what in {
        400: "a bad `x-request-timeout-ms` header (not a number of at least 1 ms), or a binary body whose "
        "`inference-header-content-length` is missing or wrong; `errors` names the header",
        401: "missing or wrong API key (only when the server has keys configured)",
        409: "the loaded predictor has no encoder",
        413: "body over the size limit",
        422: "invalid request; `errors` names each field",
        429: "the inference queue is full; retry later (`Retry-After`)",
        500: "an unexpected server fault (logged)",
        503: "shutting down (`Retry-After`)",
        504: "the request's deadline passed before its answer was ready",
    }.items()
}


class Unauthenticated(Exception):
    pass


class BadHeader(RequestError):
    """A header the route reads is malformed: 400, not 422, since the body itself may be fine."""


# ----------------------------------------------------------------------------- ASGI middleware


class BodyLimit:
    """413 for bodies over the limit, from Content-Length or while a chunked body streams in.

    The rest of an over-limit body is read and discarded (up to `drain_factor` times the
    limit) before answering: closing a socket with unread data makes the kernel send a reset,
    which destroys the 413 before the client reads it. Beyond that bound the answer goes out
    at once and the client may see the connection reset instead.
    """

    def __init__(self, app: ASGIApp, max_bytes: int, drain_factor: int = 4):
        self.app = app
        self.max_bytes = max_bytes
        self.drain_bytes = drain_factor * max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope.get("headers") or []).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.max_bytes:
            if int(declared) <= self.drain_bytes:
                await _drain(receive, self.drain_bytes)
            await _send_fault(send, LimitExceeded("body", "max_body_bytes", int(declared), self.max_bytes))
            return
        seen = 0
        refused = False

        async def limited_receive() -> Message:
            nonlocal seen, refused
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > self.max_bytes and not refused:
                    # Answer 413 now; the app then sees a disconnect and whatever it sends is dropped.
                    refused = True
                    if msg.get("more_body", False):
                        await _drain(receive, self.drain_bytes - seen)
                    await _send_fault(send, LimitExceeded("body", "max_body_bytes", seen, self.max_bytes))
                    return {"type": "http.disconnect"}
            return msg

        async def guarded_send(msg: Message) -> None:
            if not refused:
                await send(msg)

        try:
            await self.app(scope, limited_receive, guarded_send)
        except ClientDisconnect:
            if not refused:
                raise  # a real disconnect; ours already answered 413


async def _drain(receive: Receive, budget: int) -> None:
    """Read and discard the request body, at most `budget` bytes of it."""
    while budget > 0:
        msg = await receive()
        if msg["type"] != "http.request":
            return
        budget -= len(msg.get("body", b""))
        if not msg.get("more_body", False):
            return


async def _send_fault(send: Send, exc: Exception, close: bool = False) -> None:
    """The fault's JSON body (with `Retry-After` on a 429 or 503); `close`: ask the client to drop the connection.

    A client that sent `Expect: 100-continue` and gets a final answer may skip sending its body, so the
    connection cannot carry another request: it is closed after the answer (uvicorn does so on
    `connection: close`).
    """
    fault = fault_for(exc)
    body = fault.body.model_dump_json().encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    if fault.http_status in (429, 503):
        headers.append((b"retry-after", WaitBound.retry_after_header(exc).encode()))
    if close:
        headers.append((b"connection", b"close"))
    await send({"type": "http.response.start", "status": fault.http_status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


class EarlyRefusal:
    """429 from a scoring request's headers when the server is at capacity, before its body is read.

    Refusing in `_guard` first read the whole body through the ASGI stack (so the connection would
    not be reset) and went through FastAPI's routing and dependencies: under 4x overload that was
    most of what the event loop did, and the accepted requests' bodies waited behind it
    (docs/server.md, "Overload bounded in time"). Here the refusal is a few microseconds and the
    body is never handed to Python: uvicorn keeps the connection and its parser skips the rest of
    the body as it arrives (a response sent before the body was read), so nothing is reset and the
    client's next request on the same connection is read as usual.

    It refuses only what `_guard` would refuse by admission, and in the same order: a request with
    a wrong key or a malformed deadline header goes on to be answered 401 / 400 as before.
    """

    def __init__(self, app: ASGIApp, runtime: Runtime):
        self.app = app
        self.runtime = runtime

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if (
            scope["type"] == "http"
            and scope.get("method") == "POST"
            and scope.get("path") in BODIES
            and self.runtime.at_capacity()
        ):
            headers = Headers(scope=scope)
            if self._refusable(headers):
                try:
                    self.runtime.refuse()
                except QueueFull as exc:
                    close = "100-continue" in headers.get("expect", "").lower()
                    await _send_fault(send, exc, close=close)
                return
        await self.app(scope, receive, send)

    def _refusable(self, headers: Headers) -> bool:
        """What `_guard` checks before admission passes: a valid key (when keys are on) and a valid deadline."""
        rt = self.runtime
        if rt.keys.enabled and not rt.keys.valid_all(
            ApiKeys.from_headers(headers.get("authorization"), headers.get("x-api-key"))
        ):
            return False
        try:
            _client_timeout_s(headers.get(TIMEOUT_HEADER))
        except BadHeader:
            return False
        return True


class RequestMetrics:
    """Counts and millisecond latency per route and status (routes outside the API count as 'other').

    Also holds the runtime's collector gate around each request with a body (service/api/collector.py).
    """

    def __init__(self, app: ASGIApp, runtime: Runtime):
        self.app = app
        self.runtime = runtime

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        status = 500

        async def send_status(msg: Message) -> None:
            nonlocal status
            if msg["type"] == "http.response.start":
                status = msg["status"]
            await send(msg)

        path = scope.get("path", "")
        try:
            if path in BODIES:
                keep: list[object] = []
                scope[KEEP_KEY] = keep
                with self.runtime.gate.held():
                    try:
                        await self.app(scope, receive, send_status)
                    finally:
                        # The parsed body dies here, after its answer went out (freeing it takes a
                        # while: docs/server.md, Measurements), and inside the gate, so no collection
                        # scans it on the way.
                        keep.clear()
            else:
                await self.app(scope, receive, send_status)
        finally:
            route = path if path in ROUTES else "other"
            self.runtime.metrics.observe("rest", route, status, (time.perf_counter() - t0) * 1e3)


# ----------------------------------------------------------------------------- dependencies


# Every dependency is `async def`: FastAPI runs a plain `def` one on a worker thread, a thread hop per
# dependency per request, which a busy inference worker holding the GIL makes costly (docs/server.md,
# Measurements).
async def _runtime(request: Request) -> Runtime:
    rt: Runtime = request.app.state.runtime
    return rt


RuntimeDep = Annotated[Runtime, Depends(_runtime)]
_bearer = HTTPBearer(auto_error=False, description="an API key as a bearer token")
_api_key = APIKeyHeader(name="X-API-Key", auto_error=False, description="an API key")


def _check_key(rt: Runtime, request: Request) -> None:
    """401 unless auth is off or the request has a valid key (X-API-Key or Authorization: Bearer) and no wrong one."""
    if rt.keys.enabled:
        headers = request.headers
        if not rt.keys.valid_all(ApiKeys.from_headers(headers.get("authorization"), headers.get("x-api-key"))):
            raise Unauthenticated()


async def _authorize(
    request: Request,
    rt: RuntimeDep,
    # Declared for the OpenAPI document's security schemes; `_check_key` reads the same headers.
    _bearer_: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
    _api_key_: Annotated[str | None, Depends(_api_key)],
) -> None:
    _check_key(rt, request)


Authorized = Annotated[None, Depends(_authorize)]


TIMEOUT_HEADER = "x-request-timeout-ms"
# A deadline under a millisecond cannot be met by any route (the transport alone takes longer), so it is
# a malformed header, refused before the body is read, not a 504 after the server tried.
MIN_TIMEOUT_MS = 1.0


def _client_timeout_s(value: str | None) -> float | None:
    if value is None:
        return None
    try:
        ms = float(value)
    except ValueError:
        ms = float("nan")
    if not math.isfinite(ms) or ms < MIN_TIMEOUT_MS:
        raise BadHeader(
            TIMEOUT_HEADER, f"must be a number of milliseconds of at least {MIN_TIMEOUT_MS:g}, got {value!r}"
        )
    return ms / 1e3


async def _guard(request: Request) -> AsyncIterator[float | None]:
    """What every scoring route checks before its body: the API key, the client's deadline, admission.

    One dependency where three were (plus the two security schemes): each FastAPI dependency has a
    per-request cost that is a sizeable share of the transport's budget (docs/server.md,
    Measurements). The OpenAPI document still declares the schemes and the header (`_openapi`).
    Admission is declared before the body, so an overloaded server refuses before it parses.
    """
    rt: Runtime = request.app.state.runtime
    _check_key(rt, request)
    timeout = _client_timeout_s(request.headers.get(TIMEOUT_HEADER))
    if rt.at_capacity():
        # Read (not parse) the body before refusing: closing with unread bytes makes the kernel reset the
        # connection, and the client would lose the 429. Reading is cheap next to parsing.
        async for _ in request.stream():
            pass
        rt.refuse()  # even if a slot freed meanwhile: the body is gone, this request cannot be served
    with rt.admission():
        yield timeout


# The client's deadline in seconds (None: the server's default), once the key is checked and the request admitted.
Guarded = Annotated[float | None, Depends(_guard)]

B = TypeVar("B", bound=BaseModel)


def _parse(model: type[B], raw: bytes) -> B:
    # pydantic's own JSON parser: faster than json.loads + validate, and a NaN or Infinity literal
    # fails validation naming its field; malformed JSON is a 422 on the field "body".
    return model.model_validate_json(raw)


def _body(model: type[B]) -> Callable[[Request], Awaitable[B]]:
    async def parse(request: Request) -> B:
        raw = await request.body()
        rt: Runtime = request.app.state.runtime
        headers = request.headers
        header_length = headers.get(binary.HEADER_LENGTH)
        if binary.is_binary(headers.get("content-type"), header_length):
            # The binary form: a JSON header, then its raw tensors' bytes (service/contract/binary.py).
            body = await rt.convert(binary.parse, len(raw), model, raw, header_length)
        else:
            body = await rt.convert(_parse, len(raw), model, raw)
        request.scope.get(KEEP_KEY, []).append(body)  # see RequestMetrics
        return body

    return parse


PoraBody = Annotated[PoraRequest, Depends(_body(PoraRequest))]
SurrogatesBody = Annotated[SurrogatesRequest, Depends(_body(SurrogatesRequest))]
HeatmapsBody = Annotated[HeatmapsRequest, Depends(_body(HeatmapsRequest))]
EncodeBody = Annotated[EncodeRequest, Depends(_body(EncodeRequest))]
BODIES: dict[str, type[BaseModel]] = {
    "/pora": PoraRequest,
    "/surrogates": SurrogatesRequest,
    "/heatmaps": HeatmapsRequest,
    "/encode": EncodeRequest,
}


TIMEOUT_PARAMETER: dict[str, Any] = {
    "name": TIMEOUT_HEADER,
    "in": "header",
    "required": False,
    "schema": {"type": "number", "minimum": MIN_TIMEOUT_MS},
    "description": "this request's deadline in ms (at most the server's default; under 1 ms: 400)",
}


def _openapi(app: FastAPI, auth: bool) -> Callable[[], dict[str, Any]]:
    """FastAPI's document plus what the routes read themselves: the bodies (`_body`), key and deadline (`_guard`).

    Security is declared only when the server has keys (`auth`): a document that asks for a key the
    server never checks is a broken promise (a client, or schemathesis, sends a wrong one and is served).
    """

    def build() -> dict[str, Any]:
        if app.openapi_schema is None:
            doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
            comps = doc.setdefault("components", {}).setdefault("schemas", {})
            for path, model in BODIES.items():
                js = model.model_json_schema(ref_template="#/components/schemas/{model}")
                for name, sub in js.pop("$defs", {}).items():
                    comps.setdefault(name, sub)
                comps[model.__name__] = js
                ref = {"$ref": f"#/components/schemas/{model.__name__}"}
                op = doc["paths"][path]["post"]
                op["requestBody"] = {"required": True, "content": {"application/json": {"schema": ref}}}
                # What `_guard` reads by hand, declared as FastAPI would declare its own dependencies.
                op["security"] = [{"HTTPBearer": []}, {"APIKeyHeader": []}]
                op["parameters"] = [TIMEOUT_PARAMETER, *op.get("parameters", [])]
            if not auth:
                doc["components"].pop("securitySchemes", None)
                for ops in doc["paths"].values():
                    for op in ops.values():
                        op.pop("security", None)
                        op.get("responses", {}).pop("401", None)
            app.openapi_schema = doc
        return app.openapi_schema

    return build


def _json(model: Any) -> bytes:
    data: bytes = model.model_dump_json().encode()
    return data


def _binary(resp: HeatmapsResponse) -> tuple[bytes, dict[str, str]]:
    body, headers = binary.pack(resp.model_dump_json(exclude_none=True).encode(), resp.raw_bytes())
    del headers["content-type"]  # the Response's media type
    return body, headers


def _wants_png(accept: str | None) -> bool:
    return accept is not None and "image/png" in accept and "application/json" not in accept


# ----------------------------------------------------------------------------- the app


def create_app(rt: Runtime) -> FastAPI:
    app = FastAPI(
        title="PORA risk service",
        version="1",
        description="Occupancy heatmaps, PORA risk scores and surrogate safety metrics (TTC-1, TTC-2, density).",
    )
    app.state.runtime = rt
    app.openapi = _openapi(app, rt.keys.enabled)  # type: ignore[method-assign]
    app.add_middleware(BodyLimit, max_bytes=rt.limits.max_body_bytes)
    # Inside the metrics (a refusal is counted and timed like any answer), outside everything that reads a body.
    app.add_middleware(EarlyRefusal, runtime=rt)
    app.add_middleware(RequestMetrics, runtime=rt)

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        fault = request_validation_fault(exc.errors())
        return JSONResponse(fault.body.model_dump(), status_code=fault.http_status)

    @app.exception_handler(Unauthenticated)
    async def _unauthenticated(request: Request, exc: Unauthenticated) -> JSONResponse:
        body = ErrorBody(
            code="unauthenticated", message="a valid API key is required (Authorization: Bearer or X-API-Key)"
        )
        return JSONResponse(body.model_dump(), status_code=401, headers={"WWW-Authenticate": "Bearer"})

    async def _fault(request: Request, exc: Exception) -> JSONResponse:
        fault = fault_for(exc)
        if isinstance(exc, BadHeader | binary.BinaryFormError):
            fault = replace(fault, http_status=400)
        headers = {"Retry-After": WaitBound.retry_after_header(exc)} if fault.http_status in (429, 503) else None
        return JSONResponse(fault.body.model_dump(), status_code=fault.http_status, headers=headers)

    # Each expected refusal by class; anything else stays a logged 500.
    for cls in (RequestError, ValidationError, EncoderUnavailable, QueueFull, DeadlineExceeded, ShuttingDown):
        app.add_exception_handler(cls, _fault)

    @app.post("/pora", response_model=PoraResponse, responses=_ERRORS)
    async def pora(rt: RuntimeDep, timeout: Guarded, body: PoraBody) -> Response:
        """Score candidate trajectories with PORA (scene or precomputed heatmaps).

        The body may also come in the binary form: Content-Type application/octet-stream, a JSON header of
        `Inference-Header-Content-Length` bytes (this body, its raw tensors without `data`: blocks with
        `encoding` raw-f64, heatmaps with raw-f32 or raw-f16), then their values as raw little-endian bytes,
        one after another in the order `scene.tracks_block`, `heatmaps`, `candidates_block`.
        """
        return Response(await rt.execute(body, _json, timeout), media_type="application/json")

    @app.post("/surrogates", response_model=SurrogatesResponse, responses=_ERRORS)
    async def surrogates(rt: RuntimeDep, timeout: Guarded, body: SurrogatesBody) -> Response:
        """TTC-1, TTC-2 and density per candidate, with explicit statuses."""
        return Response(await rt.execute(body, _json, timeout), media_type="application/json")

    @app.post(
        "/heatmaps",
        response_model=HeatmapsResponse,
        responses={
            **_ERRORS,
            200: {
                "content": {"image/png": {}, binary.CONTENT_TYPE: {}},
                "description": "JSON; with `encoding` raw-f32 or raw-f16 the binary form (a JSON header of "
                "`Inference-Header-Content-Length` bytes, then the raw little-endian values); a PNG with "
                "Accept: image/png",
            },
        },
    )
    async def heatmaps(
        rt: RuntimeDep, timeout: Guarded, body: HeatmapsBody, accept: Annotated[str | None, Header()] = None
    ) -> Response:
        """Predict the K occupancy heatmaps of a scene (JSON heatmap set, the binary form, or a picture)."""
        if not _wants_png(accept):
            if body.encoding in RAW_ENCODINGS:
                content, headers = await rt.execute(body, _binary, timeout)
                return Response(content, headers=headers, media_type=binary.CONTENT_TYPE)
            return Response(await rt.execute(body, _json, timeout), media_type="application/json")

        def picture(resp: HeatmapsResponse) -> bytes:
            grid = GridSpec.of_set(resp)
            title = f"{resp.model.name if resp.model else ''}: {body.scene.scene_id or ''}"
            return heatmaps_png(resp.array(), grid, resp.times_s, body.scene, body.candidates, title=title)

        return Response(await rt.execute(body, picture, timeout), media_type="image/png")

    @app.post("/encode", response_model=EncodeResponse, responses=_ERRORS)
    async def encode(rt: RuntimeDep, timeout: Guarded, body: EncodeBody) -> Response:
        """The encoder's latent for a scene (409 while the loaded predictor has none)."""
        return Response(await rt.execute(body, _json, timeout), media_type="application/json")

    @app.get("/healthz")
    async def healthz() -> dict[str, str]:
        """Live: the process answers."""
        return {"status": "ok"}

    @app.get("/readyz", responses={503: {"description": "not ready (warming up or shutting down)"}})
    async def readyz(rt: RuntimeDep) -> JSONResponse:
        """Ready once the model is loaded and a warm-up pass succeeded; 503 again while shutting down."""
        if rt.ready:
            return JSONResponse({"status": "ready"})
        return JSONResponse({"status": "not ready"}, status_code=503)

    @app.get("/models", response_model=ModelsResponse, responses={401: _ERRORS[401]})
    async def models(rt: RuntimeDep, _: Authorized) -> ModelsResponse:
        """The loaded model: name, version, where it came from, manifest metrics, calibrated parameters."""
        return rt.loaded.describe()

    @app.get("/metrics", responses={200: {"content": {"text/plain": {}}}, 401: _ERRORS[401]})
    async def metrics(rt: RuntimeDep, _: Authorized) -> Response:
        """Prometheus text format."""
        return Response(rt.metrics.render(), media_type="text/plain; version=0.0.4")

    return app
