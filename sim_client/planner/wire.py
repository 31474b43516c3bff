"""Protobuf wire bytes of the planner's requests, written straight from the lattice's arrays.

A lattice is ~60 candidates of 30 states; building them as message objects one state at a time
took a fifth of the 100 ms cycle. The candidates go as packed columns (`states_columns`, the form
the server reads with no Python object per state): each column is a tag, a length and the raw
doubles, written by numpy for all candidates at once; a request is then its
fields' bytes concatenated (the wire format allows fields in any order and a message is the
concatenation of its fields). Tests parse these bytes with the generated classes and compare
them with messages built the obvious way.
"""

from __future__ import annotations

import struct

import numpy as np

from service.contract.proto_convert import encode_varint, length_delimited

__all__ = ["candidates_field", "frame_bytes", "pora_request", "surrogates_request"]

# Candidate: id = 1, states_columns = 3 (a StateColumns: t_s=1, x=2, y=3, heading=4, vx=5, vy=6, each a
# packed repeated double). The planner's states are (t, x, y, vx, vy, heading): their column fields.
_COLUMN_FIELDS = (1, 2, 3, 5, 6, 4)


def candidates_field(field: int, ids: list[str], states: np.ndarray) -> bytes:
    """The repeated Candidate field `field` of a request, for states [C, T, 6], as packed columns.

    A packed column is its tag and byte length, then the raw little-endian doubles: for T states
    the same header for every candidate, so one structured array holds every candidate's six
    columns and numpy writes all of them at once (the server reads each as a frombuffer view).
    """
    c, t, _ = states.shape
    layout = []
    for k, number in enumerate(_COLUMN_FIELDS):
        head = encode_varint((number << 3) | 2) + encode_varint(8 * t)
        layout += [(f"h{k}", "u1", (len(head),)), (f"v{k}", "<f8", (t,))]
    rec = np.empty(c, dtype=np.dtype(layout))
    for k, number in enumerate(_COLUMN_FIELDS):
        rec[f"h{k}"] = np.frombuffer(encode_varint((number << 3) | 2) + encode_varint(8 * t), dtype=np.uint8)
        rec[f"v{k}"] = states[..., k]
    out = []
    for i, cid in enumerate(ids):
        body = length_delimited(1, cid.encode()) + length_delimited(3, rec[i].tobytes())
        out.append(length_delimited(field, body))
    return b"".join(out)


def pora_request(scene: bytes, candidates: bytes, beta: float | None = None, predictor: str | None = None) -> bytes:
    """PoraRequest: scene = 2 (serialised Scene), predictor = 3 when given (else the served default),
    candidates = 7 (from candidates_field(7, ...)), params = 8 with PoraParams.beta = 1 (double)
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
    """SurrogatesRequest: scene = 2, candidates = 3, metrics = 4, horizon_s = 5, predictor = 6 when
    given (density's heatmaps; else the served default)."""
    out = length_delimited(2, scene) + candidates
    for m in metrics:
        out += length_delimited(4, m.encode())
    out += encode_varint((5 << 3) | 1) + struct.pack("<d", horizon_s)
    return out + (length_delimited(6, predictor.encode()) if predictor is not None else b"")


def frame_bytes(frame_id: int, request: bytes, latest_only: bool) -> bytes:
    """StreamFrame: frame_id = 1 (uint64), request = 2, latest_only = 3 (bool)."""
    out = encode_varint(1 << 3) + encode_varint(frame_id) + length_delimited(2, request)
    return out + (b"\x18\x01" if latest_only else b"")
