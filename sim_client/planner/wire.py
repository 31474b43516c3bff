"""Protobuf wire bytes of the planner's requests, written straight from the lattice's arrays.

A lattice is ~60 candidates of 30 states; building them as message objects one state at a time
took a fifth of the 100 ms cycle. The candidates go as one block (`candidates_block`, the form the
server reads with one frombuffer and no Python object per candidate or per state): their ids, their
lengths and the raw doubles of every state, written by numpy at once; a request is then its
fields' bytes concatenated (the wire format allows fields in any order and a message is the
concatenation of its fields). Tests parse these bytes with the generated classes and compare
them with messages built the obvious way.
"""

from __future__ import annotations

import struct

import numpy as np

from service.contract.proto_convert import encode_varint, length_delimited

__all__ = ["candidates_block_field", "frame_bytes", "pora_request", "surrogates_request"]


def candidates_block_field(field: int, ids: list[str], states: np.ndarray) -> bytes:
    """The `candidates_block` field `field` of a request (a StateBlock), for states [C, T, 6] (t, x, y, vx, vy,
    heading: CandidateState's field order, the block's column order).

    A StateBlock is ids = 1 (a string each), lengths = 2 (packed uint32: T for every candidate) and
    raw_data = 3 (the C x T x 6 float64 values, little-endian, row-major): numpy writes all the values at
    once, and the server reads them with one frombuffer.
    """
    c, t, _ = states.shape
    body = b"".join(length_delimited(1, cid.encode()) for cid in ids)
    body += length_delimited(2, encode_varint(t) * c)
    body += length_delimited(3, np.ascontiguousarray(states, dtype="<f8").tobytes())
    return length_delimited(field, body)


def pora_request(scene: bytes, candidates: bytes, beta: float | None = None, predictor: str | None = None) -> bytes:
    """PoraRequest: scene = 2 (serialised Scene), predictor = 3 when given (else the served default),
    candidates_block = 12 (from candidates_block_field(12, ...)), params = 8 with PoraParams.beta = 1 (double)
    when `beta` is given (else the served default)."""
    out = length_delimited(2, scene)
    if predictor is not None:
        out += length_delimited(3, predictor.encode())
    out += candidates
    if beta is not None:
        out += length_delimited(8, encode_varint((1 << 3) | 1) + struct.pack("<d", beta))
    return out


def surrogates_request(
    scene: bytes, candidates: bytes, metrics: list[str], horizon_s: float, predictor: str | None = None
) -> bytes:
    """SurrogatesRequest: scene = 2, candidates_block = 8 (from candidates_block_field(8, ...)), metrics = 4,
    horizon_s = 5, predictor = 6 when given (density's heatmaps; else the served default)."""
    out = length_delimited(2, scene) + candidates
    for m in metrics:
        out += length_delimited(4, m.encode())
    out += encode_varint((5 << 3) | 1) + struct.pack("<d", horizon_s)
    return out + (length_delimited(6, predictor.encode()) if predictor is not None else b"")


def frame_bytes(frame_id: int, request: bytes, latest_only: bool) -> bytes:
    """StreamFrame: frame_id = 1 (uint64), request = 2, latest_only = 3 (bool)."""
    out = encode_varint(1 << 3) + encode_varint(frame_id) + length_delimited(2, request)
    return out + (b"\x18\x01" if latest_only else b"")
