"""REST's binary form: a JSON header followed by the raw heatmap bytes, as in the Open Inference Protocol.

The Open Inference Protocol's binary-data extension (KServe v2, Triton) sends a JSON header and
then the tensors' raw bytes in one body, the header's length in `Inference-Header-Content-Length`.
A PORA body carries at most one tensor, the heatmaps, so the form here is that extension reduced to
it: the header is the usual JSON body (`PoraRequest`, `HeatmapsResponse`) whose heatmap set has the
encoding `raw-f32` or `raw-f16` and no `data`, and every byte after the header is the set's values,
little-endian, row-major [k][row][col]. Content-Type `application/octet-stream`. A 192 x 192 x 6 set
is 885 KB as float32 (1.18 MB as base64 in JSON) or 442 KB as float16, and is read with one
`numpy.frombuffer` instead of a base64 decode.

Part of the contract, so the server and the clients frame and read bodies the same way.
"""

from __future__ import annotations

from typing import TypeVar

from pydantic import BaseModel

from service.contract.errors import RequestError
from service.contract.schemas import RAW_DATA, RAW_ENCODINGS, HeatmapSet

__all__ = [
    "CONTENT_TYPE",
    "HEADER_LENGTH",
    "BinaryFormError",
    "is_binary",
    "pack",
    "parse",
    "raw_request",
    "split",
]

CONTENT_TYPE = "application/octet-stream"
HEADER_LENGTH = "inference-header-content-length"
M = TypeVar("M", bound=BaseModel)


class BinaryFormError(RequestError):
    """A binary body that cannot be split (a missing or wrong header length): REST answers 400 naming the header."""

    def __init__(self, message: str):
        super().__init__(HEADER_LENGTH, message)


def is_binary(content_type: str | None, header_length: str | None) -> bool:
    """Whether a body is in the binary form: the header-length header, or the octet-stream content type."""
    return header_length is not None or (content_type or "").split(";")[0].strip().lower() == CONTENT_TYPE


def pack(header: bytes, payload: bytes) -> tuple[bytes, dict[str, str]]:
    """The body and its headers for a JSON header and the raw bytes after it."""
    return header + payload, {"content-type": CONTENT_TYPE, HEADER_LENGTH: str(len(header))}


def split(body: bytes, header_length: str | None) -> tuple[bytes, memoryview]:
    """(the JSON header, the raw bytes after it, a view: no copy of a large body)."""
    if header_length is None:
        raise BinaryFormError(f"a binary body needs {HEADER_LENGTH} (the JSON header's length in bytes)")
    if not header_length.isdigit() or int(header_length) > len(body):
        raise BinaryFormError(f"must be the JSON header's length, at most the body's {len(body)} bytes")
    n = int(header_length)
    return body[:n], memoryview(body)[n:]


def parse(model: type[M], body: bytes, header_length: str | None) -> M:
    """A binary body -> its pydantic model: the header validated as JSON, the bytes as its heatmaps' values."""
    header, payload = split(body, header_length)
    out = model.model_validate_json(header, context={RAW_DATA: payload})
    hm = out if isinstance(out, HeatmapSet) else getattr(out, "heatmaps", None)  # an answer, or a request
    if len(payload) and not (isinstance(hm, HeatmapSet) and hm.encoding in RAW_ENCODINGS):
        raise BinaryFormError(f"{len(payload)} bytes follow the JSON header, but no heatmap set with a raw encoding")
    return out


def raw_request(req: M, encoding: str | None = None) -> tuple[bytes, dict[str, str]]:
    """A request carrying heatmaps in the binary form (float16 if its set is float16, or as `encoding` says)."""
    hm = getattr(req, "heatmaps", None)
    if not isinstance(hm, HeatmapSet):
        raise ValueError("the binary form carries a heatmap set; this request has none")
    raw = hm.as_raw(encoding)  # type: ignore[arg-type]
    assert raw.encoding in RAW_ENCODINGS
    header = req.model_copy(update={"heatmaps": raw}).model_dump_json(exclude_none=True).encode()
    return pack(header, raw.raw_bytes())
