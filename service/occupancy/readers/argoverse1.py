"""Argoverse 1 motion forecasting: `data/real/argoverse1/forecasting.parquet` (the 3,900 CSVs in one file).

One row per (scenario, track, timestep): `scenario_id`, `city`, `track_id`, `object_type`
(`AV` the recording vehicle, `AGENT` the focal track, `OTHERS`), `timestep` (0-49), `t_s`
(seconds since the scenario's first timestamp; irregular, use it rather than timestep * 0.1),
`x`, `y` (city frame, m). No map, heading, velocity or size: the service derives heading and
velocity from positions, and footprints are the type defaults. `AV` and `AGENT` are vehicles;
`OTHERS` are any tracked object and read as `unknown`. The present is timestep 19 (2 s
observed, 3 s future).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from service.contract.schemas import ParticipantType
from service.occupancy.readers.recording import RecordedTrack, Recording

__all__ = ["OBSERVED_STEPS", "iter_argoverse1", "t0_of"]

OBSERVED_STEPS = 20  # timesteps 0-19 observed
_TYPES: dict[str, ParticipantType] = {"AV": "vehicle", "AGENT": "vehicle", "OTHERS": "unknown"}


def t0_of(rec: Recording) -> float:
    """The present of an Argoverse 1 scenario: the AV's time at timestep 19."""
    return float(rec.track(rec.ego_id or "").t_s[OBSERVED_STEPS - 1])


def iter_argoverse1(path: Path, scenarios: set[str] | None = None, limit: int | None = None) -> Iterator[Recording]:
    """Recordings in file order (numeric scenario order), optionally only `scenarios`, at most `limit`."""
    f = pq.ParquetFile(str(path))
    need = {"scenario_id", "city", "track_id", "object_type", "timestep", "t_s", "x", "y"}
    missing = need - set(f.schema_arrow.names)
    if missing:
        raise ValueError(f"{path}: not the Argoverse 1 forecasting parquet, missing {sorted(missing)}")
    done = 0
    carry = None
    for g in range(f.num_row_groups):
        table = f.read_row_group(g)
        if scenarios is not None:
            table = table.filter(pc.is_in(table.column("scenario_id"), value_set=pa.array(sorted(scenarios))))
        if carry is not None:
            table = pa.concat_tables([carry, table])
        if table.num_rows == 0:
            carry = None
            continue
        sid = table.column("scenario_id").to_numpy(zero_copy_only=False)
        cut = np.flatnonzero(sid[1:] != sid[:-1]) + 1
        starts = np.concatenate([[0], cut])
        # the last scenario of a row group may continue in the next one
        last = int(starts[-1])
        carry = table.slice(last) if g < f.num_row_groups - 1 else None
        ends = np.concatenate([cut, [table.num_rows]])
        spans = list(zip(starts, ends, strict=True))
        if carry is not None:
            spans = spans[:-1]
        for a, b in spans:
            yield _recording(table.slice(int(a), int(b - a)))
            done += 1
            if limit is not None and done >= limit:
                return
    if carry is not None and carry.num_rows:
        yield _recording(carry)


def _recording(t: pa.Table) -> Recording:
    cols = {c: t.column(c).to_numpy(zero_copy_only=False) for c in ("track_id", "object_type", "t_s", "x", "y")}
    sid = str(t.column("scenario_id")[0].as_py())
    city = str(t.column("city")[0].as_py())
    ids = cols["track_id"]
    order = np.lexsort((cols["t_s"], ids))
    ids = ids[order]
    cut = np.flatnonzero(ids[1:] != ids[:-1]) + 1
    tracks = []
    ego = ""
    for a, b in zip(np.concatenate([[0], cut]), np.concatenate([cut, [len(ids)]]), strict=True):
        rows = order[a:b]
        ts = cols["t_s"][rows].astype(np.float64)
        keep = np.concatenate([[True], np.diff(ts) > 0])  # a repeated timestamp is one state
        rows, ts = rows[keep], ts[keep]
        role = str(cols["object_type"][rows[0]])
        kind = _TYPES.get(role, "unknown")
        if role == "AV":
            ego = str(ids[a])
        tracks.append(
            RecordedTrack(str(ids[a]), kind, ts, cols["x"][rows].astype(np.float64), cols["y"][rows].astype(np.float64))
        )
    return Recording(recording_id=f"{city}-{sid}", source="argoverse1", tracks=tracks, map=None, ego_id=ego or None)
