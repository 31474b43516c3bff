"""Request size limits (SPEC section 8), configurable per deployment."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TypeVar

from service.contract.errors import LimitExceeded
from service.contract.schemas import (
    Candidate,
    HeatmapsRequest,
    MapData,
    PoraRequest,
    Scene,
    StateBlock,
    SurrogatesRequest,
)

T = TypeVar("T")

__all__ = ["Limits", "check_limits", "map_points"]


@dataclass(frozen=True)
class Limits:
    max_body_bytes: int = 16 * 1024 * 1024  # 16 MiB
    max_participants: int = 256
    max_track_states: int = 200  # per participant, and per candidate
    max_map_polylines: int = 2048
    max_polyline_points: int = (
        500  # a longer polyline is resampled to the model's spacing (occupancy.polylines.admit_map), not refused
    )
    max_map_points: int = 200_000  # every point of every map polyline together
    max_candidates: int = 1024


def _check_scene(scene: Scene, limits: Limits, prefix: str) -> None:
    if len(scene.participants) > limits.max_participants:
        raise LimitExceeded(
            f"{prefix}.participants", "max_participants", len(scene.participants), limits.max_participants
        )
    if scene.tracks_block is not None:
        _check_block(scene.tracks_block, f"{prefix}.tracks_block", "max_participants", limits.max_participants, limits)
    for i, p in enumerate(scene.participants):
        if p.track is not None and len(p.track) > limits.max_track_states:
            raise LimitExceeded(
                f"{prefix}.participants[{i}].track", "max_track_states", len(p.track), limits.max_track_states
            )
    if scene.map is None:
        return
    n = scene.map.polyline_count()
    if n > limits.max_map_polylines:
        raise LimitExceeded(f"{prefix}.map", "max_map_polylines", n, limits.max_map_polylines)
    total = map_points(scene.map)
    if total > limits.max_map_points:
        raise LimitExceeded(f"{prefix}.map", "max_map_points", total, limits.max_map_points)


def _check_candidates(cands: list[Candidate], limits: Limits) -> None:
    if len(cands) > limits.max_candidates:
        raise LimitExceeded("candidates", "max_candidates", len(cands), limits.max_candidates)
    for i, c in enumerate(cands):
        if len(c.states) > limits.max_track_states:
            raise LimitExceeded(f"candidates[{i}].states", "max_track_states", len(c.states), limits.max_track_states)


def _check_block(block: StateBlock, field: str, count_limit: str, max_count: int, limits: Limits) -> None:
    if len(block.ids) > max_count:
        raise LimitExceeded(f"{field}.ids", count_limit, len(block.ids), max_count)
    longest = max(block.lengths)
    if longest > limits.max_track_states:
        i = block.lengths.index(longest)
        raise LimitExceeded(f"{field}.lengths[{i}]", "max_track_states", longest, limits.max_track_states)


def map_points(m: MapData) -> int:
    """Every point of every polyline and polygon of the map (what `max_map_points` bounds)."""
    n = sum(len(a.polygon) for a in m.drivable_areas) + sum(len(c.polygon) for c in m.crosswalks)
    for ln in m.lanes:
        n += len(ln.centerline) + len(ln.left_boundary or ()) + len(ln.right_boundary or ())
    return n


def check_limits(request: object, limits: Limits | None = None) -> None:
    """Raise LimitExceeded (naming the field and the limit) if a parsed request is over a limit."""
    lim = limits or Limits()
    scene = getattr(request, "scene", None)
    if isinstance(scene, Scene):
        _check_scene(scene, lim, "scene")
    if isinstance(request, PoraRequest | SurrogatesRequest | HeatmapsRequest):
        _check_candidates(request.candidates, lim)
    if isinstance(request, PoraRequest | SurrogatesRequest) and request.candidates_block is not None:
        _check_block(request.candidates_block, "candidates_block", "max_candidates", lim.max_candidates, lim)
