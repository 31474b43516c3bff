"""Float32 rounding-error bounds for tests that compare two floating-point paths.

Two implementations of one formula (another memory layout, blocking, batch or vector width)
differ only in the order and fusion of their roundings, and which kernel runs depends on the
CPU (oneDNN and OpenBLAS pick theirs by ISA). A tolerance must therefore follow from the
computation, not from what one CPU happened to produce.

Worst case (Higham, *Accuracy and Stability of Numerical Algorithms*, 2nd ed., 3.1): a dot
product of length n in any order, with or without FMA, is within gamma_n * sum_i |x_i w_i| of
exact, gamma_n = n u / (1 - n u), u = 2^-24. That bound is rigorous but, chained through a
deep network, it multiplies |W| * |x| layer after layer and ignores all cancellation: on the
decoder with random weights it allows errors larger than the logits themselves, so it could
reject nothing. (It stays useful for short computations: `gamma`.)

Probabilistic (Higham and Mary, "A new approach to probabilistic rounding error analysis",
SIAM J. Sci. Comput. 41(5), 2019): model each rounding as an independent, mean-zero relative
error of variance at most u^2 / 3 (uniform on [-u, u]). A dot product of length n then has a
rounding error of variance at most n (u^2 / 3) (sum_i |x_i w_i|)^2 (every partial sum is at
most that in magnitude), and an error e already in x passes through W with variance
W^2 * var(e). Chaining these gives a per-element standard deviation sigma; two paths round
independently, so their difference has standard deviation sqrt(2) sigma, and `LAMBDA` sigmas
make a false alarm over a million elements less likely than 1e-9 (Gaussian tail).
"""

from __future__ import annotations

import contextlib
import copy
import math
from collections.abc import Callable, Iterator

import torch
from torch import nn

__all__ = [
    "LAMBDA",
    "U32",
    "as_float64",
    "conv_chain_rounding_var",
    "gamma",
    "modelled_rounding_std",
    "paths_tolerance",
]

U32 = 2.0**-24  # unit roundoff of IEEE float32 (round to nearest)
ROUNDING_VAR = U32**2 / 3  # variance of one relative rounding error, uniform on [-u, u]
LAMBDA = 8.0  # P(|N(0, 1)| > 8) = 1.2e-15 per element


def gamma(n: int, u: float = U32) -> float:
    """Higham's gamma_n = n u / (1 - n u): the worst-case relative error of an n-term float sum."""
    if n * u >= 1:
        raise ValueError(f"n = {n} is too long for a meaningful bound at u = {u}")
    return n * u / (1 - n * u)


def as_float64(tensors: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, ...]:
    """Floating tensors to float64 (masks and indices unchanged): a network's inputs for the exact run."""
    return tuple(t.double() if t.is_floating_point() else t for t in tensors)


def paths_tolerance(var: torch.Tensor) -> torch.Tensor:
    """Elementwise tolerance on |path A - path B| given each path's rounding variance `var`."""
    return LAMBDA * torch.sqrt(2 * var)


def conv_chain_rounding_var(layers: nn.Sequential, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The exact output of `layers` on `x` (float64) and the variance of a float32 run's error.

    Supports the layers the decoder uses: Conv2d, LeakyReLU (1-Lipschitz; its product with the
    slope rounds once) and shape-only modules (pixel shuffles: exact permutations). For a conv
    with fan-in n (in_channels * kh * kw, plus one for the bias):

        var' = W^2 * var + (n + 1) (u^2 / 3) (|W| * |x| + |b|)^2

    `*` the convolution: the incoming error carried through the weights, then this layer's own
    n + 1 roundings (n - 1 additions, n products or FMAs, the bias), each on at most the layer's
    absolute sum of terms.
    """
    exact = x.double()
    var = torch.zeros_like(exact)
    for m in layers:
        if isinstance(m, nn.Conv2d):
            w = m.weight.detach().double()
            b = m.bias.detach().double() if m.bias is not None else None
            kw = {"stride": m.stride, "padding": m.padding, "dilation": m.dilation, "groups": m.groups}
            carried = nn.functional.conv2d(var, w * w, None, **kw)
            local = _affine_local_var(m, exact)
            exact = nn.functional.conv2d(exact, w, b, **kw)
            var = carried + local
        elif isinstance(m, nn.LeakyReLU):
            exact = nn.functional.leaky_relu(exact, m.negative_slope)
            var = var + ROUNDING_VAR * exact**2
        else:
            exact, var = m(exact), m(var)
    return exact, var


def _affine_local_var(m: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """The variance of one Linear's or Conv2d's own rounding on the exact input x (float64):
    (n + 1) (u^2 / 3) (|W| * |x| + |b|)^2, n the fan-in (n - 1 additions, n products, the bias)."""
    w = m.weight.detach().double().abs()
    b = m.bias.detach().double().abs() if getattr(m, "bias", None) is not None else None
    if isinstance(m, nn.Conv2d):
        n = w.shape[1] * w.shape[2] * w.shape[3]
        kw = {"stride": m.stride, "padding": m.padding, "dilation": m.dilation, "groups": m.groups}
        magnitude = nn.functional.conv2d(x.abs(), w, b, **kw)
    else:
        n = w.shape[1]
        magnitude = nn.functional.linear(x.abs(), w, b)
    return (n + 1) * ROUNDING_VAR * magnitude**2


def _layer_norm_local_var(m: nn.LayerNorm, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """LayerNorm's own rounding: the d-term mean and variance sums, then a handful of pointwise
    operations. The mean's error, up to d u mean|x|, is divided by the standard deviation, so it
    weighs most where the input is nearly constant."""
    d = math.prod(m.normalized_shape)
    dims = tuple(range(-len(m.normalized_shape), 0))
    std = x.var(dims, unbiased=False, keepdim=True).add(m.eps).sqrt()
    g = m.weight.detach().double().abs() if m.weight is not None else torch.ones((), dtype=x.dtype)
    through_mean = x.abs().mean(dims, keepdim=True) / std * g
    return (d + 6) * ROUNDING_VAR * (through_mean + y.abs()) ** 2


def _attention64(
    gen: torch.Generator,
) -> Callable[..., torch.Tensor]:
    """scaled_dot_product_attention in float64 with the float32 rounding of its two contractions
    injected: each score q.k / sqrt(d_h) (d_h terms) and each output sum_j w_j v_j (L terms, plus
    the softmax's normaliser)."""

    def attention(
        q: torch.Tensor,
        k: torch.Tensor,
        v: torch.Tensor,
        attn_mask: torch.Tensor | None = None,
        **kw: object,
    ) -> torch.Tensor:
        if kw:
            raise NotImplementedError(f"the rounding model does not cover attention options {sorted(kw)}")
        dh = q.shape[-1]
        scale = 1.0 / math.sqrt(dh)
        scores = q @ k.transpose(-1, -2) * scale
        mag = q.abs() @ k.abs().transpose(-1, -2) * scale
        scores = scores + _noise(gen, (dh + 1) * ROUNDING_VAR * mag**2)
        if attn_mask is not None:
            if attn_mask.dtype == torch.bool:
                scores = scores.masked_fill(~attn_mask, float("-inf"))
            else:
                scores = scores + attn_mask
        w = scores.softmax(-1)
        out = w @ v
        terms = w @ v.abs()
        return out + _noise(gen, (k.shape[-2] + 2) * ROUNDING_VAR * terms**2)

    return attention


def _noise(gen: torch.Generator, var: torch.Tensor) -> torch.Tensor:
    return torch.randn(var.shape, generator=gen, dtype=var.dtype, device=var.device) * var.sqrt()


@contextlib.contextmanager
def _injected(net: nn.Module, gen: torch.Generator) -> Iterator[None]:
    """Forward hooks adding each layer's modelled rounding to its output, and attention patched."""

    def hook(m: nn.Module, args: tuple[torch.Tensor, ...], y: torch.Tensor) -> torch.Tensor:
        x = args[0]
        if isinstance(m, (nn.Linear, nn.Conv2d)):
            var = _affine_local_var(m, x)
        elif isinstance(m, nn.LayerNorm):
            var = _layer_norm_local_var(m, x, y)
        else:  # pointwise activations (GELU's erf, LeakyReLU): a few roundings of the result
            var = 4 * ROUNDING_VAR * y**2
        return y + _noise(gen, var)

    handles = [
        m.register_forward_hook(hook)
        for m in net.modules()
        if isinstance(m, (nn.Linear, nn.Conv2d, nn.LayerNorm, nn.GELU, nn.LeakyReLU))
    ]
    real = nn.functional.scaled_dot_product_attention
    nn.functional.scaled_dot_product_attention = _attention64(gen)  # type: ignore[assignment]
    try:
        yield
    finally:
        nn.functional.scaled_dot_product_attention = real  # type: ignore[assignment]
        for h in handles:
            h.remove()


def modelled_rounding_std(
    net: nn.Module, run: Callable[[nn.Module], list[torch.Tensor]], samples: int = 32, seed: int = 0
) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """A network's exact outputs and the standard deviation of a float32 run's rounding error.

    For networks whose nonlinear layers (softmax, LayerNorm) make the variance recursion of
    `conv_chain_rounding_var` intractable, the same rounding model is sampled instead: `run`
    evaluates a float64 copy of `net` (it must cast its own inputs to float64) `samples` times
    with every layer's modelled float32 rounding injected as Gaussian noise, and the spread of
    the outputs around the noise-free run is the rounding error's standard deviation, carried
    through every later layer exactly as the network carries it. Ops the hooks do not see
    (residual additions, masked means, Fourier features) are pointwise, one or two roundings
    each, and are the same in both paths of every test that uses this (so they cancel).

    32 samples put the estimated sigma at 0.53 of the true one or above with probability
    1 - 1e-6 per element (chi-square, 32 degrees of freedom), so `LAMBDA` sigmas stay over four
    true ones even where the estimate is unluckily low.
    """
    net64 = copy.deepcopy(net).double().eval()
    gen = torch.Generator().manual_seed(seed)
    with torch.inference_mode():
        exact = [t.detach() for t in run(net64)]
        sq = [torch.zeros_like(t) for t in exact]
        with _injected(net64, gen):
            for _ in range(samples):
                for acc, noisy, e in zip(sq, run(net64), exact, strict=True):
                    acc += (noisy - e) ** 2
    return exact, [(acc / samples).sqrt() for acc in sq]
