"""The served decoder runs its convs channels-last; it must give the numbers of the training layout."""

from __future__ import annotations

import copy

import pytest
import torch

from service.occupancy.networks import ModelConfig
from service.occupancy.networks.decoder import Generator, pixel_shuffle, pixel_shuffle_nhwc


@pytest.mark.parametrize("r", [2, 4])
def test_nhwc_shuffle_is_the_same_permutation(r: int) -> None:
    x = torch.randn(3, 5 * r * r, 7, 6)
    ref = pixel_shuffle(x, r)
    assert torch.equal(ref, torch.pixel_shuffle(x, r))
    cl = x.contiguous(memory_format=torch.channels_last)
    as_cl = pixel_shuffle_nhwc(cl, r)
    assert as_cl.is_contiguous(memory_format=torch.channels_last)
    assert torch.equal(as_cl, ref)
    flat = pixel_shuffle_nhwc(cl, r, channels_last_out=False)
    assert flat.is_contiguous()
    assert torch.equal(flat, ref)


def test_channels_last_generator_matches_the_training_layout() -> None:
    torch.manual_seed(0)
    g = Generator(ModelConfig()).eval()
    with torch.no_grad():
        for p in g.parameters():  # the last conv starts at zero: give every layer real weights
            p.normal_(0, 0.2)
    served = copy.deepcopy(g).use_channels_last()
    z = g.noise(2)
    prior = torch.randn(2, g.cfg.steps, g.cfg.rows, g.cfg.cols)
    drivable = torch.randint(-1, 2, (2, g.cfg.rows, g.cfg.cols)).float()
    with torch.inference_mode():
        ref = g(z, prior, drivable)
        out = served(z, prior, drivable)
    assert out.shape == ref.shape
    assert out.is_contiguous()
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-4)
    assert not torch.equal(ref, torch.zeros_like(ref))
