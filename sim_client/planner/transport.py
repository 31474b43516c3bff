"""The planner's line to the server over gRPC: one decision's scores within a deadline.

PORA goes over `StreamScores` with `latest_only`, as a planner would: each decision is a frame,
the answer is awaited until the cycle's deadline, and a frame answered after it (or dropped by
the server because a newer one was waiting) is a miss; its late answer is read and discarded.
TTC-1, TTC-2 and density go over unary `ScoreSurrogates` with the same deadline as a gRPC
timeout. The conflict measurement (TTC-2 of the plan the AV follows) is a separate unary call
that runs while SUMO steps, the same for every metric and for SUMO's own driver.

Only the contract is imported (generated stubs, the proto converter and the schemas).
"""

from __future__ import annotations

import itertools
import queue
import threading
import time
from collections.abc import Iterator, Sequence
from typing import Any

import grpc
import numpy as np

from service.contract.grpc_stubs import pora_pb2 as pb
from service.contract.proto_convert import to_proto
from service.contract.schemas import Scene
from sim_client.clients import addresses
from sim_client.planner import wire

__all__ = ["PlannerTransport", "candidates_pb", "scene_bytes"]

_CLOSE = object()


def scene_bytes(scene_json: bytes) -> bytes:
    """The serialised Scene message of a scene JSON body (validated by the schema, then converted), its tracks
    as one block (`tracks_block`: the server reads them with one frombuffer)."""
    scene = Scene.model_validate_json(scene_json).in_block_form()
    return bytes(to_proto(scene, pb.Scene).SerializeToString())


def candidates_pb(ids: list[str], states: np.ndarray) -> list[Any]:
    """Candidate messages from states [C, T, 6] (t, x, y, vx, vy, heading), built the obvious way, as packed
    columns (the form the picture sends; the reference the planner's block of the same states must score as)."""
    out = []
    for cid, traj in zip(ids, states, strict=True):
        t, x, y, vx, vy, heading = (traj[:, k].tolist() for k in range(6))
        cols = pb.StateColumns(t_s=t, x=x, y=y, heading=heading, vx=vx, vy=vy)
        out.append(pb.Candidate(id=cid, states_columns=cols))
    return out


def _risk_of_ttc(value: Any) -> float:
    return float(value.risk) if value is not None else 0.0


class PlannerTransport:
    """gRPC channel, stub and (for PORA) one open stream per episode."""

    def __init__(
        self,
        target: str | Sequence[str],
        api_key: str | None = None,
        horizon_s: float = 5.0,
        predictor: str | None = None,
        start: int = 0,
    ):
        # One address or several (a list or commas, as every client takes them): each unary call
        # goes to the next server in turn and the PORA stream opens on the next one and stays
        # there; `start` offsets the turn (an episode passes its seed, so that episodes' streams
        # spread over the servers too).
        self.targets = addresses(target)
        opts = [("grpc.max_receive_message_length", 64 << 20)]
        self._channels = [grpc.insecure_channel(t, options=opts) for t in self.targets]
        # Requests go as bytes written by `wire` (no serialiser); answers parse into the generated classes.
        svc = "/pora.v1.PoraService/"
        self._surrogates = [
            ch.unary_unary(
                svc + "ScoreSurrogates", request_serializer=None, response_deserializer=pb.SurrogatesResponse.FromString
            )
            for ch in self._channels
        ]
        self._streams = [
            ch.stream_stream(
                svc + "StreamScores", request_serializer=None, response_deserializer=pb.StreamReply.FromString
            )
            for ch in self._channels
        ]
        self._heatmaps = [
            ch.unary_unary(
                svc + "PredictHeatmaps",
                request_serializer=pb.HeatmapsRequest.SerializeToString,
                response_deserializer=pb.HeatmapsResponse.FromString,
            )
            for ch in self._channels
        ]
        self._turn = itertools.count(start)
        self._metadata = (("authorization", f"Bearer {api_key}"),) if api_key else ()
        self.horizon_s = horizon_s
        self.predictor = predictor  # the served predictor by name; None: the server's default
        self._frames: queue.Queue[Any] | None = None
        self._replies: queue.Queue[Any] = queue.Queue()
        self._reader: threading.Thread | None = None
        self.dropped = 0  # frames the server skipped as stale (latest_only)
        self.server_ms: list[float] = []  # the server's own total per answered decision (timing_ms)

    def _next(self) -> int:
        """The index of the server the next call goes to."""
        return next(self._turn) % len(self._channels)

    def heatmaps(self, request: Any, timeout: float) -> Any:
        """PredictHeatmaps (unary), on the next server."""
        return self._heatmaps[self._next()](request, timeout=timeout, metadata=self._metadata)

    # -- PORA over the stream

    def _open_stream(self) -> None:
        self._frames = queue.Queue()
        frames = self._frames

        def gen() -> Iterator[Any]:
            while True:
                item = frames.get()
                if item is _CLOSE:
                    return
                yield item

        call = self._streams[self._next()](gen(), metadata=self._metadata)

        def read() -> None:
            try:
                for reply in call:
                    self._replies.put(reply)
            except grpc.RpcError as exc:
                self._replies.put(exc)

        self._reader = threading.Thread(target=read, daemon=True, name="pora-stream-reader")
        self._reader.start()

    def pora(
        self,
        frame_id: int,
        scene: bytes,
        ids: list[str],
        states: np.ndarray,
        deadline: float,
        beta: float | None = None,
    ) -> np.ndarray | None:
        """PORA scores in candidate order, or None when no answer to this frame came by `deadline`
        (time.perf_counter() seconds); `beta` the Cox coefficient (None: the served model's default)."""
        if self._frames is None:
            self._open_stream()
        assert self._frames is not None
        req = wire.pora_request(scene, wire.candidates_block_field(12, ids, states), beta, self.predictor)
        self._frames.put(wire.frame_bytes(frame_id, req, latest_only=True))
        while True:
            left = deadline - time.perf_counter()
            if left <= 0:
                return None
            try:
                reply = self._replies.get(timeout=left)
            except queue.Empty:
                return None
            if isinstance(reply, grpc.RpcError):
                raise RuntimeError(f"the stream broke: {reply.code().name} {reply.details()}")
            self.dropped += len(reply.dropped_frame_ids)
            if reply.frame_id != frame_id:
                continue  # an earlier frame's late answer
            if reply.HasField("error"):
                raise RuntimeError(f"the server refused frame {frame_id}: {reply.error.code} {reply.error.message}")
            self.server_ms.append(float(reply.response.timing_ms.get("total", float("nan"))))
            order = {r.id: r.score for r in reply.response.results}
            return np.array([order[c] for c in ids])

    # -- surrogates, unary

    def surrogates_start(
        self, scene: bytes, ids: list[str], states: np.ndarray, metrics: list[str], timeout_s: float
    ) -> Any:
        req = wire.surrogates_request(
            scene, wire.candidates_block_field(8, ids, states), metrics, self.horizon_s, self.predictor
        )
        return self._surrogates[self._next()].future(req, timeout=timeout_s, metadata=self._metadata)

    @staticmethod
    def surrogate_risk(fut: Any, metric: str, timeout_s: float | None = None) -> np.ndarray | None:
        """The metric's risk per candidate from a ScoreSurrogates future, None past its deadline."""
        try:
            resp = fut.result(timeout=timeout_s)
        except grpc.FutureTimeoutError:
            fut.cancel()
            return None
        except grpc.RpcError as exc:
            if exc.code() == grpc.StatusCode.DEADLINE_EXCEEDED:
                return None
            raise RuntimeError(f"ScoreSurrogates failed: {exc.code().name} {exc.details()}") from None
        if metric == "density":
            return np.array([r.density.value if r.HasField("density") else 0.0 for r in resp.results])
        return np.array([_risk_of_ttc(getattr(r, metric)) if r.HasField(metric) else 0.0 for r in resp.results])

    @staticmethod
    def ttc_s(fut: Any) -> float:
        """TTC-2 (s) of the single candidate of a measurement call; inf when there is no conflict."""
        resp = fut.result()
        v = resp.results[0].ttc2
        if v.status == "overlapping":
            return 0.0
        if v.status == "finite" and v.HasField("ttc_s"):
            return float(v.ttc_s)
        return float("inf")

    def close(self) -> None:
        if self._frames is not None:
            self._frames.put(_CLOSE)
            if self._reader is not None:
                self._reader.join(timeout=5.0)
            self._frames = None
        for ch in self._channels:
            ch.close()
