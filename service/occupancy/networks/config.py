"""The architecture's hyperparameters: one dataclass, stored in every model manifest."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from service.occupancy.features import FeatureConfig

__all__ = ["ModelConfig"]


@dataclass(frozen=True)
class ModelConfig:
    """Encoder + decoder sizes. Defaults: small enough for < 15 ms single-threaded at batch 1."""

    d_model: int = 64  # embedding width of every attention layer (d_z in the paper)
    heads: int = 4  # attention heads
    track_layers: int = 1  # self-attention layers over time within each track
    scene_layers: int = 1  # self-attention layers across participants (traffic head) and polylines (map head)
    latent_hw: int = 12  # Z is a latent matrix of latent_hw^2 rows, one per coarse cell (16 x 16 fine cells)
    latent_channels: int = 32  # channels of each z_k (the generator's input: [latent_channels, hw, hw])
    decoder_channels: tuple[int, ...] = (24, 16)  # after each x2 upsampling stage (12 -> 24 -> 48)
    head_channels: int = 16  # channels of the last coarse (48 x 48) conv before the x4 shuffle to full resolution
    steps: int = 6  # K heatmaps
    dt_s: float = 0.5  # seconds between heatmaps
    rows: int = 192  # output grid (SPEC section 5 default)
    cols: int = 192
    resolution_m: float = 0.5
    x_min: float = -24.0
    y_min: float = -48.0
    prior: str = "kinematic"  # the head's prior channel: "kinematic" (today's), "fitted" (prior_spec), "none"
    prior_logit_clip: float = 8.0  # prior logits clipped to +-this; "no prior" is -clip everywhere
    prior_spec: str = ""  # prior "fitted": the stored fitted prior (NAME/VERSION, e.g. pora-prior/1)
    prior_sha256: str = ""  # prior "fitted": its tables' sha256 (a model is refused with another prior)
    gate: bool = False  # logit = prior + g * correction, g a learned per-cell gate (decoder.py); False: /1's form
    features: FeatureConfig = field(default_factory=FeatureConfig)

    def __post_init__(self) -> None:
        if self.prior not in ("kinematic", "fitted", "none"):
            raise ValueError(f"prior must be kinematic, fitted or none, got {self.prior!r}")
        if self.prior == "fitted" and not (self.prior_spec and self.prior_sha256):
            raise ValueError("prior 'fitted' needs prior_spec and prior_sha256")

    @property
    def uses_prior(self) -> bool:
        return self.prior != "none"

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["decoder_channels"] = list(self.decoder_channels)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        d = dict(d)
        d["decoder_channels"] = tuple(d["decoder_channels"])
        d["features"] = FeatureConfig(**d["features"])
        return cls(**d)
