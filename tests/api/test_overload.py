"""Overload on a real server on loopback: refusals come from the headers alone, and nothing admitted is lost.

The requests here are sent by hand over sockets so the tests can hold a request's body back: an
admitted request whose body is still on its way stays in flight for as long as the test wants,
which fills the server to its bound without any timing, and a refusal that arrives while the
refused request's own body is still unsent is one that did not wait for it.
"""

from __future__ import annotations

import json
import select
import socket
import threading
import time
from typing import Any

import grpc
import pytest

from service.api.server import BackgroundServer
from service.contract.grpc_stubs import pora_pb2 as pb
from service.contract.grpc_stubs import pora_pb2_grpc
from tests.api.bodies import pora_body
from tests.api.protobodies import to_message

PATIENCE_S = 60.0  # how long a read may block before the test fails (a hang, not a speed limit)


class _Conn:
    """One HTTP/1.1 connection driven by hand: write any part of a request, read whole answers."""

    def __init__(self, port: int):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=PATIENCE_S)
        self.buf = b""

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def answered(self) -> bool:
        """Whether some answer (or the end of the connection) is waiting to be read."""
        return bool(self.buf) or bool(select.select([self.sock], [], [], 0)[0])

    def _more(self) -> bytes:
        data = self.sock.recv(65536)
        self.buf += data
        return data

    def response(self) -> tuple[int, dict[str, str], Any]:
        while b"\r\n\r\n" not in self.buf:
            if not self._more():
                raise ConnectionError("closed before an answer")
        head, self.buf = self.buf.split(b"\r\n\r\n", 1)
        lines = head.decode().split("\r\n")
        headers = {k.lower(): v.strip() for k, v in (line.split(":", 1) for line in lines[1:])}
        length = int(headers["content-length"])
        while len(self.buf) < length:
            if not self._more():
                raise ConnectionError("closed in the middle of an answer")
        body, self.buf = self.buf[:length], self.buf[length:]
        return int(lines[0].split()[1]), headers, json.loads(body)

    def closed_by_server(self) -> bool:
        return not self.buf and self._more() == b""

    def close(self) -> None:
        self.sock.close()


def _split_request(body: dict[str, Any], extra: str = "") -> tuple[bytes, bytes]:
    """A POST /pora cut in two: the headers with the first half of the body, and the rest."""
    raw = json.dumps(body).encode()
    head = f"POST /pora HTTP/1.1\r\nhost: t\r\ncontent-type: application/json\r\ncontent-length: {len(raw)}\r\n"
    head += f"{extra}\r\n"
    cut = len(raw) // 2
    return head.encode() + raw[:cut], raw[cut:]


def _wait_until(condition: Any) -> None:
    stop = time.monotonic() + PATIENCE_S
    while not condition():
        if time.monotonic() > stop:
            raise AssertionError("the server did not get there")
        time.sleep(0.005)


def _hold(srv: BackgroundServer, conns: list[_Conn], body: dict[str, Any]) -> list[bytes]:
    """Send each connection a request with half its body, one at a time, until it is admitted or refused."""
    assert srv.runtime is not None
    rests = []
    for conn in conns:
        before = srv.runtime.in_flight
        first, rest = _split_request(body)
        conn.send(first)
        _wait_until(lambda c=conn, n=before: srv.runtime.in_flight > n or c.answered())  # type: ignore[union-attr]
        rests.append(rest)
    return rests


def test_a_refusal_needs_only_the_headers_and_the_connection_serves_on(make_server) -> None:
    # The length bound alone, two in flight at most (one queued, one running).
    srv = make_server(queue_size=1, max_batch=1, queue_wait_factor=0)
    assert srv.runtime.max_in_flight == 2
    body = pora_body(3)
    held = [_Conn(srv.ports.http) for _ in range(2)]
    rests = _hold(srv, held, body)
    assert srv.runtime.in_flight == 2 and not any(c.answered() for c in held)  # both admitted, both waiting
    probe = _Conn(srv.ports.http)
    first, rest = _split_request(body)
    probe.send(first)
    status, headers, err = probe.response()  # its body is half unsent: refused from the headers
    assert status == 429 and int(headers["retry-after"]) >= 1 and err["code"], (status, headers, err)
    assert headers.get("connection") != "close"
    for conn, r in zip(held, rests, strict=True):  # the admitted ones get their bodies and are answered in full
        conn.send(r)
        status, _, answer = conn.response()
        assert status == 200 and len(answer["results"]) == 3, answer
    # The refused request's connection is still good: the rest of its body is skipped, the next request served.
    _wait_until(lambda: srv.runtime.in_flight == 0)
    probe.send(rest)
    raw = json.dumps(pora_body(2, request_id="after")).encode()
    probe.send(
        b"POST /pora HTTP/1.1\r\nhost: t\r\ncontent-type: application/json\r\n"
        + f"content-length: {len(raw)}\r\n\r\n".encode()
        + raw
    )
    status, _, answer = probe.response()
    assert status == 200 and answer["request_id"] == "after" and len(answer["results"]) == 2, answer
    for c in (*held, probe):
        c.close()


def test_expect_100_continue_is_refused_without_the_body_and_the_connection_closed(make_server) -> None:
    srv = make_server(queue_size=1, max_batch=1, queue_wait_factor=0)
    held = [_Conn(srv.ports.http) for _ in range(2)]
    rests = _hold(srv, held, pora_body(3))
    probe = _Conn(srv.ports.http)
    first, _ = _split_request(pora_body(3), extra="expect: 100-continue\r\n")
    probe.send(first.split(b"\r\n\r\n")[0] + b"\r\n\r\n")  # the headers only, as a client waiting for 100 does
    status, headers, _ = probe.response()
    # A client told its answer before 100 Continue may not send the body: the connection cannot go on.
    assert status == 429 and headers["connection"] == "close" and int(headers["retry-after"]) >= 1
    assert probe.closed_by_server()
    for conn, r in zip(held, rests, strict=True):
        conn.send(r)
        assert conn.response()[0] == 200
    for c in (*held, probe):
        c.close()


def test_a_burst_over_the_wait_bound_refuses_the_rest_at_once_and_answers_all_it_admits(make_server) -> None:
    """Default settings (the wait bound on): a burst of requests whose bodies are held back. Those over the
    bound are refused while their bodies are still unsent (429, Retry-After), the admitted ones are all
    answered in full once their bodies arrive, and nothing gets any other answer."""
    srv = make_server()
    rt = srv.runtime
    assert rt.wait.enabled and rt.wait.service_s is not None
    body = pora_body(4)
    conns = [_Conn(srv.ports.http) for _ in range(8)]
    rests = _hold(srv, conns, body)
    refused = [c for c in conns if c.answered()]
    admitted = [c for c in conns if not c.answered()]
    # Admitted while the expected wait, in flight x service time / workers, is within the factor's service times
    # (nothing is being computed while the bodies are held, so no running request is credited).
    expected = int(rt.wait.factor * rt.settings.workers) + 1
    assert len(admitted) == expected and rt.in_flight == expected, (len(admitted), expected)
    for c in refused:  # before their bodies were sent
        status, headers, err = c.response()
        assert status == 429 and int(headers["retry-after"]) >= 1 and "overloaded" in err["message"], err
    for c, r in zip(conns, rests, strict=True):
        if c in admitted:
            c.send(r)
    for c in admitted:
        status, _, answer = c.response()
        assert status == 200 and len(answer["results"]) == 4, answer
    for c in conns:
        c.close()


def test_grpc_refuses_from_the_metadata_without_parsing_the_message(make_server) -> None:
    """At capacity (held by REST requests: admission is per process, across transports), a unary call is
    refused RESOURCE_EXHAUSTED with retry-after before its message is parsed: bytes that are no message at all
    get the refusal. Once there is room again the same bytes reach the parser and fail there."""
    srv = make_server(queue_size=1, max_batch=1, queue_wait_factor=0)
    held = [_Conn(srv.ports.http) for _ in range(2)]
    rests = _hold(srv, held, pora_body(3))
    garbage = b"\xff\xff\xff\xff not a protobuf message"
    with grpc.insecure_channel(srv.ports.grpc_target) as ch:
        raw_call = ch.unary_unary("/pora.v1.PoraService/ScorePora")  # bytes in, bytes out: nothing serialised
        with pytest.raises(grpc.RpcError) as refused:
            raw_call(garbage, timeout=PATIENCE_S)
        assert refused.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED, refused.value
        assert int(dict(refused.value.trailing_metadata() or ())["retry-after"]) >= 1
        stub = pora_pb2_grpc.PoraServiceStub(ch)
        with pytest.raises(grpc.RpcError) as well_formed:
            stub.ScorePora(to_message(pora_body(2), pb.PoraRequest), timeout=PATIENCE_S)
        assert well_formed.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        for conn, r in zip(held, rests, strict=True):
            conn.send(r)
            assert conn.response()[0] == 200
        _wait_until(lambda: srv.runtime.in_flight == 0)
        with pytest.raises(grpc.RpcError) as parsed:
            raw_call(garbage, timeout=PATIENCE_S)
        assert parsed.value.code() != grpc.StatusCode.RESOURCE_EXHAUSTED, parsed.value  # it got to the parser
        assert len(stub.ScorePora(to_message(pora_body(2), pb.PoraRequest), timeout=PATIENCE_S).results) == 2
    for c in held:
        c.close()


def test_the_core_says_how_long_the_work_in_hand_has_run(make_server) -> None:
    """What the wait bound credits: the running batch's time so far, capped, and nothing once the worker is idle."""
    srv = make_server()
    core = srv.runtime.core
    # The warm-up's batch lets go of the worker just after its answer is out.
    _wait_until(lambda: core.running_elapsed_s(10.0) == 0.0)
    release = threading.Event()
    job = core.submit(lambda share: release.wait(PATIENCE_S), None, PATIENCE_S)
    _wait_until(lambda: core.running_elapsed_s(10.0) > 0.0)  # running on the worker now
    _wait_until(lambda: core.running_elapsed_s(1e-3) == 1e-3)  # credited up to the cap, never beyond
    release.set()
    assert job.future.result(PATIENCE_S) is True
    _wait_until(lambda: core.running_elapsed_s(10.0) == 0.0)
