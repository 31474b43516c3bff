"""Batches for training: one or more caches, a deterministic train/validation split, torch tensors."""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from collections.abc import Set as AbstractSet
from dataclasses import dataclass

import numpy as np
import torch

from service.occupancy.networks.model import prior_logits
from service.training.cache import CachedDataset, sample_scenarios

__all__ = ["Batch", "Pool", "held_out_ids", "non_finite_ids", "to_batch"]


@dataclass
class Batch:
    inputs: tuple[torch.Tensor, ...]  # the encoder's six tensors
    prior_logit: torch.Tensor  # [B, K, R, C]
    drivable: torch.Tensor  # [B, R, C], +1 / -1 / 0
    target: torch.Tensor  # [B, K, R, C] in {0, 1}
    valid: torch.Tensor | None = None  # [B, R, C] cells the loss counts (None: all); augmentation sets it


def to_batch(b: dict[str, np.ndarray], clip: float, use_prior: bool, device: torch.device) -> Batch:
    inputs = tuple(
        torch.as_tensor(b[k], device=device)
        for k in ("ego", "ego_mask", "agents", "agent_mask", "polylines", "polyline_mask")
    )
    target = torch.as_tensor(b["target"], device=device)
    q = torch.as_tensor(b["prior"], device=device) if use_prior else None
    return Batch(
        inputs,
        prior_logits(q, tuple(target.shape), clip).to(device),
        torch.as_tensor(b["drivable"], device=device),
        target,
    )


def held_out_ids(train: Sequence[CachedDataset], held: Sequence[CachedDataset]) -> tuple[list[str], set[str]]:
    """The networks of the `held` sets (early stopping on "a held-out network") and the ids of the `train`
    samples simulated on them, by the datasets' manifests: those samples must not be trained on, or the
    stopping set (and an evaluation on it) is not held out."""
    networks = {str(s) for d in held for s in d.info.get("scenarios", [])}
    ids: set[str] = set()
    if networks:
        for d in train:
            ids |= {sid for sid, scen in sample_scenarios(d.info).items() if scen in networks}
    return sorted(networks), ids


def non_finite_ids(caches: Sequence[CachedDataset]) -> set[str]:
    """The ids of the samples with a non-finite encoder input (`CachedDataset.non_finite`)."""
    return {c.ids[i] for c in caches for i in c.non_finite()}


def _is_val(sample_id: str, fraction: float) -> bool:
    return (zlib.crc32(sample_id.encode()) % 10_000) < fraction * 10_000


class Pool:
    """Samples from several caches; `train` / `val` are (cache, index) lists split by sample-id hash.

    `vehicle_only` filters the training samples only; validation always uses the whole split. `drop_ids`
    leaves samples out of both (`held_out_ids`: the stopping sets' networks).
    """

    def __init__(
        self,
        caches: Sequence[CachedDataset],
        val_fraction: float,
        vehicle_only: bool = False,
        drop_ids: AbstractSet[str] = frozenset(),
    ):
        self.caches = list(caches)
        self.train: list[tuple[int, int]] = []
        self.val: list[tuple[int, int]] = []
        for ci, c in enumerate(self.caches):
            allowed = set(c.vehicle_targets().tolist()) if vehicle_only else set(range(len(c)))
            for i, sid in enumerate(c.ids):
                if sid in drop_ids:  # neither trained nor validated on (a held-out network's sample)
                    continue
                # The validation split is the same whatever the filter, so every phase's curve is comparable.
                if _is_val(sid, val_fraction):
                    self.val.append((ci, i))
                elif i in allowed:
                    self.train.append((ci, i))
        if not self.train:
            raise ValueError("no training samples left after the validation split / vehicle filter")
        if not self.val:  # a tiny dataset: validate on the training samples rather than not at all
            self.val = self.train[: max(1, len(self.train) // 10)]

    @classmethod
    def validation_only(cls, caches: Sequence[CachedDataset]) -> Pool:
        """Every sample of `caches` as validation (a stopping set: never trained on)."""
        pool = cls.__new__(cls)
        pool.caches = list(caches)
        pool.train = []
        pool.val = [(ci, i) for ci, c in enumerate(pool.caches) for i in range(len(c))]
        if not pool.val:
            raise ValueError("a stopping set without samples")
        return pool

    def fetch(self, picks: Sequence[tuple[int, int]]) -> dict[str, np.ndarray]:
        parts = []
        for ci in sorted({p[0] for p in picks}):
            parts.append(self.caches[ci].batch(np.array([i for c, i in picks if c == ci])))
        return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}

    def sample(self, rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
        idx = rng.choice(len(self.train), size=min(n, len(self.train)), replace=False)
        return self.fetch([self.train[i] for i in idx])
