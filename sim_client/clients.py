"""Clients of the PORA server: REST (httpx, sync and async, mirrored) and gRPC (unary and streaming).

They import only the contract (`service.contract.schemas`, the generated stubs and their
converter `service.contract.proto_convert`), never server internals, so the simulation side
talks to the server over the network only (SPEC section 2).

Retries: connection failures (refused, reset, a server restarting) and 503 / UNAVAILABLE
are retried with exponential backoff and equal jitter up to `retries` times; 429 /
RESOURCE_EXHAUSTED too, since the server refuses at once and asks the client to come back.
Anything else (422, 401, 504, ...) is raised at once as `PoraError` with the status and body.

`PoraClient.start_json` / `post_json` take a body the caller already serialised (the RL
environment builds its scene JSON once and sends it in every request of a decision step)
and split a call into sending and collecting, so the caller can work while the server
computes. They run over the standard library's keep-alive connections (one per request in
flight, TCP_NODELAY; http.client writes the headers, then the body); a first attempt that
fails to connect or is refused with a retryable status continues in the retrying path above.

Several servers: every client takes one address or several (a list, or one string with commas:
`"http://a:8000,http://b:8000"`, so a `--server` flag or a config field carries them as they are)
and sends each call to the next address in turn (round robin). A retry goes to the next address
too, so a replica that is down or refusing costs one attempt, not the call; a stream is opened on
the next address and stays there. This is for replicas without a load balancer in front (docker
compose, several `pora serve` on one host, a headless Kubernetes Service); behind one, give its
single address.
"""

from __future__ import annotations

import asyncio
import http.client
import itertools
import random
import socket
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Generic, Protocol, TypeVar

import grpc
import httpx
from pydantic import BaseModel

from service.contract import binary
from service.contract.grpc_stubs import pora_pb2 as pb
from service.contract.grpc_stubs import pora_pb2_grpc as pb_grpc
from service.contract.proto_convert import from_proto, to_proto
from service.contract.schemas import (
    EncodeRequest,
    EncodeResponse,
    HeatmapsRequest,
    HeatmapsResponse,
    PoraRequest,
    PoraResponse,
    SurrogatesRequest,
    SurrogatesResponse,
    in_block_form,
)

__all__ = [
    "RIDE_OUT_A_RESTART",
    "AsyncPoraClient",
    "Pending",
    "PendingCall",
    "PoraClient",
    "PoraError",
    "PoraGrpcClient",
    "Retry",
    "ScoringClient",
    "StreamResult",
    "addresses",
]

M = TypeVar("M", bound=BaseModel)
M_co = TypeVar("M_co", bound=BaseModel, covariant=True)
E = TypeVar("E")
_RETRY_STATUS = {429, 502, 503}
_RETRY_CODES = {grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.RESOURCE_EXHAUSTED}


class PoraError(Exception):
    """A refused request: HTTP status or gRPC code, and the server's message (and body over REST)."""

    def __init__(self, status: int | str, message: str, body: Any = None):
        super().__init__(f"{status}: {message}")
        self.status = status
        self.message = message
        self.body = body


@dataclass(frozen=True)
class Retry:
    retries: int = 5
    base_s: float = 0.1
    max_s: float = 2.0

    def delay(self, attempt: int) -> float:
        """Exponential backoff with equal jitter (attempt 0 is the first retry): half the step, plus up to the
        other half at random. Full jitter (anything from 0 to the step) made how long `retries` attempts
        ride out a restart a matter of luck: an RL environment's 8 retries gave up within the 3-6 s a
        loaded machine took to restart a server now and then; with equal jitter they wait at least half
        the steps' sum (9.9 s for the environments' Retry(8, 0.25, 4.0)), and refused clients still spread."""
        step = self._step(attempt)
        return step / 2 + random.uniform(0, step / 2)

    def min_total_s(self) -> float:
        """The shortest time all the retries can take: what a caller can count on riding out."""
        return sum(self._step(a) / 2 for a in range(self.retries))

    def _step(self, attempt: int) -> float:
        return min(self.max_s, self.base_s * 2**attempt)


# The retries of clients that must outlast a server restart (the RL environments, a training's batched calls):
# at least 23.9 s of them (`min_total_s`). A restart takes 10 s on a 2-core machine at load 3 (imports, the
# model, the warm-up, a forked process per CPU) and more under CI's load; Retry(8, 0.25, 4.0), at least 9.9 s,
# gave up before the server was back in a fresh-clone CI run (18 Dec 2026).
RIDE_OUT_A_RESTART = Retry(retries=10, base_s=0.25, max_s=8.0)


def addresses(where: str | Sequence[str]) -> list[str]:
    """One address or several: a list, or one string with commas; blanks dropped, order kept."""
    parts = where.split(",") if isinstance(where, str) else list(where)
    out = [a.strip() for a in parts if a.strip()]
    if not out:
        raise ValueError(f"no server address in {where!r}")
    return out


class _RoundRobin(Generic[E]):
    """The next of several endpoints, in turn; `next()` on an itertools.cycle is atomic under the GIL."""

    def __init__(self, items: Sequence[E]):
        self.items = list(items)
        self._cycle = itertools.cycle(self.items)

    def next(self) -> E:
        return next(self._cycle)


def _auth_headers(api_key: str | None) -> dict[str, str]:
    return {"Authorization": f"Bearer {api_key}"} if api_key else {}


def _raise_for(resp: httpx.Response) -> None:
    if resp.status_code < 400:
        return
    try:
        body = resp.json()
        message = body.get("message", resp.text)
    except ValueError:
        body, message = None, resp.text
    raise PoraError(resp.status_code, message, body)


def _error(status: int, content: bytes) -> PoraError:
    """The PoraError of a refused response, as `_raise_for` builds it from an httpx response."""
    text = content.decode("utf-8", "replace")
    try:
        body = httpx.Response(status, content=content).json()
        message = body.get("message", text) if isinstance(body, dict) else text
    except ValueError:
        body, message = None, text
    return PoraError(status, message, body)


def _body(req: BaseModel) -> tuple[bytes, dict[str, str]]:
    """A request's REST body and content type, in its fast form: the scene's tracks and the candidates as
    blocks and heatmaps as raw bytes, in the binary form (a JSON header, then the raw tensors).

    A `HeatmapsRequest` that leaves `encoding` unset asks for raw float32 (the answer in the binary form:
    one frombuffer, no base64); its answer's `array()` is the same, its `data` is None.
    """
    if isinstance(req, HeatmapsRequest) and "encoding" not in req.model_fields_set:
        req = req.model_copy(update={"encoding": "raw-f32"})
    req = in_block_form(req)
    if binary.has_raw(req):
        return binary.raw_request(req)
    return req.model_dump_json(exclude_none=True).encode(), {"content-type": "application/json"}


def _answer(model: type[M], content: bytes, content_type: str | None, header_length: str | None) -> M:
    """An answer body -> its model: JSON, or the binary form (a JSON header, then raw heatmap bytes)."""
    if binary.is_binary(content_type, header_length):
        return binary.parse(model, content, header_length)
    return model.model_validate_json(content)


_CONNECTION_ERRORS = (httpx.ConnectError, httpx.RemoteProtocolError, httpx.ReadError, httpx.WriteError)
# What a stdlib connection raises when the server is gone, restarting or closed an idle keep-alive.
_RAW_ERRORS = (OSError, http.client.HTTPException)


class _Endpoint:
    """One server of a `PoraClient`: its httpx client, and its stdlib keep-alive connections for `start_json`."""

    def __init__(self, base_url: str, headers: dict[str, str], timeout_s: float):
        self.http = httpx.Client(base_url=base_url, headers=headers, timeout=timeout_s)
        url = httpx.URL(base_url)
        self.https = url.scheme == "https"
        self.host = url.host
        self.port = url.port or (443 if self.https else 80)
        self.prefix = url.path.rstrip("/")
        self.timeout_s = timeout_s
        self.idle: list[http.client.HTTPConnection] = []  # keep-alive connections not in use

    def connection(self) -> http.client.HTTPConnection:
        if self.idle:
            return self.idle.pop()
        cls = http.client.HTTPSConnection if self.https else http.client.HTTPConnection
        conn = cls(self.host, self.port, timeout=self.timeout_s)
        conn.connect()
        # Requests are small and answered at once: no Nagle wait for an ACK the server delays.
        conn.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return conn

    def close(self) -> None:
        self.http.close()
        while self.idle:
            self.idle.pop().close()


class PendingCall(Generic[M]):
    """A request sent and not yet collected; `result()` reads the answer (retrying as `PoraClient` does)."""

    def __init__(
        self,
        client: PoraClient,
        endpoint: _Endpoint,
        path: str,
        body: bytes,
        model: type[M],
        conn: http.client.HTTPConnection | None,
        headers: dict[str, str] | None = None,
    ):
        self._client, self._endpoint, self._conn = client, endpoint, conn
        self._path, self._body, self._model = path, body, model
        self._headers = headers or {}  # beyond the JSON ones (the binary form's)

    def result(self) -> M:
        return _answer(self._model, *self._fetch())

    def content(self) -> bytes:
        """The answer's body as the server sent it, unparsed (a broker forwards it as it is)."""
        return self._fetch()[0]

    def _fetch(self) -> tuple[bytes, str | None, str | None]:
        """The answer's body, content type and binary header length (binary.HEADER_LENGTH)."""
        conn, self._conn = self._conn, None
        if conn is not None:
            try:
                resp = conn.getresponse()
                content = resp.read()
            except _RAW_ERRORS:
                conn.close()
            else:
                if resp.status < 400:
                    self._endpoint.idle.append(conn)
                    return content, resp.getheader("content-type"), resp.getheader(binary.HEADER_LENGTH)
                conn.close()
                if resp.status not in _RETRY_STATUS:
                    raise _error(resp.status, content)
        # The first attempt failed or was refused for now: the retrying path takes over.
        headers = {**self._client._json(), **self._headers}
        resp2 = self._client._request("POST", self._path, content=self._body, headers=headers)
        return resp2.content, resp2.headers.get("content-type"), resp2.headers.get(binary.HEADER_LENGTH)


class Pending(Protocol[M_co]):
    """A call sent and not yet collected (`PendingCall`, or a broker's)."""

    def result(self) -> M_co: ...


class ScoringClient(Protocol):
    """What the RL environment needs of a client: `PoraClient`, or one that hands its calls to a
    broker batching several environments' calls (`sim_client.batched_vec_env`)."""

    def start_json(self, path: str, body: bytes, model: type[M]) -> Pending[M]: ...

    def post_json(self, path: str, body: bytes, model: type[M]) -> M: ...

    def flush(self) -> None: ...

    def encode(self, req: EncodeRequest) -> EncodeResponse: ...

    def close(self) -> None: ...


# ----------------------------------------------------------------------------- REST, sync


class PoraClient:
    """Synchronous REST client of one server or several (round robin; see the module's docstring).

    `timeout_s` bounds each attempt; the server also gets it as the deadline.
    """

    def __init__(
        self,
        base_url: str | Sequence[str],
        *,
        api_key: str | None = None,
        timeout_s: float = 30.0,
        retry: Retry | None = None,
    ):
        self.retry = retry or Retry()
        self.timeout_s = timeout_s
        self.urls = addresses(base_url)
        self._endpoints = _RoundRobin([_Endpoint(u, _auth_headers(api_key), timeout_s) for u in self.urls])
        self._raw_headers = {**_auth_headers(api_key), **self._json()}

    def close(self) -> None:
        for ep in self._endpoints.items:
            ep.close()

    @property
    def idle_connections(self) -> int:
        """Keep-alive connections of `start_json` waiting for the next call, over all the servers."""
        return sum(len(ep.idle) for ep in self._endpoints.items)

    def start_json(
        self, path: str, body: bytes, model: type[M], headers: dict[str, str] | None = None
    ) -> PendingCall[M]:
        """POST an already serialised JSON body and return at once; collect with `.result()`.

        The answer may be JSON or the binary form (a `/heatmaps` request asking for a raw encoding).
        """
        ep = self._endpoints.next()
        conn: http.client.HTTPConnection | None = None
        try:
            conn = ep.connection()
            conn.request("POST", ep.prefix + path, body=body, headers={**self._raw_headers, **(headers or {})})
        except _RAW_ERRORS:
            if conn is not None:
                conn.close()
            conn = None  # collected through the retrying path
        return PendingCall(self, ep, path, body, model, conn, headers)

    def start_binary(self, path: str, header: bytes, payload: bytes, model: type[M]) -> PendingCall[M]:
        """As `start_json`, in the binary form: a JSON header (its heatmaps with a raw encoding), then their bytes."""
        body, headers = binary.pack(header, payload)
        return self.start_json(path, body, model, headers)

    def post_json(self, path: str, body: bytes, model: type[M]) -> M:
        """POST an already serialised JSON body and wait for the answer."""
        return self.start_json(path, body, model).result()

    def flush(self) -> None:
        """Nothing to do: `start_json` sends at once (a broker's client holds calls until its flush)."""

    def __enter__(self) -> PoraClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _request(self, method: str, path: str, **kw: Any) -> httpx.Response:
        for attempt in range(self.retry.retries + 1):
            try:
                resp = self._endpoints.next().http.request(method, path, **kw)
            except _CONNECTION_ERRORS:
                if attempt == self.retry.retries:
                    raise
            else:
                if resp.status_code not in _RETRY_STATUS or attempt == self.retry.retries:
                    _raise_for(resp)
                    return resp
            time.sleep(self.retry.delay(attempt))
        raise AssertionError("unreachable")

    def _post(self, path: str, body: BaseModel, model: type[M]) -> M:
        # On a kept-alive stdlib connection (`start_json`), falling back to httpx's retrying path on a refusal or a
        # lost connection: httpx's own work was 1.4 ms of client CPU per 32 x 64 block request, http.client's
        # 0.5 ms (docs/server.md, "The event loop and the client").
        content, headers = _body(body)
        return self.start_json(path, content, model, headers).result()

    def _json(self) -> dict[str, str]:
        return {"content-type": "application/json", "x-request-timeout-ms": str(self.timeout_s * 1e3)}

    def pora(self, req: PoraRequest) -> PoraResponse:
        return self._post("/pora", req, PoraResponse)

    def surrogates(self, req: SurrogatesRequest) -> SurrogatesResponse:
        return self._post("/surrogates", req, SurrogatesResponse)

    def heatmaps(self, req: HeatmapsRequest) -> HeatmapsResponse:
        return self._post("/heatmaps", req, HeatmapsResponse)

    def heatmaps_png(self, req: HeatmapsRequest) -> bytes:
        headers = {**self._json(), "accept": "image/png"}
        return self._request(
            "POST", "/heatmaps", content=req.model_dump_json(exclude_none=True), headers=headers
        ).content

    def encode(self, req: EncodeRequest) -> EncodeResponse:
        return self._post("/encode", req, EncodeResponse)

    def models(self) -> dict[str, Any]:
        data: dict[str, Any] = self._request("GET", "/models").json()
        return data

    def not_ready(self) -> list[str]:
        """The addresses whose /readyz does not answer 200."""
        out = []
        for ep in self._endpoints.items:
            try:
                ok = ep.http.get("/readyz").status_code == 200
            except httpx.HTTPError:
                ok = False
            if not ok:
                out.append(str(ep.http.base_url))
        return out

    def ready(self) -> bool:
        """Every server ready (a run started against N replicas means to use all N)."""
        return not self.not_ready()

    def wait_ready(self, timeout_s: float = 60.0, poll_s: float = 0.2) -> None:
        """Block until every server's /readyz answers 200 (e.g. a compose service waiting for the server)."""
        deadline = time.monotonic() + timeout_s
        while waiting := self.not_ready():
            if time.monotonic() > deadline:
                raise TimeoutError(f"the server(s) at {', '.join(waiting)} were not ready within {timeout_s} s")
            time.sleep(poll_s)


# ----------------------------------------------------------------------------- REST, async (mirrors PoraClient)


class AsyncPoraClient:
    """Asynchronous REST client, method for method the same as `PoraClient` (one server or several)."""

    def __init__(
        self,
        base_url: str | Sequence[str],
        *,
        api_key: str | None = None,
        timeout_s: float = 30.0,
        retry: Retry | None = None,
    ):
        self.retry = retry or Retry()
        self.timeout_s = timeout_s
        self.urls = addresses(base_url)
        self._clients = _RoundRobin(
            [httpx.AsyncClient(base_url=u, headers=_auth_headers(api_key), timeout=timeout_s) for u in self.urls]
        )

    async def close(self) -> None:
        for c in self._clients.items:
            await c.aclose()

    async def __aenter__(self) -> AsyncPoraClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def _request(self, method: str, path: str, **kw: Any) -> httpx.Response:
        for attempt in range(self.retry.retries + 1):
            try:
                resp = await self._clients.next().request(method, path, **kw)
            except _CONNECTION_ERRORS:
                if attempt == self.retry.retries:
                    raise
            else:
                if resp.status_code not in _RETRY_STATUS or attempt == self.retry.retries:
                    _raise_for(resp)
                    return resp
            await asyncio.sleep(self.retry.delay(attempt))
        raise AssertionError("unreachable")

    async def _post(self, path: str, body: BaseModel, model: type[M]) -> M:
        content, headers = _body(body)
        resp = await self._request("POST", path, content=content, headers={**self._json(), **headers})
        return _answer(model, resp.content, resp.headers.get("content-type"), resp.headers.get(binary.HEADER_LENGTH))

    def _json(self) -> dict[str, str]:
        return {"content-type": "application/json", "x-request-timeout-ms": str(self.timeout_s * 1e3)}

    async def pora(self, req: PoraRequest) -> PoraResponse:
        return await self._post("/pora", req, PoraResponse)

    async def surrogates(self, req: SurrogatesRequest) -> SurrogatesResponse:
        return await self._post("/surrogates", req, SurrogatesResponse)

    async def heatmaps(self, req: HeatmapsRequest) -> HeatmapsResponse:
        return await self._post("/heatmaps", req, HeatmapsResponse)

    async def heatmaps_png(self, req: HeatmapsRequest) -> bytes:
        headers = {**self._json(), "accept": "image/png"}
        resp = await self._request("POST", "/heatmaps", content=req.model_dump_json(exclude_none=True), headers=headers)
        return resp.content

    async def encode(self, req: EncodeRequest) -> EncodeResponse:
        return await self._post("/encode", req, EncodeResponse)

    async def models(self) -> dict[str, Any]:
        data: dict[str, Any] = (await self._request("GET", "/models")).json()
        return data

    async def not_ready(self) -> list[str]:
        out = []
        for c in self._clients.items:
            try:
                ok = (await c.get("/readyz")).status_code == 200
            except httpx.HTTPError:
                ok = False
            if not ok:
                out.append(str(c.base_url))
        return out

    async def ready(self) -> bool:
        return not await self.not_ready()

    async def wait_ready(self, timeout_s: float = 60.0, poll_s: float = 0.2) -> None:
        deadline = time.monotonic() + timeout_s
        while waiting := await self.not_ready():
            if time.monotonic() > deadline:
                raise TimeoutError(f"the server(s) at {', '.join(waiting)} were not ready within {timeout_s} s")
            await asyncio.sleep(poll_s)


# ----------------------------------------------------------------------------- gRPC


@dataclass(frozen=True)
class StreamResult:
    """One answered planner frame: the response, or the error that frame met; and frames skipped before it."""

    frame_id: int
    response: PoraResponse | None
    error: PoraError | None
    dropped_frame_ids: list[int]


class PoraGrpcClient:
    """Synchronous gRPC client (unary RPCs and the planner stream), over TLS when `root_cert` is given.

    One channel per address, calls in turn (round robin). Each channel also balances over every
    address its name resolves to (`round_robin` policy), so one `dns:///pora-grpc:50051` target
    naming a headless Service spreads calls over its replicas by itself.
    """

    def __init__(
        self,
        target: str | Sequence[str],
        *,
        api_key: str | None = None,
        timeout_s: float = 30.0,
        retry: Retry | None = None,
        root_cert: bytes | None = None,
    ):
        self.retry = retry or Retry()
        self.timeout_s = timeout_s
        self._metadata = (("authorization", f"Bearer {api_key}"),) if api_key else ()
        opts: list[tuple[str, Any]] = [
            ("grpc.max_receive_message_length", 64 * 1024 * 1024),
            ("grpc.lb_policy_name", "round_robin"),
        ]
        self.targets = addresses(target)
        self._channels: list[grpc.Channel] = []
        for t in self.targets:
            if root_cert is not None:
                self._channels.append(grpc.secure_channel(t, grpc.ssl_channel_credentials(root_cert), options=opts))
            else:
                self._channels.append(grpc.insecure_channel(t, options=opts))
        self._stubs = _RoundRobin([pb_grpc.PoraServiceStub(ch) for ch in self._channels])

    @property
    def _stub(self) -> pb_grpc.PoraServiceStub:
        """The next server's stub: each call (and each retry, and each stream) takes the next one."""
        return self._stubs.next()

    def close(self) -> None:
        for ch in self._channels:
            ch.close()

    def __enter__(self) -> PoraGrpcClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _call(self, rpc: str, request: Any) -> Any:
        for attempt in range(self.retry.retries + 1):
            method: Callable[..., Any] = getattr(self._stub, rpc)  # a retry goes to the next server
            try:
                return method(request, timeout=self.timeout_s, metadata=self._metadata, wait_for_ready=False)
            except grpc.RpcError as exc:
                code = exc.code()
                if code not in _RETRY_CODES or attempt == self.retry.retries:
                    raise PoraError(code.name, exc.details() or "") from None
            time.sleep(self.retry.delay(attempt))
        raise AssertionError("unreachable")

    def pora(self, req: PoraRequest) -> PoraResponse:
        return from_proto(self._call("ScorePora", to_proto(in_block_form(req), pb.PoraRequest)), PoraResponse)

    def surrogates(self, req: SurrogatesRequest) -> SurrogatesResponse:
        msg = self._call("ScoreSurrogates", to_proto(in_block_form(req), pb.SurrogatesRequest))
        return from_proto(msg, SurrogatesResponse)

    def heatmaps(self, req: HeatmapsRequest) -> HeatmapsResponse:
        if "encoding" not in req.model_fields_set:  # the fast form: the answer's values as raw bytes
            req = req.model_copy(update={"encoding": "raw-f32"})
        msg = self._call("PredictHeatmaps", to_proto(in_block_form(req), pb.HeatmapsRequest))
        return from_proto(msg, HeatmapsResponse)

    def encode(self, req: EncodeRequest) -> EncodeResponse:
        return from_proto(self._call("Encode", to_proto(in_block_form(req), pb.EncodeRequest)), EncodeResponse)

    def stream(
        self, frames: Iterable[tuple[int, PoraRequest]], *, latest_only: bool = False, timeout_s: float | None = None
    ) -> Iterator[StreamResult]:
        """Send (frame_id, request) frames; yield the answers in frame order as they come.

        Not retried: a stream that breaks has lost its place, so the planner decides (raises PoraError).
        """

        def messages() -> Iterator[pb.StreamFrame]:
            for frame_id, req in frames:
                yield pb.StreamFrame(
                    frame_id=frame_id, request=to_proto(in_block_form(req), pb.PoraRequest), latest_only=latest_only
                )

        try:
            for reply in self._stub.StreamScores(messages(), timeout=timeout_s, metadata=self._metadata):
                dropped = list(reply.dropped_frame_ids)
                if reply.HasField("error"):
                    err = PoraError(reply.error.code, reply.error.message, {"field": reply.error.field})
                    yield StreamResult(reply.frame_id, None, err, dropped)
                else:
                    yield StreamResult(reply.frame_id, from_proto(reply.response, PoraResponse), None, dropped)
        except grpc.RpcError as exc:
            raise PoraError(exc.code().name, exc.details() or "") from None


# ----------------------------------------------------------------------------- smoke check


def main(argv: list[str] | None = None) -> int:
    """`python -m sim_client.clients REQUEST.json`: wait for the server, score over REST and gRPC, compare."""
    import argparse
    import os

    p = argparse.ArgumentParser(prog="python -m sim_client.clients", description=main.__doc__)
    p.add_argument("request", help="a PoraRequest JSON file")
    p.add_argument("--url", default="http://127.0.0.1:8000", help="REST base URL(s), comma-separated")
    p.add_argument("--grpc", default="127.0.0.1:50051", help="gRPC target(s), comma-separated")
    p.add_argument("--wait-s", type=float, default=60.0, help="how long to wait for /readyz")
    args = p.parse_args(argv)
    key = os.environ.get("PORA_API_KEY") or None
    with open(args.request, encoding="utf-8") as f:
        req = PoraRequest.model_validate_json(f.read())
    with PoraClient(args.url, api_key=key) as rest, PoraGrpcClient(args.grpc, api_key=key) as rpc:
        rest.wait_ready(args.wait_s)
        a, b = rest.pora(req), rpc.pora(req)
    same = [r.model_dump() for r in a.results] == [r.model_dump() for r in b.results]
    for r in a.results:
        print(f"{r.id}: score {r.score:.4f} ({r.decision})")
    print(f"best {a.best}; REST and gRPC agree: {same}")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
