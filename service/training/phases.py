"""The paper's modular training phases ("Modular Training Approach", "Training Procedure").

    decoder-gan       (i)   G and D from noise on ground-truth heatmaps (adversarial loss)
    encoder           (ii)  the encoder against the frozen decoder, BCE
    finetune-decoder  (iii) the decoder, encoder frozen, on vehicle targets (D_filtered) with
                            BCE + lambda * mean over cells of H * [not drivable]
    end-to-end        (iv)  both, from the previous weights (optional fine-tuning), or from
                            scratch with BCE only: the paper's end-to-end baseline

Each phase runs in its own folder (`RunDir`): seeded, checkpointed every `ckpt_every` steps and
resumed from there when rerun with the same config; a finished phase is not rerun.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file
from tqdm import tqdm

from service.occupancy.networks import Discriminator, ModelConfig, OccupancyNet
from service.training.cache import CachedDataset
from service.training.config import PHASES, PhaseConfig
from service.training.data import Batch, Pool, to_batch
from service.training.rundir import RunDir

__all__ = ["pick_device", "run_phase", "supervised_loss"]


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def _lr_factor(step: int, cfg: PhaseConfig) -> float:
    if step < cfg.warmup_steps:
        return (step + 1) / cfg.warmup_steps
    t = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    return cfg.lr_final_fraction + (1 - cfg.lr_final_fraction) * 0.5 * (1 + math.cos(math.pi * min(t, 1.0)))


def supervised_loss(logits: torch.Tensor, b: Batch, penalty_lambda: float) -> tuple[torch.Tensor, dict[str, float]]:
    """BCE (mean over cells, the paper's encoder loss) + lambda * mean over cells of H off the drivable area."""
    bce = F.binary_cross_entropy_with_logits(logits, b.target)
    off = (b.drivable < 0).to(logits.dtype)[:, None]
    penalty = (torch.sigmoid(logits) * off).mean()
    loss = bce + penalty_lambda * penalty if penalty_lambda > 0 else bce
    return loss, {"bce": bce.item(), "penalty": penalty.item()}


def _trainable(phase: str, net: OccupancyNet, baseline: bool) -> list[torch.nn.Parameter]:
    if phase in ("decoder-gan", "finetune-decoder"):
        mods: list[torch.nn.Module] = [net.generator]
    elif phase == "encoder":
        mods = [net.encoder]
    else:
        mods = [net]
    for p in net.parameters():
        p.requires_grad_(False)
    params = [p for m in mods for p in m.parameters()]
    for p in params:
        p.requires_grad_(True)
    return params


@torch.no_grad()
def _validate(
    net: OccupancyNet, pool: Pool, cfg: PhaseConfig, mcfg: ModelConfig, device: torch.device
) -> dict[str, float]:
    net.eval()
    picks = pool.val[: cfg.val_samples]
    tot: dict[str, float] = {"bce": 0.0, "penalty": 0.0}
    mass = off_mass = 0.0
    for i in range(0, len(picks), 8):
        chunk = picks[i : i + 8]
        b = to_batch(pool.fetch(chunk), mcfg.prior_logit_clip, mcfg.prior == "kinematic", device)
        logits = net(b.inputs, b.prior_logit, b.drivable)
        _, parts = supervised_loss(logits, b, 0.0)
        for k in tot:
            tot[k] += parts[k] * len(chunk)
        h = torch.sigmoid(logits)
        mass += h.sum().item()
        off_mass += (h * (b.drivable < 0).to(h.dtype)[:, None]).sum().item()
    net.train()
    out = {f"val_{k}": v / len(picks) for k, v in tot.items()}
    out["val_nd_share"] = off_mass / mass if mass > 0 else float("nan")
    return out


def run_phase(
    phase: str,
    cfg: PhaseConfig,
    mcfg: ModelConfig,
    caches: Sequence[Path],
    out: Path,
    init: Path | None = None,
    baseline: bool = False,
    progress: bool = True,
) -> dict[str, Any]:
    """Run (or resume, or skip if finished) one phase; returns its summary (done.json)."""
    if phase not in PHASES:
        raise ValueError(f"unknown phase {phase!r}; one of {PHASES}")
    datasets = [CachedDataset.open(p) for p in caches]
    run = RunDir(
        out,
        {
            "phase": phase,
            "baseline": baseline,
            "phase_config": cfg.to_dict(),
            "model": mcfg.to_dict(),
            "init": str(init) if init else None,
            "data": [d.info for d in datasets],
        },
    )
    done = run.done()
    if done is not None:
        return done
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    device = pick_device(cfg.device)
    net = OccupancyNet(mcfg)
    if init is not None:
        net.load_state_dict(load_file(str(init)))
    net.to(device).train()
    params = _trainable(phase, net, baseline)
    gan = phase == "decoder-gan"
    modules: dict[str, torch.nn.Module] = {"net": net}
    betas = (cfg.gan_beta1, 0.999) if gan else (0.9, 0.999)
    opt = torch.optim.AdamW(params, lr=cfg.lr, betas=betas, weight_decay=cfg.weight_decay)
    optimizers: dict[str, torch.optim.Optimizer] = {"opt": opt}
    disc: Discriminator | None = None
    if gan:
        disc = Discriminator(mcfg, context=cfg.gan_conditional).to(device).train()
        modules["disc"] = disc
        optimizers["disc"] = torch.optim.AdamW(disc.parameters(), lr=cfg.lr_discriminator, betas=betas)
    pool = Pool(datasets, cfg.val_fraction, vehicle_only=cfg.vehicle_only)
    start = run.load_checkpoint(modules, optimizers, rng)
    use_prior = mcfg.prior == "kinematic"
    last_val: dict[str, float] = {}
    curve: list[dict[str, float]] = []
    bar = tqdm(
        range(start, cfg.steps),
        initial=start,
        total=cfg.steps,
        desc=phase,
        unit="step",
        disable=not progress,
        dynamic_ncols=True,
    )
    for step in bar:
        for o in optimizers.values():
            for g in o.param_groups:
                g["lr"] = (cfg.lr if o is opt else cfg.lr_discriminator) * _lr_factor(step, cfg)
        b = to_batch(pool.sample(rng, cfg.batch_size), mcfg.prior_logit_clip, use_prior, device)
        row: dict[str, float] = {"lr": opt.param_groups[0]["lr"]}
        if gan:
            assert disc is not None
            n = b.target.shape[0]
            real = b.target.flatten(0, 1)
            if cfg.gan_conditional:  # G and D see each frame's kinematic prior and drivable area
                ctx_prior, ctx_drivable = b.prior_logit, b.drivable
            else:  # the paper's unconditional GAN: noise only, no context
                ctx_prior = torch.full_like(b.prior_logit, -mcfg.prior_logit_clip)
                ctx_drivable = torch.zeros_like(b.drivable)
            fake = torch.sigmoid(net.generator(net.generator.noise(n, device=device), ctx_prior, ctx_drivable))
            fake = fake.flatten(0, 1)
            k = b.target.shape[1]
            d_prior = ctx_prior.flatten(0, 1)
            d_drivable = ctx_drivable[:, None].expand(-1, k, -1, -1).flatten(0, 1)
            d_opt = optimizers["disc"]
            d_opt.zero_grad(set_to_none=True)
            d_real, d_fake = disc(real, d_prior, d_drivable), disc(fake.detach(), d_prior, d_drivable)
            d_loss = F.binary_cross_entropy_with_logits(
                d_real, torch.ones_like(d_real)
            ) + F.binary_cross_entropy_with_logits(d_fake, torch.zeros_like(d_fake))
            d_loss.backward()
            d_opt.step()
            opt.zero_grad(set_to_none=True)
            g_out = disc(fake, d_prior, d_drivable)
            g_loss = F.binary_cross_entropy_with_logits(g_out, torch.ones_like(g_out))
            g_loss.backward()
            torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            opt.step()
            row.update(
                {
                    "d_loss": d_loss.item(),
                    "g_loss": g_loss.item(),
                    "fake_mean": fake.mean().item(),
                    "real_mean": real.mean().item(),
                }
            )
        else:
            logits = net(b.inputs, b.prior_logit, b.drivable)
            loss, parts = supervised_loss(logits, b, cfg.penalty_lambda)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            opt.step()
            row.update({"loss": loss.item(), **parts})
        last_step = step == cfg.steps - 1
        if not gan and ((step + 1) % cfg.eval_every == 0 or last_step):
            last_val = _validate(net, pool, cfg, mcfg, device)
            row.update(last_val)
            curve.append({"step": step + 1, "wall_s": run.wall(), **last_val})
        if (step + 1) % cfg.log_every == 0 or last_step or "val_bce" in row:
            run.log(step + 1, row)
            bar.set_postfix({k: f"{v:.4g}" for k, v in row.items() if k in ("loss", "val_bce", "d_loss", "g_loss")})
        if (step + 1) % cfg.ckpt_every == 0 and not last_step:
            run.save_checkpoint(step + 1, modules, optimizers, rng)
    bar.close()
    if not gan and not last_val:
        last_val = _validate(net, pool, cfg, mcfg, device)
    summary = {
        "phase": phase,
        "baseline": baseline,
        "steps": cfg.steps,
        "wall_s": round(run.wall(), 2),
        "train_samples": len(pool.train),
        "val_samples": min(len(pool.val), cfg.val_samples),
        "final": last_val,
        "weights": str(run.path / "model.safetensors"),
        "device": str(device),
    }
    run.finish(net.state_dict(), summary)
    return summary
