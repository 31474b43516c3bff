"""The planner stream: answers in frame order; `latest_only` skips frames that went stale under a slow server."""

from __future__ import annotations

from service.contract.schemas import PoraRequest
from sim_client.clients import PoraGrpcClient
from tests.api.bodies import pora_body, slow_pora_body


def test_stream_in_order_without_latest_only(server) -> None:
    frames = [(i, PoraRequest.model_validate(pora_body(2, request_id=f"f{i}"))) for i in range(1, 9)]
    with PoraGrpcClient(server.ports.grpc_target) as g:
        got = list(g.stream(iter(frames)))
    assert [r.frame_id for r in got] == list(range(1, 9))
    assert [r.response.request_id for r in got] == [f"f{i}" for i in range(1, 9)]
    assert all(r.error is None and not r.dropped_frame_ids for r in got)


def test_latest_only_drops_stale_frames_under_a_slow_server(make_server) -> None:
    srv = make_server(max_batch=1)
    slow = PoraRequest.model_validate(slow_pora_body())
    frames = [(i, slow.model_copy(update={"request_id": f"f{i}"})) for i in range(10)]
    with PoraGrpcClient(srv.ports.grpc_target) as g:
        got = list(g.stream(iter(frames), latest_only=True, timeout_s=120))
    answered = [r.frame_id for r in got]
    dropped = [d for r in got for d in r.dropped_frame_ids]
    assert answered == sorted(answered) and answered[-1] == 9  # in order, and the newest frame is always answered
    assert sorted(answered + dropped) == list(range(10))  # every frame is answered or reported dropped
    assert len(dropped) >= 3, (answered, dropped)
    for r in got:  # each reply reports the frames skipped just before it
        assert all(d < r.frame_id for d in r.dropped_frame_ids)
        assert r.response is not None and r.response.request_id == f"f{r.frame_id}"
