"""One study episode: a (scenario, level, stress) simulation with SUMO's own collision detector.

`run_episode` writes the stressed route file into a work folder, runs it for `sim_s` seconds
at 10 Hz with `--collision.check-junctions` (persons included), applies the stress plan's
run-time events, and calls `on_step(session, states, persons)` after every step; it returns
the first collision of every colliding pair.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sim_client.runner import Collision, SessionConfig, StepStates, SumoSession
from sim_client.scenarios import Scenario
from sim_client.stress import ROUTE_ERRORS, StressPlan, StressRuntime, StressSpec, write_stressed_level

__all__ = ["Episode", "EpisodeResult", "PersonStates", "run_episode"]

PERSON_SIZE_M = 0.6  # SPEC section 3 default pedestrian footprint


@dataclass(frozen=True)
class Episode:
    episode_id: str
    scenario: Scenario
    level: str
    family: str  # a stress family, or "none"
    spec: StressSpec
    seed: int


@dataclass(frozen=True)
class PersonStates:
    ids: list[str]
    xy: np.ndarray  # [P, 2]
    heading: np.ndarray
    speed: np.ndarray


@dataclass
class EpisodeResult:
    episode: Episode
    collisions: list[Collision]  # first report of each (collider, victim) pair
    vehicles: int
    persons: int
    fired: int
    sim_s: float

    def as_dict(self) -> dict[str, Any]:
        return {
            "episode_id": self.episode.episode_id,
            "network": self.episode.scenario.name,
            "level": self.episode.level,
            "family": self.episode.family,
            "seed": self.episode.seed,
            "stress": self.episode.spec.as_dict(),
            "sim_s": self.sim_s,
            "vehicles": self.vehicles,
            "persons": self.persons,
            "events_fired": self.fired,
            "collisions": [
                {"time_s": c.time_s, "collider": c.collider, "victim": c.victim, "type": c.kind, "lane": c.lane}
                for c in self.collisions
            ],
        }


def person_states() -> PersonStates:
    import libsumo

    ids = list(libsumo.person.getIDList())
    xy = np.array([libsumo.person.getPosition(p) for p in ids], dtype=np.float64).reshape(len(ids), 2)
    angle = np.array([libsumo.person.getAngle(p) for p in ids], dtype=np.float64)
    speed = np.array([libsumo.person.getSpeed(p) for p in ids], dtype=np.float64)
    return PersonStates(ids, xy, np.radians(90.0 - angle), speed)


def run_episode(
    ep: Episode,
    work: Path,
    sim_s: float,
    on_step: Callable[[SumoSession, StepStates, PersonStates], None] | None = None,
) -> EpisodeResult:
    work.mkdir(parents=True, exist_ok=True)
    route = work / f"{ep.episode_id}.rou.xml"
    duration = float(ep.scenario.meta.get("duration_s", 3600.0))
    plan: StressPlan = write_stressed_level(
        ep.scenario.route_file(ep.level), route, ep.spec, ep.scenario.net_file, duration
    )
    runtime = StressRuntime(plan)
    cfg = SessionConfig(
        ep.scenario.net_file, [route], seed=ep.seed, collision_action="warn", extra_args=list(ROUTE_ERRORS)
    )
    seen: dict[tuple[str, str], Collision] = {}
    vehicles: set[str] = set()
    with SumoSession(cfg) as sess:
        n_done = 0
        for _ in range(round(sim_s * 10)):
            st = sess.step()
            runtime.step(sess.time, sess.departed)
            vehicles.update(sess.departed)
            for c in sess.collisions[n_done:]:
                seen.setdefault((c.collider, c.victim), c)
            n_done = len(sess.collisions)
            if on_step is not None:
                on_step(
                    sess,
                    st,
                    person_states() if plan.persons else PersonStates([], np.zeros((0, 2)), np.zeros(0), np.zeros(0)),
                )
        end = sess.time
    return EpisodeResult(
        ep,
        sorted(seen.values(), key=lambda c: (c.time_s, c.collider, c.victim)),
        len(vehicles),
        plan.persons,
        len(runtime.fired),
        end,
    )
