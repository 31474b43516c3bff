"""A saturated queue refuses at once (429 / RESOURCE_EXHAUSTED) while accepted requests complete;
per-request deadlines answer 504 / DEADLINE_EXCEEDED; concurrent requests share batched model calls."""

from __future__ import annotations

import asyncio
import re
import time

import grpc
import httpx
import numpy as np
import pytest

from service.contract.grpc_stubs import pora_pb2 as pb
from service.contract.grpc_stubs import pora_pb2_grpc
from tests.api.bodies import pora_body, slow_pora_body, small_scene
from tests.api.protobodies import to_message
from tests.float_bounds import as_float64, modelled_rounding_std, paths_tolerance


async def _burst(url: str, n: int, body: dict, headers: dict | None = None) -> list[tuple[int, float]]:
    async with httpx.AsyncClient(base_url=url, timeout=60) as c:

        async def one() -> tuple[int, float]:
            t0 = time.perf_counter()
            r = await c.post("/pora", json=body, headers=headers)
            return r.status_code, time.perf_counter() - t0

        return await asyncio.gather(*[one() for _ in range(n)])


def test_full_queue_answers_429_at_once_and_accepted_ones_complete(make_server) -> None:
    srv = make_server(queue_size=2, max_batch=1, queue_wait_factor=0)  # the length bound alone
    body = slow_pora_body()
    results = asyncio.run(_burst(srv.ports.http_url, 20, body))
    codes = [c for c, _ in results]
    assert set(codes) <= {200, 429}, codes
    assert codes.count(429) >= 3 and codes.count(200) >= 3, codes
    slowest_refusal = max(t for c, t in results if c == 429)
    slowest_answer = max(t for c, t in results if c == 200)
    assert slowest_refusal < slowest_answer, results  # refused without waiting for the backlog
    # gRPC: the same queue answers RESOURCE_EXHAUSTED
    msg = to_message(body, pb.PoraRequest)
    with grpc.insecure_channel(srv.ports.grpc_target) as ch:
        stub = pora_pb2_grpc.PoraServiceStub(ch)
        futures = [stub.ScorePora.future(msg, timeout=60) for _ in range(10)]
        codes_g = []
        for f in futures:
            try:
                f.result()
                codes_g.append(grpc.StatusCode.OK)
            except grpc.RpcError as exc:
                codes_g.append(exc.code())
    assert set(codes_g) <= {grpc.StatusCode.OK, grpc.StatusCode.RESOURCE_EXHAUSTED}, codes_g
    assert grpc.StatusCode.RESOURCE_EXHAUSTED in codes_g and grpc.StatusCode.OK in codes_g
    metrics = httpx.get(f"{srv.ports.http_url}/metrics").text
    assert re.search(r'pora_rejected_total\{reason="queue_full"\} [1-9]', metrics)
    assert httpx.post(f"{srv.ports.http_url}/pora", json=pora_body(1)).status_code == 200


async def _until(cond, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, "condition not reached"
        await asyncio.sleep(0.005)


def test_deadlines_504_and_deadline_exceeded(make_server) -> None:
    srv = make_server(max_batch=1, queue_wait_factor=0)  # queued past their deadline: the wait bound off
    slow = slow_pora_body()

    async def go() -> list[int]:
        async with httpx.AsyncClient(base_url=srv.ports.http_url, timeout=60) as c:
            busy = [asyncio.create_task(c.post("/pora", json=slow)) for _ in range(3)]
            await _until(lambda: srv.runtime.core.depth >= 2)  # one running, two queued ahead of the next
            late = await c.post("/pora", json=pora_body(1), headers={"x-request-timeout-ms": "50"})
            return [late.status_code] + [(await b).status_code for b in busy]

    codes = asyncio.run(go())
    assert codes[0] == 504 and codes[1:] == [200, 200, 200], codes
    with grpc.insecure_channel(srv.ports.grpc_target) as ch:
        stub = pora_pb2_grpc.PoraServiceStub(ch)
        # Converted once, before any is sent: converting here per call took longer than the server needs to
        # answer one, so the queue never held two.
        slow_msg = to_message(slow, pb.PoraRequest)
        busy = [stub.ScorePora.future(slow_msg, timeout=60) for _ in range(3)]
        asyncio.run(_until(lambda: srv.runtime.core.depth >= 2))
        with pytest.raises(grpc.RpcError) as err:
            stub.ScorePora(to_message(pora_body(1), pb.PoraRequest), timeout=0.05)
        assert err.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
        assert all(f.result().results for f in busy)
    metrics = httpx.get(f"{srv.ports.http_url}/metrics").text
    assert re.search(r'pora_rejected_total\{reason="deadline"\} [1-9]', metrics)


def _batch_sizes(url: str) -> tuple[float, float]:
    """(batches of one job, all batches) from the server's batch-size histogram."""
    metrics = httpx.get(f"{url}/metrics").text
    one = float(re.search(r'pora_batch_size_bucket\{le="1.0"\} (\S+)', metrics).group(1))
    total = float(re.search(r"pora_batch_size_count (\S+)", metrics).group(1))
    return one, total


def test_concurrent_requests_are_batched(make_server) -> None:
    srv = make_server(max_batch=8, max_wait_ms=20, queue_wait_factor=0)  # all in flight at once to batch
    results = asyncio.run(_burst(srv.ports.http_url, 16, pora_body(2)))
    assert all(c == 200 for c, _ in results)
    # Some batch held more than one job: the +Inf bucket exceeds the "le=1" bucket.
    one, total = _batch_sizes(srv.ports.http_url)
    assert total < 17 and one < total


def test_concurrent_encodes_are_batched_and_give_each_scene_its_own_latent(make_server) -> None:
    srv = make_server(model="production", max_batch=8, max_wait_ms=20, queue_wait_factor=0)
    url = srv.ports.http_url
    scenes = [small_scene(n_others=k) for k in (1, 2, 3, 4)]
    alone = [httpx.post(f"{url}/encode", json={"scene": sc}, timeout=60).json()["latent"] for sc in scenes]
    one_before, total_before = _batch_sizes(url)

    async def burst() -> list[httpx.Response]:
        async with httpx.AsyncClient(base_url=url, timeout=60) as c:
            return await asyncio.gather(*[c.post("/encode", json={"scene": scenes[i % 4]}) for i in range(16)])

    answers = asyncio.run(burst())
    assert all(r.status_code == 200 for r in answers)
    one, total = _batch_sizes(url)
    assert total - total_before < 16 and one - one_before < total - total_before  # some batch held several
    tolerance = [_latent_tolerance(sc) for sc in scenes]
    for i, r in enumerate(answers):  # batch-mates do not mix: each answer is its own scene's latent
        got, want = np.asarray(r.json()["latent"]), np.asarray(alone[i % 4])
        assert got.shape == want.shape
        # Alone and in a batch differ by float32 rounding only; another scene's latent would not.
        assert bool((np.abs(got - want) <= tolerance[i % 4]).all())
        if i % 4:
            assert bool((np.abs(np.asarray(alone[0]) - want) > tolerance[i % 4]).any())


def test_without_batching_concurrent_answers_are_the_lone_answer_to_the_bit(make_server) -> None:
    """`--max-batch 1` is the batch-invariant mode: every request its own forward pass, so what else is in flight
    cannot change an answer's rounding (with batching, concurrent latents differ in float32's last bits)."""
    srv = make_server(model="production", max_batch=1, queue_wait_factor=0)
    url = srv.ports.http_url
    scenes = [small_scene(n_others=k) for k in (1, 3)]
    alone = [httpx.post(f"{url}/encode", json={"scene": sc}, timeout=60).json()["latent"] for sc in scenes]

    async def burst() -> list[httpx.Response]:
        async with httpx.AsyncClient(base_url=url, timeout=60) as c:
            return await asyncio.gather(*[c.post("/encode", json={"scene": scenes[i % 2]}) for i in range(16)])

    answers = asyncio.run(burst())
    assert all(r.status_code == 200 for r in answers)
    assert all(r.json()["latent"] == alone[i % 2] for i, r in enumerate(answers))
    one, total = _batch_sizes(url)
    assert one == total  # no model call held more than one request


def _latent_tolerance(scene: dict) -> np.ndarray:  # type: ignore[type-arg]
    """The served encoder's float32 rounding on this scene's latent, as modelled in tests/float_bounds.py
    (the server's batch changes only the order of the encoder's sums)."""
    from service.contract.schemas import Scene
    from service.occupancy.features import scene_features
    from service.occupancy.stored import load_predictor

    pred = load_predictor("production")
    inputs = as_float64(pred._tensors([scene_features(Scene.model_validate(scene), pred.cfg.features)]))
    _, (std,) = modelled_rounding_std(pred.net, lambda net: [net.latents(inputs)[1]])
    return paths_tolerance(std**2).numpy()[0]
