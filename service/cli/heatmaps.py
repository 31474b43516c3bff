"""`pora heatmaps SCENE.json`: predict the K heatmaps of a scene; JSON on stdout or a PNG picture."""

from __future__ import annotations

import argparse
import sys

from pydantic import ValidationError

from service.cli.io import invalid_request, read_json
from service.cli.serving_engine import add_model_argument, engine_from_args
from service.contract.limits import check_limits
from service.contract.schemas import HeatmapsRequest
from service.occupancy.plot import heatmaps_png
from service.occupancy.polylines import admit_map

__all__ = ["register"]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "heatmaps",
        help="predict occupancy heatmaps for a scene (JSON or PNG)",
        description=(
            "Read a scene (SPEC section 4) or a HeatmapsRequest ({'scene': ..., 'predictor', 'steps', 'dt_s', "
            "'grid', 'encoding', 'candidates'}) and print the heatmap set JSON (SPEC section 5), or with --png "
            "draw the K frames over the map with the participants (and the request's candidates)."
        ),
    )
    p.add_argument("scene", help="scene or HeatmapsRequest JSON file, or - for standard input")
    p.add_argument("--png", metavar="FILE", help="write a picture of the K frames instead of printing JSON")
    p.add_argument("--predictor", help="predictor name (default: the served model)")
    p.add_argument("--steps", type=int, help="K, the number of heatmaps (default 6)")
    p.add_argument("--dt", type=float, dest="dt_s", help="seconds between heatmaps (default 0.5)")
    p.add_argument("--encoding", choices=["base64-f32", "base64-f16", "nested"], default="base64-f32")
    add_model_argument(p)
    p.set_defaults(func=_run)


def _request(path: str, args: argparse.Namespace) -> HeatmapsRequest:
    raw = read_json(path)
    body = raw if isinstance(raw, dict) and "scene" in raw else {"scene": raw}
    for key in ("predictor", "steps", "dt_s"):
        if getattr(args, key) is not None:
            body[key] = getattr(args, key)
    body.setdefault("encoding", args.encoding)
    try:
        req = HeatmapsRequest.model_validate(body)
    except ValidationError as exc:
        raise invalid_request(exc) from None
    check_limits(req)
    return admit_map(req)


def _run(args: argparse.Namespace) -> int:
    req = _request(args.scene, args)
    engine = engine_from_args(args)
    pred = engine.predict([req.scene], req.predictor, req.steps, req.dt_s, req.grid)[0]
    if args.png:
        png = heatmaps_png(
            pred.array,
            pred.grid,
            pred.times_s,
            req.scene,
            candidates=req.candidates,
            title=f"{engine.model_info(req.predictor).name}: {req.scene.scene_id or ''}",
        )
        with open(args.png, "wb") as f:
            f.write(png)
        print(f"wrote {args.png}", file=sys.stderr)
        return 0
    resp = engine.heatmaps(req, prediction=pred)
    sys.stdout.write(resp.model_dump_json() + "\n")
    return 0
