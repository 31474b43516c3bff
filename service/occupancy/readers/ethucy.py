"""ETH/UCY pedestrian recordings (`data/real/eth-ucy/*.txt`, the raw all_data files).

Tab-separated, no header, one row per (frame, pedestrian): `frame_id`, `pedestrian_id`, `x`,
`y` (m, a fixed world frame per scene). Frames advance by 10 per annotated step of 0.4 s
(2.5 Hz): t_s = frame_id / 10 * 0.4. Pedestrians only; no map, heading or velocity (derived from
positions by the service). A file has no recording vehicle: a scene is seen from one of its
pedestrians (`to_scene(..., ego_id=...)`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from service.occupancy.readers.recording import RecordedTrack, Recording

__all__ = ["FRAME_STEP", "STEP_S", "read_ethucy"]

FRAME_STEP = 10  # frame ids per annotated step
STEP_S = 0.4  # seconds per annotated step


def read_ethucy(path: Path) -> Recording:
    """One file as a Recording of pedestrians (track ids as in the file)."""
    raw = np.loadtxt(path, dtype=np.float64, ndmin=2)
    if raw.shape[1] != 4:
        raise ValueError(f"{path}: expected 4 tab-separated columns (frame, id, x, y), got {raw.shape[1]}")
    order = np.lexsort((raw[:, 0], raw[:, 1]))
    raw = raw[order]
    ids = raw[:, 1]
    cut = np.flatnonzero(ids[1:] != ids[:-1]) + 1
    tracks = []
    for a, b in zip(np.concatenate([[0], cut]), np.concatenate([cut, [len(ids)]]), strict=True):
        rows = raw[a:b]
        t = np.round(rows[:, 0] / FRAME_STEP * STEP_S, 6)
        keep = np.concatenate([[True], np.diff(t) > 0])
        rows, t = rows[keep], t[keep]
        tid = f"p{int(rows[0, 1])}"
        tracks.append(RecordedTrack(tid, "pedestrian", t, rows[:, 2].copy(), rows[:, 3].copy()))
    return Recording(recording_id=Path(path).stem, source="eth-ucy", tracks=tracks, map=None, ego_id=None)
