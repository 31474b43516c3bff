"""Serving cuts the features' padding: the same outputs (to float rounding), less work.

Cutting padding changes the lengths of the attention's sums (the masked keys add exact zeros,
but the kernels block and order the rest differently), so the outputs agree to float32 rounding
only; the tolerance is that rounding as modelled in `tests/float_bounds.py`, element by element.
"""

from __future__ import annotations

import numpy as np
import torch

from service.occupancy.features import collate, scene_features, trim_padding
from service.occupancy.learned import LearnedPredictor
from service.occupancy.networks import ModelConfig, OccupancyNet
from service.occupancy.networks.model import feature_tensors
from tests.float_bounds import as_float64, modelled_rounding_std, paths_tolerance
from tests.occupancy.test_scene_vectorised import _random_scene


def test_the_cut_keeps_every_real_row_of_every_scene() -> None:
    cfg = ModelConfig().features
    scenes = [_random_scene(s) for s in (31, 32, 33)]
    feats = [scene_features(sc, cfg) for sc in scenes]
    full, cut = collate(feats), trim_padding(collate(feats))
    assert cut.agents.shape[1] <= full.agents.shape[1] and cut.polylines.shape[1] <= full.polylines.shape[1]
    # Nothing real is lost, and what is cut was all padding.
    assert full.agent_mask[:, cut.agents.shape[1] :].sum() == 0
    assert full.polyline_mask[:, cut.polylines.shape[1] :].sum() == 0
    np.testing.assert_array_equal(cut.agents, full.agents[:, : cut.agents.shape[1]])
    last_agent = max(int(np.flatnonzero(m.any(-1))[-1]) for m in full.agent_mask if m.any())
    assert cut.agents.shape[1] == last_agent + 1


def test_a_scene_without_map_keeps_one_masked_polyline_slot() -> None:
    sc = _random_scene(34)
    sc = sc.model_copy(update={"map": None})
    cut = trim_padding(collate([scene_features(sc, ModelConfig().features)]))
    assert cut.polylines.shape[1] == 1 and not cut.polyline_mask.any()


def _encoder_case() -> tuple[LearnedPredictor, tuple[torch.Tensor, ...], tuple[torch.Tensor, ...]]:
    torch.manual_seed(1)
    pred = LearnedPredictor(OccupancyNet(ModelConfig()))
    scenes = [_random_scene(s) for s in (35, 36)]
    feats = collate([scene_features(sc, pred.cfg.features) for sc in scenes])
    return pred, feature_tensors(feats), feature_tensors(trim_padding(feats))


def _tolerances(pred: LearnedPredictor, full: tuple[torch.Tensor, ...]) -> list[torch.Tensor]:
    _, std = modelled_rounding_std(pred.net.encoder, lambda enc: list(enc(*as_float64(full))))
    return [paths_tolerance(s**2).float() for s in std]


def test_the_encoder_gives_the_same_numbers_on_the_cut_batch() -> None:
    pred, full, cut = _encoder_case()
    with torch.inference_mode():
        z_full, lat_full = pred.net.encoder(*full)
        z_cut, lat_cut = pred.net.encoder(*cut)
    tol_z, tol_lat = _tolerances(pred, full)
    assert bool(((z_cut - z_full).abs() <= tol_z).all()), float(((z_cut - z_full).abs() / tol_z).max())
    assert bool(((lat_cut - lat_full).abs() <= tol_lat).all())


def test_the_tolerance_rejects_a_slightly_moved_participant() -> None:
    # The counter-test: one real agent's position feature off by 1e-4 (about a millimetre in the
    # scaled units) in the cut batch is a real difference, and the rounding tolerance rejects it.
    pred, full, cut = _encoder_case()
    agents = cut[2].clone()
    agents[0, 1, -1, 0] += 1e-4
    moved = (*cut[:2], agents, *cut[3:])
    with torch.inference_mode():
        z_full, _ = pred.net.encoder(*full)
        z_moved, _ = pred.net.encoder(*moved)
    tol_z, _ = _tolerances(pred, full)
    assert bool(((z_moved - z_full).abs() > tol_z).any())
