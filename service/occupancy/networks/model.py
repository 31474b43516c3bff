"""Encoder + generator as one module, and the context channels both training and serving build."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from service.occupancy.features import SceneFeatures
from service.occupancy.networks.config import ModelConfig
from service.occupancy.networks.decoder import Generator
from service.occupancy.networks.encoder import Encoder

__all__ = ["OccupancyNet", "feature_tensors", "prior_logits", "quantize_prior"]

PRIOR_LEVELS = 255


def quantize_prior(p: np.ndarray) -> np.ndarray:
    """Kinematic probabilities -> uint8 on a square-root scale (what the dataset cache stores)."""
    return np.rint(np.sqrt(np.clip(p, 0.0, 1.0)) * PRIOR_LEVELS).astype(np.uint8)


def prior_logits(q: torch.Tensor | None, shape: tuple[int, ...], clip: float) -> torch.Tensor:
    """uint8 sqrt-quantised prior [B, K, R, C] -> clipped logits; None -> "nothing known" (-clip)."""
    if q is None:
        return torch.full(shape, -clip)
    p = (q.float() / PRIOR_LEVELS) ** 2
    p = p.clamp(1e-6, 1 - 1e-6)
    return torch.logit(p).clamp(-clip, clip)


def feature_tensors(f: SceneFeatures, device: str | torch.device = "cpu") -> tuple[torch.Tensor, ...]:
    """A collated SceneFeatures as the encoder's six input tensors."""
    return tuple(
        torch.as_tensor(np.asarray(getattr(f, n)), device=device)
        for n in ("ego", "ego_mask", "agents", "agent_mask", "polylines", "polyline_mask")
    )


class OccupancyNet(nn.Module):
    """H = sigmoid(G(E(scene)), prior, drivable); `forward` returns the logits [B, K, R, C]."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = Encoder(cfg)
        self.generator = Generator(cfg)

    def forward(
        self, inputs: tuple[torch.Tensor, ...], prior_logit: torch.Tensor, drivable: torch.Tensor
    ) -> torch.Tensor:
        z, _ = self.encoder(*inputs)
        return self.generator(z, prior_logit, drivable)

    def forward_gated(
        self, inputs: tuple[torch.Tensor, ...], prior_logit: torch.Tensor, drivable: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(logits, gated correction) of a gated model (`Generator.gated`)."""
        z, _ = self.encoder(*inputs)
        return self.generator.gated(z, prior_logit, drivable)

    def encode(self, inputs: tuple[torch.Tensor, ...]) -> torch.Tensor:
        """The served latent: Z mean-pooled over its rows, [B, d_model]."""
        return self.latents(inputs)[1]

    def latents(self, inputs: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, torch.Tensor]:
        """(z [B, K, C, hw, hw], the served latent [B, d_model]) from one encoder pass."""
        z, latent = self.encoder(*inputs)
        return z, latent.mean(dim=1)
