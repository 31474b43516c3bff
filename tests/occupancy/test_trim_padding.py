"""Serving cuts the features' padding: the same outputs (to float rounding), less work."""

from __future__ import annotations

import numpy as np
import torch

from service.occupancy.features import collate, scene_features, trim_padding
from service.occupancy.learned import LearnedPredictor
from service.occupancy.networks import ModelConfig, OccupancyNet
from service.occupancy.networks.model import feature_tensors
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


def test_the_encoder_gives_the_same_numbers_on_the_cut_batch() -> None:
    torch.manual_seed(1)
    pred = LearnedPredictor(OccupancyNet(ModelConfig()))
    scenes = [_random_scene(s) for s in (35, 36)]
    feats = collate([scene_features(sc, pred.cfg.features) for sc in scenes])
    with torch.inference_mode():
        z_full, lat_full = pred.net.encoder(*feature_tensors(feats))
        z_cut, lat_cut = pred.net.encoder(*feature_tensors(trim_padding(feats)))
    torch.testing.assert_close(z_cut, z_full, rtol=0, atol=1e-5)
    torch.testing.assert_close(lat_cut, lat_full, rtol=0, atol=1e-5)
