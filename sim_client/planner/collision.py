"""Who hit whom: the facts of the AV's collision, from the step's states (pure).

A planner that loses on collisions may lose by driving into others or by being hit (a hard stop
in front of a SUMO driver that follows closely is a rear-end SUMO reports as the follower's);
the two call for different remedies, so each collision row says which it was.

The other participant's bearing in the AV's frame: its centre relative to the AV's centre,
rotated by -heading; front within 45 deg of the heading, rear within 45 deg of its opposite,
left / right otherwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from sim_client.runner import Collision, StepStates

__all__ = ["NO_COLLISION", "CollisionFacts", "bearing", "describe", "first_collision"]

Side = Literal["front", "rear", "left", "right", ""]
Role = Literal["collider", "victim", "overlap", ""]


@dataclass(frozen=True)
class CollisionFacts:
    """One collision of the AV."""

    party: str  # the other participant's SPEC type ("" when it had left the states)
    side: Side  # where the other was in the AV's frame
    av_role: Role  # SUMO's report: the AV as collider or victim; overlap: footprints only
    av_speed_mps: float
    other_speed_mps: float  # nan when the other had left the states


NO_COLLISION = CollisionFacts("", "", "", math.nan, math.nan)


def bearing(dx: float, dy: float, heading: float) -> Side:
    """Side of the vector (dx, dy) in the frame of a body heading `heading` (rad CCW from +x)."""
    fwd = dx * math.cos(heading) + dy * math.sin(heading)
    left = -dx * math.sin(heading) + dy * math.cos(heading)
    angle = math.degrees(math.atan2(left, fwd))
    if abs(angle) <= 45.0:
        return "front"
    if abs(angle) >= 135.0:
        return "rear"
    return "left" if angle > 0 else "right"


def first_collision(av_id: str, reported: list[Collision], overlaps: list[tuple[str, str]]) -> tuple[str, Role] | None:
    """The other party and the AV's role in the first of SUMO's reports that names the AV, else in
    the first footprint overlap; None when neither has one."""
    for c in reported:
        if c.collider == av_id:
            return c.victim, "collider"
        if c.victim == av_id:
            return c.collider, "victim"
    for a, b in overlaps:
        if av_id in (a, b):
            return (b if a == av_id else a), "overlap"
    return None


def describe(states: StepStates, av_id: str, other_id: str, role: Role) -> CollisionFacts:
    """The facts of a collision of `av_id` with `other_id` at `states`."""
    i = states.ids.index(av_id)
    av_speed = float(states.speed[i])
    if other_id not in states.ids:
        return CollisionFacts("", "", role, av_speed, math.nan)
    j = states.ids.index(other_id)
    dx, dy = (float(v) for v in states.xy[j] - states.xy[i])
    side = bearing(dx, dy, float(states.heading[i]))
    return CollisionFacts(states.types[j], side, role, av_speed, float(states.speed[j]))
