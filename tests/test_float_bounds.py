"""The rounding model behind the numeric tolerances holds against exact (float64) arithmetic."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from tests.float_bounds import LAMBDA, U32, conv_chain_rounding_var, gamma


def _chain() -> nn.Sequential:
    torch.manual_seed(4)
    net = nn.Sequential(nn.Conv2d(8, 16, 3, padding=1), nn.LeakyReLU(0.2), nn.Conv2d(16, 4, 3, padding=1))
    with torch.no_grad():
        for p in net.parameters():
            p.normal_(0, 0.3)
    return net


def test_a_float32_run_stays_within_the_modelled_rounding_of_exact() -> None:
    net = _chain()
    x = torch.randn(2, 8, 20, 20)
    with torch.inference_mode():
        got = net(x).double()
        exact, var = conv_chain_rounding_var(net, x)
    sigma = var.sqrt()
    assert bool(((got - exact).abs() <= LAMBDA * sigma).all())
    # The model is not vacuous: it is within two orders of magnitude of the rounding that happens.
    assert float((got - exact).abs().max()) > 1e-2 * float((LAMBDA * sigma).max())


def test_the_modelled_rounding_rejects_a_half_precision_run() -> None:
    # Rounding every weight to bfloat16 (u = 2^-8) is a real, if small, defect for a float32 path.
    net = _chain()
    x = torch.randn(2, 8, 20, 20)
    with torch.inference_mode():
        exact, var = conv_chain_rounding_var(net, x)
        for p in net.parameters():
            p.copy_(p.to(torch.bfloat16).float())
        got = net(x).double()
    assert bool(((got - exact).abs() > LAMBDA * var.sqrt()).any())


def test_gamma_is_highams() -> None:
    assert gamma(1) == pytest.approx(U32 / (1 - U32))
    assert gamma(1000) == pytest.approx(1000 * U32, rel=1e-4)
    with pytest.raises(ValueError):
        gamma(2**24)
    assert math.erfc(LAMBDA / math.sqrt(2)) < 2e-15  # the false-alarm rate LAMBDA stands for
