"""The served decoder runs its convs channels-last; it must give the numbers of the training layout.

The two layouts run the same convolutions with other blocking and vector widths (oneDNN picks
its kernels per CPU), so they agree only up to float32 rounding. The tolerance is the a priori
bound of `tests/float_bounds.py`, computed element by element from the network's own weights
and activations, not a figure measured on one CPU.
"""

from __future__ import annotations

import copy

import pytest
import torch

from service.occupancy.networks import ModelConfig
from service.occupancy.networks.decoder import FULL_RES_MAPS, Generator, pixel_shuffle, pixel_shuffle_nhwc
from tests.float_bounds import ROUNDING_VAR, conv_chain_rounding_var, paths_tolerance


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


def _random_generator() -> Generator:
    torch.manual_seed(0)
    g = Generator(ModelConfig()).eval()
    with torch.no_grad():
        for p in g.parameters():  # the last conv starts at zero: give every layer real weights
            p.normal_(0, 0.2)
    return g


def _inputs(g: Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    torch.manual_seed(1)
    z = g.noise(2)
    prior = torch.randn(2, g.cfg.steps, g.cfg.rows, g.cfg.cols)
    drivable = torch.randint(-1, 2, (2, g.cfg.rows, g.cfg.cols)).float()
    return z, prior, drivable


def _logit_tolerance(g: Generator, z: torch.Tensor, prior: torch.Tensor, drivable: torch.Tensor) -> torch.Tensor:
    """Elementwise tolerance on |logits(layout A) - logits(layout B)|: G's conv chain's rounding
    variance (tests/float_bounds.py), then the pointwise head `own + (gain + a) prior + (w_d + c) drivable
    + bias`: each map's error scaled by its factor, plus the head's own six roundings on the exact terms."""
    b, k = z.shape[:2]
    maps, var = conv_chain_rounding_var(g.up, z.flatten(0, 1))
    shape = (b, k, FULL_RES_MAPS, *prior.shape[2:])
    (a, own, c), (v_a, v_own, v_c) = maps.view(shape).unbind(2), var.view(shape).unbind(2)
    p, d = prior.double(), drivable.double()[:, None]
    gain, w_d, bias = g.gain.double(), g.w_drivable.double(), g.bias.double()[:k, None, None]
    carried = v_own + p**2 * v_a + d**2 * v_c
    terms = own.abs() + (gain + a).abs() * p.abs() + (w_d + c).abs() * d.abs() + bias.abs()
    return paths_tolerance(carried + 6 * ROUNDING_VAR * terms**2)


def test_channels_last_generator_matches_the_training_layout() -> None:
    g = _random_generator()
    served = copy.deepcopy(g).use_channels_last()
    z, prior, drivable = _inputs(g)
    with torch.inference_mode():
        ref = g(z, prior, drivable)
        out = served(z, prior, drivable)
        tol = _logit_tolerance(g, z, prior, drivable)
    assert out.shape == ref.shape
    assert out.is_contiguous()
    assert not torch.equal(ref, torch.zeros_like(ref))
    diff = (out.double() - ref.double()).abs()
    worst = float((diff / tol).max())
    assert worst <= 1.0, f"the layouts differ by {worst:.3g} x the float32 rounding tolerance"


def test_the_bound_rejects_a_perturbed_weight() -> None:
    # The counter-test: a defect as small as one of the first conv's 9,216 weights off by 2 % (a stale or
    # partly updated copy of the weights) exceeds the tolerance somewhere.
    g = _random_generator()
    served = copy.deepcopy(g).use_channels_last()
    first = served.up[0]
    assert isinstance(first, torch.nn.Conv2d)
    with torch.no_grad():
        first.weight[3, 5, 1, 1] *= 1.02
    z, prior, drivable = _inputs(g)
    with torch.inference_mode():
        diff = (served(z, prior, drivable).double() - g(z, prior, drivable).double()).abs()
        tol = _logit_tolerance(g, z, prior, drivable)
    assert bool((diff > tol).any())


def test_the_bound_rejects_swapped_output_channels() -> None:
    # A layout bug that permutes channels (the classic NHWC/NCHW mix-up in a shuffle) is rejected.
    g = _random_generator()
    served = copy.deepcopy(g).use_channels_last()
    last = served.up[-2]
    assert isinstance(last, torch.nn.Conv2d)
    with torch.no_grad():
        last.weight[[0, 1]] = last.weight[[1, 0]].clone()
        assert last.bias is not None
        last.bias[[0, 1]] = last.bias[[1, 0]].clone()
    z, prior, drivable = _inputs(g)
    with torch.inference_mode():
        diff = (served(z, prior, drivable).double() - g(z, prior, drivable).double()).abs()
        tol = _logit_tolerance(g, z, prior, drivable)
    assert bool((diff > tol).any())
