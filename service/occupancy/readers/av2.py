"""Argoverse 2 layout samples (the real dataset, `pora sim dataset`) as Recordings, so every
format goes through the same scene and future code. The format itself is `av2_format`."""

from __future__ import annotations

from pathlib import Path

from service.occupancy.av2_format import AV_TRACK_ID, STEP_S, map_to_spec, read_map, read_scenario, spec_type
from service.occupancy.ground_truth import find_sample_files
from service.occupancy.readers.recording import RecordedTrack, Recording

__all__ = ["read_av2_sample"]


def read_av2_sample(path: Path, with_map: bool = True) -> Recording:
    """One sample folder (scenario parquet + log map archive) as a Recording, times = timestep * 0.1 s."""
    parquet, map_file = find_sample_files(Path(path))
    s = read_scenario(parquet)
    tracks = [
        RecordedTrack(
            track_id=t.track_id,
            type=spec_type(t.object_type, t.length_m),  # type: ignore[arg-type]
            t_s=(t.timestep * STEP_S).round(6),
            x=t.x,
            y=t.y,
            heading=t.heading,
            vx=t.vx,
            vy=t.vy,
            length_m=t.length_m,
            width_m=t.width_m,
        )
        for t in s.tracks
    ]
    m = map_to_spec(read_map(map_file)) if with_map else None
    return Recording(recording_id=s.scenario_id, source="av2", tracks=tracks, map=m, ego_id=AV_TRACK_ID)
