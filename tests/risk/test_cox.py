"""The Cox factor, the one test of its formula: P*_k = P_k(C) exp(beta dP_k) / exp(beta).

Both PORA backends and the calibration apply it through `service.risk.cox`; their own tests
check them against each other and against the loop reference, not the formula again.
"""

from __future__ import annotations

import math

import pytest
import torch

from service.risk.cox import cox_gain, cox_gain_at, cox_scale


@pytest.mark.parametrize("beta", [0.0, 0.5, 1.0, 3.7])
@pytest.mark.parametrize(("h_prev", "h_now"), [(0.0, 0.0), (0.2, 0.9), (0.9, 0.2), (1.0, 0.0), (0.0, 1.0)])
def test_gain_times_scale_is_the_spec_formula(beta: float, h_prev: float, h_now: float) -> None:
    spec = math.exp(beta * (h_now - h_prev)) / math.exp(beta)
    assert cox_gain_at(h_now - h_prev, beta) * cox_scale(beta) == pytest.approx(spec, rel=1e-12)
    lattice = cox_gain(torch.tensor([h_now], dtype=torch.float64), torch.tensor([h_prev], dtype=torch.float64), beta)
    assert float(lattice[0]) * cox_scale(beta) == pytest.approx(spec, rel=1e-12)
    assert 0.0 < spec <= 1.0 + 1e-12  # dP in [-1, 1], beta >= 0: the normalisation keeps P* a probability


def test_a_participant_that_stays_put_is_discounted_by_e_to_the_beta() -> None:
    assert cox_gain_at(0.0, 2.0) * cox_scale(2.0) == pytest.approx(math.exp(-2.0))


def test_a_tensor_beta_broadcasts_over_the_lattice() -> None:
    h_now, h_prev = torch.tensor([[0.5, 1.0]], dtype=torch.float64), torch.zeros(1, 2, dtype=torch.float64)
    betas = torch.tensor([0.0, 1.0], dtype=torch.float64)[:, None]
    assert torch.allclose(cox_gain(h_now, h_prev, betas), torch.exp(betas * h_now))
