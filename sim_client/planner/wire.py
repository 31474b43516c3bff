"""Protobuf wire bytes of the planner's requests, written straight from the lattice's arrays.

A lattice is ~60 candidates of 30 states; building them as message objects one state at a time
took a fifth of the 100 ms cycle. Every state is the same six doubles, so its wire
form is a fixed 56-byte record that numpy writes for all states at once; a request is then its
fields' bytes concatenated (the wire format allows fields in any order and a message is the
concatenation of its fields). Tests parse these bytes with the generated classes and compare
them with messages built the obvious way.
"""

from __future__ import annotations

import struct

import numpy as np

from service.contract.proto_convert import encode_varint, length_delimited

__all__ = ["candidates_field", "frame_bytes", "pora_request", "surrogates_request"]

# CandidateState: t_s=1, x=2, y=3, vx=4, vy=5, heading=6, all double (wire type 1).
_STATE = np.dtype(
    [("tag", "u1"), ("len", "u1")] + [item for k in range(1, 7) for item in ((f"k{k}", "u1"), (f"v{k}", "<f8"))]
)
_STATE_LEN = 6 * 9  # the CandidateState message's own length


def candidates_field(field: int, ids: list[str], states: np.ndarray) -> bytes:
    """The repeated Candidate field `field` of a request, for states [C, T, 6]."""
    c, t, _ = states.shape
    rec = np.empty((c, t), dtype=_STATE)
    rec["tag"] = (2 << 3) | 2  # Candidate.states = 2, length-delimited
    rec["len"] = _STATE_LEN
    for k in range(6):
        rec[f"k{k + 1}"] = ((k + 1) << 3) | 1
        rec[f"v{k + 1}"] = states[..., k]
    out = []
    for i, cid in enumerate(ids):
        body = length_delimited(1, cid.encode()) + rec[i].tobytes()
        out.append(length_delimited(field, body))
    return b"".join(out)


def pora_request(scene: bytes, candidates: bytes, beta: float | None = None) -> bytes:
    """PoraRequest: scene = 2 (serialised Scene), candidates = 7 (from candidates_field(7, ...)),
    params = 8 with PoraParams.beta = 1 (double) when `beta` is given (else the served default)."""
    out = length_delimited(2, scene) + candidates
    if beta is not None:
        out += length_delimited(8, encode_varint((1 << 3) | 1) + struct.pack("<d", beta))
    return out


def surrogates_request(scene: bytes, candidates: bytes, metrics: list[str], horizon_s: float) -> bytes:
    """SurrogatesRequest: scene = 2, candidates = 3, metrics = 4, horizon_s = 5."""
    out = length_delimited(2, scene) + candidates
    for m in metrics:
        out += length_delimited(4, m.encode())
    return out + encode_varint((5 << 3) | 1) + struct.pack("<d", horizon_s)


def frame_bytes(frame_id: int, request: bytes, latest_only: bool) -> bytes:
    """StreamFrame: frame_id = 1 (uint64), request = 2, latest_only = 3 (bool)."""
    out = encode_varint(1 << 3) + encode_varint(frame_id) + length_delimited(2, request)
    return out + (b"\x18\x01" if latest_only else b"")
