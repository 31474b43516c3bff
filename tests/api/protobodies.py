"""JSON bodies as proto messages, converted independently of the server's converter."""

from __future__ import annotations

import base64
import math
from typing import Any, TypeVar

import numpy as np
from google.protobuf import json_format
from google.protobuf.message import Message

P = TypeVar("P", bound=Message)
_POLY = ("centerline", "left_boundary", "right_boundary", "polygon")


def _points(node: Any) -> Any:
    if isinstance(node, list):
        return [_points(v) for v in node]
    if isinstance(node, dict):
        return {k: ([{"x": p[0], "y": p[1]} for p in v] if k in _POLY else _points(v)) for k, v in node.items()}
    return node


def _quoted_non_finite(node: Any) -> Any:
    """json_format wants NaN and infinities as the strings "NaN", "Infinity", "-Infinity"."""
    if isinstance(node, list):
        return [_quoted_non_finite(v) for v in node]
    if isinstance(node, dict):
        return {k: _quoted_non_finite(v) for k, v in node.items()}
    if isinstance(node, float) and not math.isfinite(node):
        return "NaN" if math.isnan(node) else ("Infinity" if node > 0 else "-Infinity")
    return node


def to_message(body: dict[str, Any], message: type[P], raw_heatmaps: bool = False) -> P:
    """`raw_heatmaps`: the heatmaps' values as raw float32 bytes (`raw_data`), else as packed floats (`data`)."""
    d = _points(body)
    hm = d.get("heatmaps")
    if isinstance(hm, dict):
        enc = hm.pop("encoding", "base64-f32")
        if enc == "nested":
            values = np.asarray(hm["data"], dtype=np.float32).ravel()
        else:
            raw = base64.b64decode(hm["data"])
            values = np.frombuffer(raw[: len(raw) // 4 * 4], dtype="<f4")
        if raw_heatmaps:  # json_format takes bytes as base64
            del hm["data"]
            hm["raw_data"] = base64.b64encode(values.astype("<f4").tobytes()).decode("ascii")
            hm["encoding"] = "raw-f32"
        else:
            hm["data"] = values.tolist()
    d.pop("encoding", None)
    return json_format.ParseDict(_quoted_non_finite(d), message())
