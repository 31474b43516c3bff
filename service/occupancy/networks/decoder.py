"""The GAN decoder (paper, "Decoder: GAN-based Occupancy Heatmap Generator"): G(z_k) -> H_k, and D.

G upsamples a latent map z_k [C, hw, hw] (3x3 conv + pixel shuffle, x2 per stage) to a coarse
feature map, then one 1x1 conv + pixel shuffle the rest of the way to three full-resolution
maps (a, b, c). The logit of each cell is

    logit = b + (gain + a) * prior_logit + (w_drivable + c) * drivable + bias_k

where `prior_logit` is the prior heatmap's clipped logit (constant -clip = "nothing known",
as during GAN pretraining from noise) and `drivable` is +1 on the drivable area, -1 off it and 0
where the map is unknown. So G can reproduce, sharpen, shift or suppress the analytic prior per
cell, and learn occupancy on its own where there is none. Everything at full resolution is
pointwise, which keeps G at a few ms on one CPU thread (transposed convolutions and 3x3 convs
at 192 x 192 are not). D is a strided-conv classifier of single heatmaps (probabilities).

Gated (`ModelConfig.gate`, `pora-occupancy/2`): a fourth map d gives a per-cell gate and the
logit is the prior's plus the gated correction,

    logit = prior_logit + g * (b + a * prior_logit + (w_drivable + c) * drivable + bias_k),
    g = sigmoid(d + gate_bias)

so G departs from the prior only where it opens the gate, and a residual penalty on the
probability it moves, (H - H_prior)^2 (`training.phases.supervised_loss`), makes every departure
pay. With the last layer and w_drivable, bias_k at zero the correction is 0 and the output is the
prior's logit exactly.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn.utils.parametrizations import spectral_norm

from service.occupancy.networks.config import ModelConfig

__all__ = ["Discriminator", "Generator", "pixel_shuffle", "pixel_shuffle_nhwc"]

FULL_RES_MAPS = 3  # a (prior scale), b (own occupancy), c (drivable scale)
GATED_MAPS = 4  # the same and d (the gate's logit)


def pixel_shuffle(x: torch.Tensor, r: int) -> torch.Tensor:
    """torch.pixel_shuffle as a view + permute (three times faster on CPU for small channel counts)."""
    b, c, h, w = x.shape
    return x.view(b, c // (r * r), r, r, h, w).permute(0, 1, 4, 2, 5, 3).reshape(b, c // (r * r), h * r, w * r)


def pixel_shuffle_nhwc(x: torch.Tensor, r: int, channels_last_out: bool = True) -> torch.Tensor:
    """`pixel_shuffle` of a channels-last tensor, in one copy; the result channels-last too, or contiguous.

    The same numbers as `pixel_shuffle` (element for element); only the memory layout differs.
    """
    b, c, h, w = x.shape
    c_out = c // (r * r)
    cells = x.permute(0, 2, 3, 1).view(b, h, w, c_out, r, r)  # channels-last memory seen as [B, H, W, C', i, j]
    if channels_last_out:
        return cells.permute(0, 1, 4, 2, 5, 3).reshape(b, h * r, w * r, c_out).permute(0, 3, 1, 2)
    return cells.permute(0, 3, 1, 4, 2, 5).reshape(b, c_out, h * r, w * r)


class _Shuffle(nn.Module):
    def __init__(self, r: int, last: bool = False):
        super().__init__()
        self.r = r
        self.last = last  # the last shuffle hands the full-resolution maps on in the standard layout
        self.nhwc = False  # set by Generator.use_channels_last

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.nhwc:
            return pixel_shuffle_nhwc(x, self.r, channels_last_out=not self.last)
        return pixel_shuffle(x, self.r)


class Generator(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        c = cfg.latent_channels
        layers: list[nn.Module] = [nn.Conv2d(c, c, 3, padding=1), nn.LeakyReLU(0.2)]
        for out in cfg.decoder_channels:
            layers += [nn.Conv2d(c, 4 * out, 3, padding=1), _Shuffle(2), nn.LeakyReLU(0.2)]
            c = out
        hw = cfg.latent_hw * 2 ** len(cfg.decoder_channels)
        factor = cfg.rows // hw
        if hw * factor != cfg.rows or hw * factor != cfg.cols:
            raise ValueError(f"latent {cfg.latent_hw} x 2^{len(cfg.decoder_channels)} does not tile {cfg.rows}")
        self.maps = GATED_MAPS if cfg.gate else FULL_RES_MAPS
        last = nn.Conv2d(cfg.head_channels, self.maps * factor**2, 1)
        layers += [
            nn.Conv2d(c, cfg.head_channels, 3, padding=1),
            nn.LeakyReLU(0.2),
            last,
            _Shuffle(factor, last=True),
        ]
        self.up = nn.Sequential(*layers)
        # Zero-initialised last layer: an untrained G reproduces the prior exactly (a residual start).
        nn.init.zeros_(last.weight)
        assert last.bias is not None
        nn.init.zeros_(last.bias)
        self.gain = nn.Parameter(torch.ones(()))
        self.w_drivable = nn.Parameter(torch.zeros(()))
        self.bias = nn.Parameter(torch.zeros(cfg.steps))
        if cfg.gate:
            self.gate_bias = nn.Parameter(torch.zeros(()))  # g = 0.5 where d = 0
        self.nhwc = False

    def use_channels_last(self) -> Generator:
        """Run the upsampling convs in channels-last layout (for serving; training keeps the default).

        oneDNN's direct convolution is much faster in that layout on this CPU (the 24 -> 64 channel
        conv at 24 x 24: 2.3 -> 0.6 ms), and the shuffles then move channels-last data with one copy
        each. The same numbers to float rounding (up to ~1e-5 in the logits; tested).
        """
        self.nhwc = True
        for m in self.up:
            if isinstance(m, nn.Conv2d):
                m.weight.data = m.weight.data.contiguous(memory_format=torch.channels_last)
            elif isinstance(m, _Shuffle):
                m.nhwc = True
        return self

    def forward(self, z: torch.Tensor, prior_logit: torch.Tensor, drivable: torch.Tensor) -> torch.Tensor:
        """z [B, K, C, hw, hw], prior_logit [B, K, R, C], drivable [B, R, C] -> logits [B, K, R, C]."""
        if self.cfg.gate:
            return self.gated(z, prior_logit, drivable)[0]
        a, own, c = self._maps(z, prior_logit).unbind(dim=2)
        k = z.shape[1]
        return (
            own + (self.gain + a) * prior_logit + (self.w_drivable + c) * drivable[:, None] + self.bias[:k, None, None]
        )

    def _maps(self, z: torch.Tensor, prior_logit: torch.Tensor) -> torch.Tensor:
        b, k = z.shape[:2]
        x = z.flatten(0, 1)
        return self.up(x.contiguous(memory_format=torch.channels_last) if self.nhwc else x).view(
            b, k, self.maps, *prior_logit.shape[2:]
        )

    def gated(
        self, z: torch.Tensor, prior_logit: torch.Tensor, drivable: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(logits, the gated correction g * delta) [B, K, R, C] of the gated form (module docstring)."""
        if not self.cfg.gate:
            raise ValueError("gated(): this generator has no gate (ModelConfig.gate is False)")
        a, own, c, d = self._maps(z, prior_logit).unbind(dim=2)
        k = z.shape[1]
        delta = own + a * prior_logit + (self.w_drivable + c) * drivable[:, None] + self.bias[:k, None, None]
        correction = torch.sigmoid(d + self.gate_bias) * delta
        return prior_logit + correction, correction

    def noise(
        self, batch: int, generator: torch.Generator | None = None, device: str | torch.device = "cpu"
    ) -> torch.Tensor:
        """Latent noise z ~ N(0, I) shaped like the encoder's z: [B, K, C, hw, hw]."""
        c = self.cfg
        return torch.randn(
            batch, c.steps, c.latent_channels, c.latent_hw, c.latent_hw, generator=generator, device=device
        )


class Discriminator(nn.Module):
    """Single heatmaps [B, R, C] in [0, 1] -> real/fake logits [B].

    Conditional (the default, `context=True`): D also sees the frame's context, the kinematic
    prior's logit and the drivable channel, so G is pushed towards heatmaps that are realistic
    *for that scene's prior and map* rather than realistic in general.
    """

    def __init__(self, cfg: ModelConfig, channels: tuple[int, ...] = (8, 16, 32, 32, 32), context: bool = True):
        super().__init__()
        self.context = context
        self.clip = cfg.prior_logit_clip
        layers: list[nn.Module] = []
        c = 3 if context else 1
        for out in channels:
            layers += [spectral_norm(nn.Conv2d(c, out, 4, stride=2, padding=1)), nn.LeakyReLU(0.2)]
            c = out
        self.body = nn.Sequential(*layers)
        self.out = spectral_norm(nn.Linear(c, 1))

    def forward(
        self, h: torch.Tensor, prior_logit: torch.Tensor | None = None, drivable: torch.Tensor | None = None
    ) -> torch.Tensor:
        x = h[:, None]
        if self.context:
            assert prior_logit is not None and drivable is not None
            x = torch.cat([x, prior_logit[:, None] / self.clip, drivable[:, None]], dim=1)
        f = self.body(x)
        return self.out(f.mean(dim=(2, 3)))[:, 0]
