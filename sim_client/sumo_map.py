"""A SUMO network's geometry as an Argoverse 2 log map archive (and so as the SPEC map).

* lane segments: every lane cars, buses, trucks or bicycles may use (sidewalks left out),
  internal junction lanes included with `is_intersection`; the centreline is SUMO's lane
  shape, the boundaries are that shape offset by half the lane width; neighbours from lane
  indices within an edge, successors and predecessors from the connections (through the
  internal lanes).
* drivable areas: one polygon per edge (the outer boundaries of its road lanes) and one per
  junction (SUMO's junction shape).
* pedestrian crossings: SUMO crossing lanes, as two edges offset by half the crossing width.

`NetMap.archive(bbox)` crops to the elements that touch a box, so each sample carries a local
map as the real dataset does; elements are serialised once, cropping only joins strings.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import sumolib

from service.contract.schemas import MapData
from service.occupancy.av2_format import map_to_spec

__all__ = ["NetMap", "offset_polyline"]


def offset_polyline(points: np.ndarray, offset: float) -> np.ndarray:
    """The polyline moved `offset` metres to its left (negative: right), vertex normals averaged."""
    p = np.asarray(points, dtype=np.float64)
    if len(p) < 2:
        return p.copy()
    d = np.diff(p, axis=0)
    seg_len = np.linalg.norm(d, axis=1, keepdims=True)
    d = d / np.maximum(seg_len, 1e-9)
    normals = np.stack([-d[:, 1], d[:, 0]], axis=-1)
    vn = np.empty_like(p)
    vn[0], vn[-1] = normals[0], normals[-1]
    if len(p) > 2:
        avg = normals[:-1] + normals[1:]
        norm = np.linalg.norm(avg, axis=1, keepdims=True)
        avg = avg / np.maximum(norm, 1e-9)
        cos_half = np.sum(avg * normals[:-1], axis=1, keepdims=True)
        vn[1:-1] = avg / np.maximum(cos_half, 0.3)  # keep the offset distance at corners, bounded
    return p + offset * vn


def _pts(a: np.ndarray) -> list[dict[str, float]]:
    return [{"x": round(float(x), 3), "y": round(float(y), 3), "z": 0.0} for x, y in a]


def _lane_type(lane: Any) -> str | None:
    if lane.allows("passenger") or lane.allows("truck") or lane.allows("motorcycle"):
        return "VEHICLE"
    if lane.allows("bus"):
        return "BUS"
    if lane.allows("bicycle"):
        return "BIKE"
    return None


@dataclass
class _Element:
    key: str
    text: str  # its JSON value
    bbox: np.ndarray  # [4] xmin, ymin, xmax, ymax


class NetMap:
    """The map of one network, ready to be cropped per sample."""

    def __init__(self, net_file: Path) -> None:
        self.net_file = Path(net_file)
        net = sumolib.net.readNet(str(net_file), withInternal=True, withPedestrianConnections=True)
        self.lanes: list[_Element] = []
        self.areas: list[_Element] = []
        self.crossings: list[_Element] = []
        self.bounds = np.array(net.getBBoxXY()).reshape(-1)
        self._build(net)
        self._lane_boxes = np.array([e.bbox for e in self.lanes]).reshape(-1, 4)
        self._area_boxes = np.array([e.bbox for e in self.areas]).reshape(-1, 4)
        self._cross_boxes = np.array([e.bbox for e in self.crossings]).reshape(-1, 4)
        self._spec_json: dict[tuple[tuple[int, ...], ...], str] = {}

    # -- building
    def _build(self, net: Any) -> None:
        road: dict[str, Any] = {}
        for edge in net.getEdges(withInternal=True):
            if edge.getFunction() == "crossing":
                for lane in edge.getLanes():
                    shape = np.array(lane.getShape())
                    w = lane.getWidth()
                    e1, e2 = offset_polyline(shape, 0.5 * w), offset_polyline(shape, -0.5 * w)
                    self._add(
                        self.crossings,
                        lane.getID(),
                        {"edge1": _pts(e1), "edge2": _pts(e2), "id": len(self.crossings)},
                        np.vstack([e1, e2]),
                    )
                continue
            if edge.getFunction() not in ("", "internal"):
                continue
            for lane in edge.getLanes():
                if _lane_type(lane) is not None:
                    road[lane.getID()] = lane
        index = {lid: i for i, lid in enumerate(road)}
        succ: dict[str, set[str]] = {lid: set() for lid in road}
        for lid, lane in road.items():
            if lane.getEdge().getFunction() == "internal":
                continue
            for conn in lane.getOutgoing():
                via = conn.getViaLaneID()
                to = conn.getToLane().getID()
                if via and via in road:
                    succ[lid].add(via)
                    if to in road:
                        succ[via].add(to)
                elif to in road:
                    succ[lid].add(to)
        pred: dict[str, set[str]] = {lid: set() for lid in road}
        for a, bs in succ.items():
            for b in bs:
                pred[b].add(a)
        for lid, lane in road.items():
            edge = lane.getEdge()
            internal = edge.getFunction() == "internal"
            shape = np.array(lane.getShape())
            if len(shape) < 2:
                continue
            w = lane.getWidth()
            left, right = offset_polyline(shape, 0.5 * w), offset_polyline(shape, -0.5 * w)
            lanes = [ln for ln in edge.getLanes() if ln.getID() in road]
            idx = lanes.index(lane)
            left_n = lanes[idx + 1].getID() if idx + 1 < len(lanes) else None
            right_n = lanes[idx - 1].getID() if idx > 0 else None
            if internal:
                lmark = rmark = "NONE"
            else:
                lmark = "DASHED_WHITE" if left_n else "SOLID_YELLOW"
                rmark = "DASHED_WHITE" if right_n else "SOLID_WHITE"
            seg = {
                "id": index[lid],
                "is_intersection": internal,
                "lane_type": _lane_type(lane),
                "left_lane_boundary": _pts(left),
                "right_lane_boundary": _pts(right),
                "left_lane_mark_type": lmark,
                "right_lane_mark_type": rmark,
                "left_neighbor_id": index[left_n] if left_n else None,
                "right_neighbor_id": index[right_n] if right_n else None,
                "predecessors": sorted(index[p] for p in pred[lid]),
                "successors": sorted(index[s] for s in succ[lid]),
                "centerline": _pts(shape),
                "sumo_lane_id": lid,
            }
            self._add(self.lanes, str(index[lid]), seg, np.vstack([left, right]))
        # drivable areas: one per normal edge, one per junction
        for edge in net.getEdges(withInternal=False):
            lanes = [ln for ln in edge.getLanes() if ln.getID() in road]
            if edge.getFunction() != "" or not lanes:
                continue
            lo, hi = lanes[0], lanes[-1]
            right = offset_polyline(np.array(lo.getShape()), -0.5 * lo.getWidth())
            left = offset_polyline(np.array(hi.getShape()), 0.5 * hi.getWidth())
            poly = np.vstack([right, left[::-1]])
            self._add(self.areas, str(len(self.areas)), {"area_boundary": _pts(poly), "id": len(self.areas)}, poly)
        for node in net.getNodes():
            shape = np.array(node.getShape()) if node.getShape() else np.zeros((0, 2))
            if len(shape) >= 3 and node.getType() != "dead_end":
                self._add(
                    self.areas,
                    str(len(self.areas)),
                    {"area_boundary": _pts(shape[:, :2]), "id": len(self.areas)},
                    shape[:, :2],
                )

    @staticmethod
    def _add(target: list[_Element], key: str, value: dict[str, Any], pts: np.ndarray) -> None:
        box = np.array([pts[:, 0].min(), pts[:, 1].min(), pts[:, 0].max(), pts[:, 1].max()])
        target.append(_Element(key, json.dumps(value, separators=(",", ":")), box))

    # -- cropping
    @staticmethod
    def _hits(boxes: np.ndarray, bbox: np.ndarray) -> list[int]:
        if not len(boxes):
            return []
        hit = (boxes[:, 0] <= bbox[2]) & (boxes[:, 2] >= bbox[0]) & (boxes[:, 1] <= bbox[3]) & (boxes[:, 3] >= bbox[1])
        out: list[int] = np.flatnonzero(hit).tolist()
        return out

    @classmethod
    def _select(cls, elements: list[_Element], boxes: np.ndarray, bbox: np.ndarray | None) -> list[_Element]:
        if bbox is None:
            return elements
        return [elements[i] for i in cls._hits(boxes, bbox)]

    def archive_json(self, bbox: np.ndarray | None = None) -> str:
        """The log map archive (JSON text) of the elements touching bbox [xmin, ymin, xmax, ymax]."""

        def obj(els: list[_Element]) -> str:
            return "{" + ",".join(f'"{e.key}":{e.text}' for e in els) + "}"

        return (
            '{"drivable_areas":'
            + obj(self._select(self.areas, self._area_boxes, bbox))
            + ',"lane_segments":'
            + obj(self._select(self.lanes, self._lane_boxes, bbox))
            + ',"pedestrian_crossings":'
            + obj(self._select(self.crossings, self._cross_boxes, bbox))
            + "}"
        )

    def archive(self, bbox: np.ndarray | None = None) -> dict[str, Any]:
        result: dict[str, Any] = json.loads(self.archive_json(bbox))
        return result

    def spec_map(self, bbox: np.ndarray | None = None) -> MapData:
        """The SPEC map (lanes, drivable areas, crosswalks) of the elements touching bbox."""
        return map_to_spec(self.archive(bbox))

    def spec_map_json(self, bbox: np.ndarray) -> str:
        """`spec_map(bbox)` as JSON (None fields left out, as a request body carries it), cached
        by the elements the box touches: a moving vehicle's consecutive scenes crop the same ones."""
        key = (
            tuple(self._hits(self._area_boxes, bbox)),
            tuple(self._hits(self._lane_boxes, bbox)),
            tuple(self._hits(self._cross_boxes, bbox)),
        )
        text = self._spec_json.get(key)
        if text is None:
            if len(self._spec_json) >= 1024:  # bounded: a long drive over a large network
                self._spec_json.clear()
            text = self._spec_json[key] = self.spec_map(bbox).model_dump_json(exclude_none=True)
        return text

    def lane_ids_by_sumo(self) -> dict[str, int]:
        return {json.loads(e.text)["sumo_lane_id"]: int(e.key) for e in self.lanes}
