"""sumo2argo: SUMO floating-car data (fcd-output) into the Argoverse 2 layout.

The paper's standalone converter: read a network and an FCD file recorded at 10 Hz
(`sumo --fcd-output F --step-length 0.1`, or `--device.fcd.period 0.1`), slide an 11 s window
with stride S over it and write, per window and focal vehicle, the same sample layout as
`pora sim dataset`. FCD positions are front bumpers (SUMO's convention); they are moved back
half a length along the heading to the footprint centre. Lengths, widths and classes come from
the vTypes of `--routes` files where given, else from the FCD `length`/`width` attributes
where present, else from the SPEC defaults of the type guessed from the vType id.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from service.contract.schemas import DEFAULT_FOOTPRINTS
from sim_client.dataset import SampleCutter
from sim_client.runner import VCLASS_TYPES, sumo_angle_to_heading
from sim_client.windows import WindowBuffer

__all__ = ["convert", "read_fcd", "read_vtypes"]

_STEP = 0.1


def read_vtypes(route_files: Sequence[Path]) -> dict[str, tuple[float, float, str]]:
    """vType id -> (length, width, SPEC type) from route/additional files."""
    out: dict[str, tuple[float, float, str]] = {}
    for f in route_files:
        for _ev, el in ET.iterparse(str(f)):
            if el.tag == "vType":
                vclass = el.get("vClass", "passenger")
                spec = VCLASS_TYPES.get(vclass, "unknown")
                d_len, d_wid = DEFAULT_FOOTPRINTS[spec]
                out[el.get("id", "")] = (float(el.get("length", d_len)), float(el.get("width", d_wid)), spec)
            el.clear()
    return out


def _guess(type_id: str) -> str:
    t = type_id.lower()
    for key, spec in (
        ("bus", "bus"),
        ("truck", "truck"),
        ("trailer", "truck"),
        ("moto", "motorcyclist"),
        ("bike", "cyclist"),
        ("bicycle", "cyclist"),
        ("ped", "pedestrian"),
    ):
        if key in t:
            return spec
    return "vehicle"


def read_fcd(
    fcd_file: Path, vtypes: dict[str, tuple[float, float, str]] | None = None
) -> Iterator[tuple[float, dict[str, Any]]]:
    """(time, arrays) per FCD timestep: ids, centres, headings, speeds, lanes, lane positions, sizes, types."""
    vtypes = vtypes or {}
    for _ev, el in ET.iterparse(str(fcd_file)):
        if el.tag != "timestep":
            continue
        t = float(el.get("time", "0"))
        ids: list[str] = []
        rows: list[tuple[float, float, float, float, float, float, float]] = []
        lanes: list[str] = []
        types: list[str] = []
        for v in el:
            if v.tag not in ("vehicle", "person"):
                continue
            tid = v.get("type", "")
            spec = "pedestrian" if v.tag == "person" else vtypes.get(tid, (0.0, 0.0, _guess(tid)))[2]
            d_len, d_wid = DEFAULT_FOOTPRINTS[spec]
            length, width = (
                vtypes[tid][:2] if tid in vtypes else (float(v.get("length", d_len)), float(v.get("width", d_wid)))
            )
            ids.append(v.get("id", ""))
            rows.append(
                (
                    float(v.get("x", "nan")),
                    float(v.get("y", "nan")),
                    float(v.get("angle", "0")),
                    float(v.get("speed", "0")),
                    float(v.get("pos", "0")),
                    length,
                    width,
                )
            )
            lanes.append(v.get("lane", v.get("edge", "")))
            types.append(spec)
        el.clear()
        a = np.array(rows, dtype=np.float64).reshape(-1, 7)
        heading = sumo_angle_to_heading(a[:, 2])
        front = a[:, :2]
        if any(tp == "pedestrian" for tp in types):  # persons are reported at their centre
            back = np.array([0.0 if tp == "pedestrian" else 0.5 for tp in types])
        else:
            back = np.full(len(types), 0.5)
        centre = front - (back * a[:, 5])[:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
        yield (
            t,
            {
                "ids": ids,
                "xy": centre,
                "heading": heading,
                "speed": a[:, 3],
                "lanes": lanes,
                "lane_pos": a[:, 4],
                "length": a[:, 5],
                "width": a[:, 6],
                "types": types,
            },
        )


def convert(
    net_file: Path,
    fcd_file: Path,
    out: Path,
    window_s: float = 11.0,
    stride_s: float = 1.0,
    focal_per_window: int = 1,
    route_files: Sequence[Path] = (),
    name: str | None = None,
    seed: int = 0,
    radius_m: float = 100.0,
) -> list[dict[str, Any]]:
    """Convert an FCD file; returns the written samples' records."""
    if abs(window_s - 11.0) > 1e-9:
        raise ValueError("the Argoverse 2 layout needs 11 s windows (5 s observed, 6 s future)")
    out.mkdir(parents=True, exist_ok=True)
    cutter = SampleCutter(
        out,
        net_file,
        name or fcd_file.name.split(".")[0],
        "fcd",
        seed,
        np.random.default_rng(seed),
        max(1, round(stride_s / _STEP)),
        focal_per_window,
        cooldown_steps=0,
        warmup_s=-1e18,
        radius_m=radius_m,
    )
    buf = WindowBuffer()
    last_t: float | None = None
    samples: list[dict[str, Any]] = []
    for t, s in read_fcd(fcd_file, read_vtypes(route_files)):
        if last_t is not None and abs(t - last_t - _STEP) > 1e-6:
            raise ValueError(
                f"{fcd_file}: timesteps {last_t} -> {t}: the FCD must be recorded every 0.1 s "
                "(sumo --step-length 0.1, or --device.fcd.period 0.1)"
            )
        last_t = t
        buf.push(
            s["ids"], s["xy"], s["heading"], s["speed"], s["lanes"], s["lane_pos"], s["length"], s["width"], s["types"]
        )
        if cutter.due(buf, t):
            samples += cutter.cut(buf, t)
    return samples
