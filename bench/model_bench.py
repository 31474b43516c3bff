"""Learned occupancy model: encoder and decoder (K = 6) forward passes, batch 1 and 16, single-threaded.

The model is the store's `production` one (or `--model NAME/VERSION`; an untrained network of
the default architecture when the store is empty, said so in the output). Inputs come from a
congested held-out test scene (`tests/occupancy/fixtures/heldout-mini`), repeated to fill the
batch. Also timed: encoder + decoder together at batch 1 (target <= 15 ms) and the whole served
`predict` (features, kinematic prior, drivable raster, network), on that scene and on the scene
of `pora bench serve`'s /pora request (32 participants, no map), with the served predict's
stages one by one at batch 1. Beside each, the paper's single-threaded CPU medians: encoder
38.1 ms, decoder 85.3 ms (whole heatmap model 123.4 ms).

The decoder's memory layout is measured on every run: the served channels-last copy against the
training (contiguous) layout, alternating call by call so that the machine's drift hits both
alike. oneDNN picks its kernels by ISA, so which layout is faster is a property of the CPU; the
JSON records the ratio beside the machine's facts (docs/model.md, Speed).
"""

from __future__ import annotations

import argparse
import copy
import statistics
import sys
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch

from bench.common import machine, print_table, time_call, write_results

PAPER_MS = {"encoder": 38.1, "decoder": 85.3, "encoder+decoder": 123.4}
TARGET_MS = {"encoder+decoder": 15.0}
SCENE = (
    Path(__file__).resolve().parent.parent
    / "tests/occupancy/fixtures/heldout-mini"
    / "gen-priority-4way-congested-s1-t0000710-v72"
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", default="production", help="stored model to time (production or NAME/VERSION)")
    p.add_argument("--repeats", type=int, default=50, help="timed calls per case (after 5 warm-up calls)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (the targets are single-threaded)")
    p.add_argument("--scene", type=Path, default=SCENE, help="an Argoverse 2 sample folder to take the scene from")
    p.add_argument(
        "--against",
        default=None,
        metavar="NAME/VERSION",
        help="also time this stored model's encoder + decoder at batch 1, alternating call by call with --model's, "
        "and report the ratio (issue 15: pora-occupancy/2 within 1.3x of /1 in the same run)",
    )


def _serve_scene() -> Any:
    """The scene of `pora bench serve`'s /pora request: the AV and 31 others, no map."""
    import numpy as np

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # the tests' scene builders

    from bench.risk_bench import _scene
    from service.contract.schemas import Scene

    return Scene.model_validate(_scene(np.random.default_rng(0), m=31))


def _stages(pred: Any, scene: Any) -> dict[str, Callable[[], object]]:
    """The served predict's stages at batch 1, each on its own (what `LearnedPredictor._context` chains)."""
    import numpy as np

    from service.occupancy import context
    from service.occupancy.context import drivable_channel, quantised_logits
    from service.occupancy.features import collate, scene_features
    from service.occupancy.kinematic import kinematic_heatmaps
    from service.occupancy.learned import model_grid
    from service.occupancy.networks.model import feature_tensors
    from service.occupancy.scene_arrays import scene_arrays, scene_tracks

    cfg = pred.cfg
    grid = model_grid(cfg)
    times = [(k + 1) * cfg.dt_s for k in range(cfg.steps)]
    tracks = scene_tracks(scene)
    arrays = scene_arrays(scene, tracks)
    frame = (float(arrays.ego.x[0]), float(arrays.ego.y[0]), float(arrays.ego.heading[0]))
    frame_grid = grid.with_frame(*frame)
    heat = kinematic_heatmaps(arrays, frame_grid, times)
    logits = np.empty((cfg.steps, cfg.rows, cfg.cols), dtype=np.float32)
    inputs, prior, drivable = pred._inputs([scene])

    def raster_new_frame() -> object:
        context._DRIVABLE.clear()  # a frame not seen before: the raster is drawn
        return drivable_channel(scene, grid, arrays)

    def network() -> object:
        with torch.inference_mode():
            return torch.sigmoid(pred.net(inputs, prior, drivable))

    return {
        "stage: scene read + motion fit": lambda: scene_arrays(scene, scene_tracks(scene)),
        "stage: features": lambda: feature_tensors(collate([scene_features(scene, cfg.features, tracks, frame)])),
        "stage: kinematic prior": lambda: kinematic_heatmaps(arrays, frame_grid, times),
        # As served (context.kinematic_prior_logits): quantised and looked up in one pass, in place.
        "stage: prior logits": lambda: quantised_logits(heat, pred._prior_table(), logits),
        "stage: drivable raster (cached)": lambda: drivable_channel(scene, grid, arrays),
        "stage: drivable raster (new frame)": raster_new_frame,
        "stage: network + sigmoid": network,
    }


def layout_ab(
    served: torch.nn.Module, z: torch.Tensor, prior: torch.Tensor, drivable: torch.Tensor, repeats: int
) -> dict[str, Any]:
    """Median ms of the served (channels-last) decoder and a contiguous copy, calls alternating."""
    from service.occupancy.networks.decoder import Generator

    assert isinstance(served, Generator)
    contiguous = Generator(served.cfg).eval()
    contiguous.load_state_dict(copy.deepcopy(served.state_dict()))
    pair = {"channels_last": served, "contiguous": contiguous}
    times: dict[str, list[float]] = {k: [] for k in pair}
    with torch.inference_mode():
        for g in pair.values():
            for _ in range(3):
                g(z, prior, drivable)
        for i in range(repeats):
            order = list(pair.items()) if i % 2 else list(pair.items())[::-1]
            for name, g in order:
                t = time.perf_counter()
                g(z, prior, drivable)
                times[name].append((time.perf_counter() - t) * 1e3)
    med = {k: statistics.median(v) for k, v in times.items()}
    return {
        "channels_last_median_ms": med["channels_last"],
        "contiguous_median_ms": med["contiguous"],
        "contiguous_over_channels_last": med["contiguous"] / med["channels_last"],
        "served_layout": "channels_last" if served.nhwc else "contiguous",
        "repeats": repeats,
    }


def encdec_ab(nets: Mapping[str, tuple[torch.nn.Module, tuple[Any, ...]]], repeats: int) -> dict[str, Any]:
    """Median ms of each model's encoder + decoder at batch 1 on its own inputs, calls alternating."""
    times: dict[str, list[float]] = {k: [] for k in nets}
    with torch.inference_mode():
        for net, inp in nets.values():
            for _ in range(3):
                net(*inp)
        for i in range(repeats):
            order = list(nets.items()) if i % 2 else list(nets.items())[::-1]
            for name, (net, inp) in order:
                t = time.perf_counter()
                net(*inp)
                times[name].append((time.perf_counter() - t) * 1e3)
    med = {k: statistics.median(v) for k, v in times.items()}
    a, b = list(med)
    return {"median_ms": med, "ratio": med[a] / med[b], "ratio_of": f"{a} / {b}", "repeats": repeats}


def main(args: argparse.Namespace) -> int:
    from model_store.store import ModelStore
    from service.occupancy.features import collate, scene_features
    from service.occupancy.grid import GridSpec
    from service.occupancy.ground_truth import load_sample
    from service.occupancy.learned import LearnedPredictor, model_grid
    from service.occupancy.networks import ModelConfig, OccupancyNet
    from service.occupancy.networks.model import feature_tensors

    torch.set_num_threads(args.threads)
    store = ModelStore()
    if store.models():
        from service.occupancy.stored import load_predictor

        pred = load_predictor(args.model)
        label = f"{pred.name}/{pred.version}"
    else:
        pred = LearnedPredictor(OccupancyNet(ModelConfig()), "untrained", "-")
        label = "untrained default architecture (the store is empty)"
    net, cfg = pred.net, pred.cfg
    scene, _, _ = load_sample(args.scene, history_steps=cfg.features.history_steps)
    feats = scene_features(scene, cfg.features)
    results: dict[str, dict[str, Any]] = {}
    rows = []
    for batch in (1, 16):
        scenes = [scene] * batch
        inputs = feature_tensors(collate([feats] * batch))
        _, prior, drivable = pred._inputs(scenes)
        with torch.inference_mode():
            z, _ = net.encoder(*inputs)

            def enc(inputs: tuple[torch.Tensor, ...] = inputs) -> object:
                with torch.inference_mode():
                    return net.encoder(*inputs)

            def dec(z: torch.Tensor = z, prior: torch.Tensor = prior, drivable: torch.Tensor = drivable) -> object:
                with torch.inference_mode():
                    return net.generator(z, prior, drivable)

            def both(
                inputs: tuple[torch.Tensor, ...] = inputs,
                prior: torch.Tensor = prior,
                drivable: torch.Tensor = drivable,
            ) -> object:
                with torch.inference_mode():
                    return net(inputs, prior, drivable)

        cases: dict[str, Callable[[], object]] = {"encoder": enc, "decoder": dec, "encoder+decoder": both}
        grid: GridSpec = model_grid(cfg)
        times = [(k + 1) * cfg.dt_s for k in range(cfg.steps)]

        def served(scenes: list[Any] = scenes, grid: GridSpec = grid, times: list[float] = times) -> object:
            return pred.predict(scenes, grid, times)

        cases["served predict"] = served
        if batch == 1:
            serve_scene = _serve_scene()

            def served_serve(sc: Any = serve_scene, grid: GridSpec = grid, times: list[float] = times) -> object:
                return pred.predict([sc], grid, times)

            cases["served predict, /pora scene (32, no map)"] = served_serve
            cases.update(_stages(pred, scene))
        reps_ab = args.repeats if batch == 1 else max(6, args.repeats // 5)
        ab = layout_ab(net.generator, z, prior, drivable, reps_ab)
        results[f"decoder_layout_b{batch}"] = {**ab, "batch": batch}
        for layout in ("channels_last", "contiguous"):
            rows.append(
                {
                    "case": f"decoder, {layout.replace('_', '-')} (A/B)",
                    "batch": batch,
                    "median_ms": ab[f"{layout}_median_ms"],
                    "per_scene_ms": ab[f"{layout}_median_ms"] / batch,
                }
            )
        for name, fn in cases.items():
            reps = args.repeats if batch == 1 else max(5, args.repeats // 5)
            r = time_call(fn, repeats=reps, warmup=3)
            key = f"{name}_b{batch}"
            paper = PAPER_MS.get(name)
            results[key] = {
                **r,
                "batch": batch,
                "paper_ms": paper,
                "paper_over_ours": paper / r["median_ms"] if paper and batch == 1 else None,
                "target_ms": TARGET_MS.get(name) if batch == 1 else None,
            }
            rows.append(
                {
                    "case": name,
                    "batch": batch,
                    "median_ms": r["median_ms"],
                    "p95_ms": r["p95_ms"],
                    "per_scene_ms": r["median_ms"] / batch,
                    "paper_ms (b1)": paper,
                    "target_ms": results[key]["target_ms"],
                }
            )
    if args.against:
        from service.occupancy.stored import load_predictor as _load

        ref = _load(args.against)
        ref_label = f"{ref.name}/{ref.version}"
        pair = {}
        for lab, p in ((label, pred), (ref_label, ref)):
            f_in = feature_tensors(collate([scene_features(scene, p.cfg.features)]))
            _, pr, dr = p._inputs([scene])
            pair[lab] = (p.net, (f_in, pr, dr))
        results["encoder+decoder_against_b1"] = encdec_ab(pair, args.repeats)
        for lab, ms in results["encoder+decoder_against_b1"]["median_ms"].items():
            rows.append({"case": f"encoder+decoder A/B: {lab}", "batch": 1, "median_ms": ms, "per_scene_ms": ms})
    params = sum(p.numel() for p in net.parameters())
    payload = {
        "model": label,
        "parameters": params,
        "steps": cfg.steps,
        "grid": [cfg.rows, cfg.cols],
        "scene": str(args.scene.name),
        "participants": len(scene.participants),
        "machine": machine(),
        "results": results,
    }
    out = write_results("model", payload)
    print(
        f"model {label}: {params} parameters, K = {cfg.steps}, {cfg.rows} x {cfg.cols}; "
        f"scene {args.scene.name} ({len(scene.participants)} participants); torch threads {args.threads}"
    )
    print_table(rows, ["case", "batch", "median_ms", "p95_ms", "per_scene_ms", "paper_ms (b1)", "target_ms"])
    if args.against:
        ab = results["encoder+decoder_against_b1"]
        print(f"encoder + decoder, alternating: {ab['ratio_of']} = {ab['ratio']:.3f}")
    print(f"-> {out}")
    return 0
