"""REST's binary form: a JSON header followed by raw tensors, as in the Open Inference Protocol.

The Open Inference Protocol's binary-data extension (KServe v2, Triton) sends a JSON header and
then the tensors' raw bytes in one body, the header's length in `Inference-Header-Content-Length`.
A PORA body carries up to three tensors: the scene's tracks block and the candidates block
(`raw-f64`: [states, 6] float64, service/contract/state_block.py) and the heatmaps (`raw-f32` or
`raw-f16`, row-major [k][row][col]). The header is the usual JSON body whose raw tensors have no
`data`; their bytes follow it, little-endian, one after another in the order the fields are
declared (and validated): `scene.tracks_block`, `heatmaps`, `candidates_block`. Each tensor's size
follows from its own header fields, so no sizes travel; bytes nothing takes are refused.
Content-Type `application/octet-stream`. A 192 x 192 x 6 heatmap set is 885 KB as float32 (1.18 MB
as base64 in JSON); a planner's 64 candidates of 35 states are 105 KiB, read with one
`numpy.frombuffer` each instead of a parse per state.

Part of the contract, so the server and the clients frame and read bodies the same way.
"""

from __future__ import annotations

from typing import TypeVar

from pydantic import BaseModel

from service.contract.errors import RequestError
from service.contract.schemas import RAW_DATA, RAW_ENCODINGS, HeatmapSet, Scene, StateBlock
from service.contract.state_block import RawTensors

__all__ = [
    "CONTENT_TYPE",
    "HEADER_LENGTH",
    "BinaryFormError",
    "has_raw",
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
    """A binary body -> its pydantic model: the header validated as JSON, the bytes as its raw tensors' values."""
    header, payload = split(body, header_length)
    tensors = RawTensors(payload)
    out = model.model_validate_json(header, context={RAW_DATA: tensors})
    if tensors.left:
        raise BinaryFormError(
            f"{tensors.left} bytes follow the JSON header beyond what its raw tensors take "
            f"({len(payload) - tensors.left} bytes: tracks and candidates blocks, heatmaps with a raw encoding)"
        )
    return out


def _tensors(req: BaseModel) -> list[tuple[str, BaseModel]]:
    """The request's tensors that can travel raw, in the binary form's order: (field, its model)."""
    out: list[tuple[str, BaseModel]] = []
    scene = getattr(req, "scene", None)
    if isinstance(scene, Scene) and scene.tracks_block is not None:
        out.append(("scene.tracks_block", scene.tracks_block))
    hm = getattr(req, "heatmaps", None)
    if isinstance(hm, HeatmapSet):
        out.append(("heatmaps", hm))
    block = getattr(req, "candidates_block", None)
    if isinstance(block, StateBlock):
        out.append(("candidates_block", block))
    return out


def has_raw(req: BaseModel) -> bool:
    """Whether the request has tensors the binary form would carry raw (blocks, or heatmaps)."""
    return bool(_tensors(req))


def raw_request(req: M, encoding: str | None = None) -> tuple[bytes, dict[str, str]]:
    """The request in the binary form: every block as raw float64 and its heatmaps as raw bytes (float16 if
    its set is float16, or as `encoding` says), after a JSON header without their values."""
    tensors = _tensors(req)
    if not tensors:
        raise ValueError("the binary form carries blocks or a heatmap set; this request has neither")
    update: dict[str, object] = {}
    payload: list[bytes] = []
    for field, t in tensors:
        if isinstance(t, HeatmapSet):
            raw_hm = t.as_raw(encoding)  # type: ignore[arg-type]
            assert raw_hm.encoding in RAW_ENCODINGS
            update["heatmaps"] = raw_hm
            payload.append(raw_hm.raw_bytes())
        else:
            assert isinstance(t, StateBlock)
            raw_block = t.as_raw()
            payload.append(raw_block.raw_bytes())
            if field == "scene.tracks_block":
                scene = getattr(req, "scene")  # noqa: B009  (M is any request model)
                update["scene"] = scene.model_copy(update={"tracks_block": raw_block})
            else:
                update["candidates_block"] = raw_block
    header = req.model_copy(update=update).model_dump_json(exclude_none=True).encode()
    return pack(header, b"".join(payload))
