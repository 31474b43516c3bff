"""Real servers on loopback: uvicorn and grpc.aio on free ports, in this process (one thread each)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import grpc
import httpx
import pytest

from service.api.server import BackgroundServer
from service.api.settings import ServerSettings
from service.contract.grpc_stubs import pora_pb2_grpc

ServerFactory = Callable[..., BackgroundServer]


def settings(**kw: Any) -> ServerSettings:
    base: dict[str, Any] = {"http_port": 0, "grpc_port": 0, "model": "kinematic", "threads": 1, "log_level": "warning"}
    base.update(kw)
    return ServerSettings(**base)


@pytest.fixture(scope="session")
def server() -> Iterator[BackgroundServer]:
    with BackgroundServer(settings()) as srv:
        yield srv


@pytest.fixture
def make_server() -> Iterator[ServerFactory]:
    started: list[BackgroundServer] = []

    def make(**kw: Any) -> BackgroundServer:
        srv = BackgroundServer(settings(**kw)).start()
        started.append(srv)
        return srv

    yield make
    for srv in started:
        srv.stop()


@pytest.fixture
def http(server: BackgroundServer) -> Iterator[httpx.Client]:
    assert server.ports is not None
    with httpx.Client(base_url=server.ports.http_url, timeout=30) as client:
        yield client


@pytest.fixture
def stub(server: BackgroundServer) -> Iterator[pora_pb2_grpc.PoraServiceStub]:
    assert server.ports is not None
    with grpc.insecure_channel(server.ports.grpc_target) as channel:
        yield pora_pb2_grpc.PoraServiceStub(channel)
