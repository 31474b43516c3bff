"""Training augmentation on cached batches: rotations and reflections of the ego frame, track noise,
dropped agents (issue 15, item 4).

A frame change q' = R(theta) S q (S = diag(1, -1) for a reflection across the ego's heading,
the identity otherwise) about the ego at t0 is applied to everything the model sees and is scored
on, consistently:

* tracks (ego and agents): positions (x, y), heading (cos, sin) and velocity (vx, vy) rotate and
  reflect; length, width, time and type do not;
* map polylines: points and unit directions;
* grids (prior logits, drivable channel, targets): each cell of the new grid takes the value at
  S R(-theta) of its centre in the old grid (nearest cell, so targets stay 0/1 and prior logits
  stay on their 256 levels). A reflection alone is an exact flip of the rows (the grid is
  symmetric in y); cells whose source lies off the old grid are unknown: prior "nothing known"
  (-clip), drivable 0, target 0, and `valid` False so the loss leaves them out.

The distances between participants and the ego do not change, so the features' nearest-N
selection is the same set. Track noise is Gaussian on the positions and velocities of valid
states. A dropped agent is masked out of the encoder's input only: the prior channel and the
target keep it, so the model learns not to erase prior mass where the encoder sees nobody
(a missed detection), which is what "never worse than the prior" asks of it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from service.occupancy.features import POS_SCALE_M, SPEED_SCALE_MPS
from service.training.data import Batch

__all__ = ["AugmentConfig", "augment", "frame_transform", "transform_frame"]


@dataclass(frozen=True)
class AugmentConfig:
    rotate_deg: float = 0.0  # each sample's frame is rotated by U(-rotate_deg, rotate_deg) (0: never)
    reflect_p: float = 0.0  # probability of a reflection across the ego's heading
    track_noise_m: float = 0.0  # sigma of the noise on track positions, m (velocities: track_noise_mps)
    track_noise_mps: float = 0.0  # sigma of the noise on track velocities, m/s
    drop_agent_p: float = 0.0  # probability that an agent is left out of the encoder's input

    @property
    def active(self) -> bool:
        return bool(
            self.rotate_deg or self.reflect_p or self.track_noise_m or self.track_noise_mps or self.drop_agent_p
        )


def _rotate_pairs(x: torch.Tensor, cols: tuple[tuple[int, int], ...], m: torch.Tensor) -> torch.Tensor:
    """x [B, ..., F]: each column pair (i, j) mapped by the per-sample 2x2 matrix m [B, 2, 2]."""
    out = x.clone()
    shape = (x.shape[0],) + (1,) * (x.dim() - 2)
    for i, j in cols:
        a, b = x[..., i], x[..., j]
        out[..., i] = m[:, 0, 0].view(shape) * a + m[:, 0, 1].view(shape) * b
        out[..., j] = m[:, 1, 0].view(shape) * a + m[:, 1, 1].view(shape) * b
    return out


TRACK_PAIRS = ((0, 1), (2, 3), (4, 5))  # (x, y), (cos h, sin h), (vx, vy)
POLY_PAIRS = ((0, 1), (2, 3))  # (x, y), (dx, dy)


def frame_transform(theta: torch.Tensor, reflect: torch.Tensor) -> torch.Tensor:
    """Per sample [B, 2, 2]: R(theta) S, S = diag(1, -1) where `reflect`."""
    c, s = torch.cos(theta), torch.sin(theta)
    sy = torch.where(reflect, -1.0, 1.0).to(theta.dtype)
    return torch.stack([torch.stack([c, -s * sy], -1), torch.stack([s, c * sy], -1)], -2)


def _resample(
    grids: torch.Tensor, m: torch.Tensor, x_min: float, y_min: float, res: float, fill: float
) -> torch.Tensor:
    """grids [B, C, R, Cols]: new cell value = old value at M^-1 (centre) (nearest); off-grid -> fill."""
    rows, cols = grids.shape[-2:]
    dev = grids.device
    xs = x_min + (torch.arange(cols, device=dev, dtype=torch.float32) + 0.5) * res
    ys = y_min + (torch.arange(rows, device=dev, dtype=torch.float32) + 0.5) * res
    yy, xx = torch.meshgrid(ys, xs, indexing="ij")
    inv = torch.linalg.inv(m.float())  # [B, 2, 2]
    sx = inv[:, 0, 0, None, None] * xx + inv[:, 0, 1, None, None] * yy
    sy = inv[:, 1, 0, None, None] * xx + inv[:, 1, 1, None, None] * yy
    gx = (sx - x_min) / (cols * res) * 2 - 1
    gy = (sy - y_min) / (rows * res) * 2 - 1
    g = torch.stack([gx, gy], -1)
    out = F.grid_sample(grids - fill, g, mode="nearest", padding_mode="zeros", align_corners=False)
    return out + fill


def transform_frame(
    b: Batch, theta: torch.Tensor, reflect: torch.Tensor, grid: tuple[float, float, float], clip: float
) -> Batch:
    """`b` seen in the frame q' = R(theta) S q per sample (theta [B] rad, reflect [B] bool); `grid` is
    (x_min, y_min, resolution_m). Tracks, polylines, prior logits, drivable channel and targets alike."""
    ego, ego_mask, agents, agent_mask, polys, poly_mask = b.inputs
    dev = ego.device
    m = frame_transform(theta, reflect).to(dev)
    ego = _rotate_pairs(ego, TRACK_PAIRS, m)
    agents = _rotate_pairs(agents, TRACK_PAIRS, m)
    polys = _rotate_pairs(polys, POLY_PAIRS, m)
    prior, drivable, target, valid = b.prior_logit, b.drivable, b.target, b.valid
    if bool((theta != 0).any()):
        x_min, y_min, res = grid
        k = prior.shape[1]
        ones = torch.ones_like(drivable) if valid is None else valid.to(drivable.dtype)
        stack = torch.cat([target, drivable[:, None], ones[:, None]], dim=1)
        prior = _resample(prior, m, x_min, y_min, res, -clip)  # off the old grid: "nothing known"
        rest = _resample(stack, m, x_min, y_min, res, 0.0)
        target, drivable, valid = rest[:, :k], rest[:, k], rest[:, k + 1] > 0.5
    else:  # reflections alone: the grid is symmetric in y, so each is an exact flip of the rows
        flip = reflect.to(dev)[:, None, None, None]
        prior = torch.where(flip, prior.flip(-2), prior)
        target = torch.where(flip, target.flip(-2), target)
        drivable = torch.where(flip[:, 0], drivable.flip(-2), drivable)
        if valid is not None:
            valid = torch.where(flip[:, 0], valid.flip(-2), valid)
    return Batch((ego, ego_mask, agents, agent_mask, polys, poly_mask), prior, drivable, target, valid)


def augment(
    b: Batch,
    cfg: AugmentConfig,
    gen: torch.Generator,
    grid: tuple[float, float, float],
    clip: float,
) -> Batch:
    """An augmented copy of `b` (module docstring); `grid` is (x_min, y_min, resolution_m)."""
    if not cfg.active:
        return b
    n = b.target.shape[0]
    theta = (torch.rand(n, generator=gen) * 2 - 1) * math.radians(cfg.rotate_deg)
    reflect = torch.rand(n, generator=gen) < cfg.reflect_p
    if cfg.rotate_deg or cfg.reflect_p:
        b = transform_frame(b, theta, reflect, grid, clip)
    ego, ego_mask, agents, agent_mask, polys, poly_mask = b.inputs
    dev = ego.device
    if cfg.track_noise_m or cfg.track_noise_mps:
        sig = torch.tensor(
            [cfg.track_noise_m / POS_SCALE_M] * 2 + [0.0, 0.0] + [cfg.track_noise_mps / SPEED_SCALE_MPS] * 2
        ).to(dev)

        def noisy(x: torch.Tensor) -> torch.Tensor:
            noise = torch.randn(*x.shape[:-1], 6, generator=gen).to(dev) * sig
            on = (x[..., 6:7] > 0.5).to(x.dtype)  # valid states only
            out = x.clone()
            out[..., :6] = x[..., :6] + noise * on
            return out

        ego, agents = noisy(ego), noisy(agents)
    if cfg.drop_agent_p:
        keep = (torch.rand(agents.shape[:2], generator=gen) >= cfg.drop_agent_p).to(dev)
        agent_mask = agent_mask & keep[..., None]
        agents = agents * keep[..., None, None].to(agents.dtype)
    return Batch((ego, ego_mask, agents, agent_mask, polys, poly_mask), b.prior_logit, b.drivable, b.target, b.valid)
