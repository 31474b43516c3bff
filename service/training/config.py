"""Every training hyperparameter, one documented dataclass field each (CleanRL style).

`PhaseConfig` holds what all phases share; the phase-specific knobs have their own fields with
the defaults the shipped model was trained with. `pora train <phase> --help` lists them all:
each field is a command-line flag (`--batch-size 8`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

from service.training.augment import AugmentConfig

__all__ = ["PHASES", "PhaseConfig"]

PHASES = ("decoder-gan", "encoder", "finetune-decoder", "end-to-end")


@dataclass
class PhaseConfig:
    """One training phase."""

    steps: int = 1000  # optimiser steps
    batch_size: int = 8  # scenes per step (each gives K heatmaps)
    lr: float = 1e-3  # Adam learning rate (generator / trained modules)
    lr_discriminator: float = 2e-4  # Adam learning rate of D (decoder-gan only)
    gan_beta1: float = 0.5  # Adam beta1 for both GAN players (decoder-gan only)
    gan_conditional: bool = True  # G and D see each frame's kinematic prior + drivable area (False: noise only)
    weight_decay: float = 0.0  # AdamW weight decay
    grad_clip: float = 1.0  # global gradient-norm clip
    warmup_steps: int = 50  # linear learning-rate warm-up, then cosine decay to lr_final_fraction * lr
    lr_final_fraction: float = 0.05  # learning rate at the last step, as a fraction of lr
    penalty_lambda: float = 0.0  # drivable-area penalty weight: lambda * mean over cells of H * [not drivable]
    vehicle_only: bool = False  # train only on samples whose perspective participant is a vehicle (D_filtered)
    loss: str = "bce"  # the main supervised loss: "bce" (mean over cells) or "brier" (mean of (H - y)^2)
    residual_lambda: float = 0.0  # gated models: lambda * mean over cells of (H - H_prior)^2, toward the prior
    soft_iou_weight: float = 0.0  # adds w * (1 - soft-IoU), the batch's soft-IoU per waypoint then averaged
    stop_on: str = "loss"  # early stopping score: "loss" (the main loss / the prior's) or "metrics" (soft-IoU, PR-AUC)
    rotate_deg: float = 0.0  # augmentation: each sample's ego frame rotated by U(-this, this) degrees
    reflect_p: float = 0.0  # augmentation: probability of a reflection across the ego's heading
    track_noise_m: float = 0.0  # augmentation: sigma of the noise on track positions (m)
    track_noise_mps: float = 0.0  # augmentation: sigma of the noise on track velocities (m/s)
    drop_agent_p: float = 0.0  # augmentation: probability an agent is left out of the encoder's input
    patience: int = 0  # early stopping: evaluations without a better stopping score before stopping (0: never)
    init_transfer: bool = False  # --init: take only the encoder and the decoder's body (the output layer stays 0)
    seed: int = 0  # seeds torch, numpy and the batch order
    device: str = "auto"  # "auto" (CUDA when present, else CPU), "cpu", "cuda"
    threads: int = 1  # torch CPU threads (the machine is shared)
    val_fraction: float = 0.05  # share of the training dataset held back for validation (by sample id hash)
    val_samples: int = 48  # validation samples scored at each evaluation
    eval_every: int = 100  # steps between validation passes (also at the last step)
    ckpt_every: int = 100  # steps between resumable checkpoints
    log_every: int = 10  # steps between CSV / TensorBoard rows

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def augmentation(self) -> AugmentConfig:
        return AugmentConfig(
            self.rotate_deg, self.reflect_p, self.track_noise_m, self.track_noise_mps, self.drop_agent_p
        )


# The phase defaults of `pora train pipeline` (the shipped model): overrides of PhaseConfig per phase.
PHASE_DEFAULTS: dict[str, dict[str, Any]] = {
    "decoder-gan": {"steps": 100, "batch_size": 2, "lr": 2e-4},
    "encoder": {"steps": 500, "batch_size": 4, "lr": 1e-3},
    "finetune-decoder": {"steps": 300, "batch_size": 4, "lr": 5e-4, "penalty_lambda": 1.0, "vehicle_only": True},
    "end-to-end": {"steps": 300, "batch_size": 4, "lr": 2e-4, "penalty_lambda": 5.0, "vehicle_only": True},
}
# pora-occupancy/2 (issue 15): one end-to-end phase on the fitted prior with the gated decoder, from /1's
# encoder and decoder body (its output layer zero, so training starts at the prior), augmentation, the
# residual and drivable penalties, and early stopping on the held-out network and the real validation splits.
V2_DEFAULTS: dict[str, Any] = {
    "steps": 2400,
    "batch_size": 4,
    "lr": 5e-4,
    "warmup_steps": 50,
    "penalty_lambda": 1.0,
    "residual_lambda": 0.5,
    "rotate_deg": 15.0,
    "reflect_p": 0.5,
    "track_noise_m": 0.1,
    "track_noise_mps": 0.2,
    "drop_agent_p": 0.1,
    "patience": 6,
    "eval_every": 100,
    "val_samples": 40,
    "init_transfer": True,
}
# The end-to-end baseline (paper: same architecture, no pretraining, no fine-tuning): BCE only, from scratch,
# for as many supervised steps as the pipeline's supervised phases together.
BASELINE_DEFAULTS: dict[str, Any] = {"steps": 1100, "batch_size": 4, "lr": 1e-3}
