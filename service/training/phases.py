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
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file
from tqdm import tqdm

from service.occupancy.metrics import MetricAccumulator
from service.occupancy.networks import Discriminator, ModelConfig, OccupancyNet
from service.training.augment import augment
from service.training.cache import CachedDataset
from service.training.config import PHASES, PhaseConfig
from service.training.data import Batch, Pool, held_out_ids, non_finite_ids, to_batch
from service.training.early_stop import EarlyStop as _EarlyStop
from service.training.rundir import RunDir
from service.training.transfer import transfer_weights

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


def supervised_loss(
    logits: torch.Tensor,
    b: Batch,
    penalty_lambda: float,
    correction: torch.Tensor | None = None,
    residual_lambda: float = 0.0,
    main: str = "bce",
    soft_iou_weight: float = 0.0,
) -> tuple[torch.Tensor, dict[str, float]]:
    """BCE (mean over cells, the paper's encoder loss) + lambda * mean over cells of H off the drivable area.

    `main` "brier": the mean over cells of (H - y)^2 instead of BCE (bounded per cell, so a cell the
    prior is sure is empty but is occupied costs at most 1, not up to the logit clip in nats).

    Gated models add residual_lambda * mean over cells of (H - H_prior)^2, the squared departure in
    probability that the gated correction makes (H_prior = sigmoid(logits - correction)): a move that
    changes no probability (deeper below a prior of 0) is free, one that moves mass pays. Cells an
    augmentation left unknown (`b.valid` False) count in none of the means.

    `soft_iou_weight` w adds w * (1 - soft-IoU), the Waymo soft-IoU sum(H y) / (sum H + sum y - sum H y)
    pooled over the batch's cells per waypoint and averaged over the waypoints that hold any occupied
    cell (elsewhere it is 0 whatever H is, and has no gradient): the metric the targets are stated
    in, which a proper score (BCE, Brier) does not reward for being sharp rather than spread.
    """
    dev = None if correction is None else (torch.sigmoid(logits) - torch.sigmoid(logits - correction)) ** 2
    if b.valid is None:
        bce = F.binary_cross_entropy_with_logits(logits, b.target)
        brier = ((torch.sigmoid(logits) - b.target) ** 2).mean()
        off = (b.drivable < 0).to(logits.dtype)[:, None]
        penalty = (torch.sigmoid(logits) * off).mean()
        residual = dev.mean() if dev is not None else None
    else:
        w = b.valid.to(logits.dtype)[:, None].expand_as(logits)
        n = w.sum().clamp_min(1.0)
        bce = (F.binary_cross_entropy_with_logits(logits, b.target, reduction="none") * w).sum() / n
        brier = (((torch.sigmoid(logits) - b.target) ** 2) * w).sum() / n
        off = (b.drivable < 0).to(logits.dtype)[:, None]
        penalty = (torch.sigmoid(logits) * off * w).sum() / n
        residual = (dev * w).sum() / n if dev is not None else None
    if main not in ("bce", "brier"):
        raise ValueError(f"main loss must be bce or brier, got {main!r}")
    first = bce if main == "bce" else brier
    loss = first + penalty_lambda * penalty if penalty_lambda > 0 else first
    parts = {"bce": bce.item(), "penalty": penalty.item(), "brier": brier.item()}
    if soft_iou_weight > 0:
        iou = _soft_iou(torch.sigmoid(logits), b.target, None if b.valid is None else b.valid)
        if iou is not None:
            loss = loss + soft_iou_weight * (1.0 - iou)
            parts["soft_iou"] = iou.item()
    if residual is not None:
        if residual_lambda > 0:
            loss = loss + residual_lambda * residual
        parts["residual"] = residual.item()
    return loss, parts


def _soft_iou(h: torch.Tensor, y: torch.Tensor, valid: torch.Tensor | None) -> torch.Tensor | None:
    """[B, K, R, C] -> the soft-IoU pooled over batch and cells per waypoint, averaged over the waypoints
    with an occupied cell (None when none has one)."""
    if valid is not None:
        w = valid.to(h.dtype)[:, None]
        h, y = h * w, y * w
    py = (h * y).sum(dim=(0, 2, 3))
    union = h.sum(dim=(0, 2, 3)) + y.sum(dim=(0, 2, 3)) - py
    has = y.sum(dim=(0, 2, 3)) > 0
    if not bool(has.any()):
        return None
    return (py[has] / union[has].clamp_min(1e-9)).mean()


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
def _stopping_score(
    net: OccupancyNet,
    sets: Sequence[tuple[str, Pool]],
    prior_bce: Mapping[str, float | dict[str, float]],
    cfg: PhaseConfig,
    mcfg: ModelConfig,
    device: torch.device,
) -> dict[str, float]:
    """Per stopping set the measure and its ratio to the prior's; `stop_score` their mean (lower is better).

    `cfg.stop_on` "loss": the validation loss (the phase's main loss). "metrics": the shortfalls
    1 - soft-IoU and 1 - PR-AUC (means over the waypoints), each divided by the prior's, averaged:
    the figures the targets are stated in. Either way the model at its prior scores 1."""
    out: dict[str, float] = {}
    ratios = []
    for name, pool in sets:
        val = _validate(net, pool, cfg, mcfg, device)
        if cfg.stop_on == "metrics":
            ref = prior_bce[name]
            r = [(1 - val[f"val_{m}"]) / max(1 - ref[m], 1e-9) for m in ("soft_iou", "pr_auc")]  # type: ignore[index]
            out[f"stop_{name}_soft_iou"], out[f"stop_{name}_pr_auc"] = val["val_soft_iou"], val["val_pr_auc"]
            ratios.append(float(np.mean(r)))
        else:
            out[f"stop_{name}"] = val[f"val_{cfg.loss}"]
            ratios.append(val[f"val_{cfg.loss}"] / prior_bce[name])  # type: ignore[operator]
    out["stop_score"] = float(np.mean(ratios))
    return out


@torch.no_grad()
def _prior_bce(pool: Pool, cfg: PhaseConfig, mcfg: ModelConfig, device: torch.device) -> float | dict[str, float]:
    """The prior channel's own score on the same samples `_validate` scores (what the model starts at):
    its main loss, or with `stop_on` "metrics" its {"soft_iou", "pr_auc"}."""
    picks = pool.val[: cfg.val_samples]
    tot = 0.0
    acc = MetricAccumulator(mcfg.steps)
    for i in range(0, len(picks), 8):
        chunk = picks[i : i + 8]
        b = to_batch(pool.fetch(chunk), mcfg.prior_logit_clip, mcfg.uses_prior, device)
        if cfg.stop_on == "metrics":
            acc.add(torch.sigmoid(b.prior_logit).cpu().numpy(), b.target.cpu().numpy())
        elif cfg.loss == "brier":
            tot += ((torch.sigmoid(b.prior_logit) - b.target) ** 2).mean().item() * len(chunk)
        else:
            tot += F.binary_cross_entropy_with_logits(b.prior_logit, b.target).item() * len(chunk)
    if cfg.stop_on == "metrics":
        mean = acc.summary()["mean"]
        return {"soft_iou": float(mean["soft_iou"]), "pr_auc": float(mean["pr_auc"])}  # type: ignore[index]
    return tot / len(picks)


@torch.no_grad()
def _validate(
    net: OccupancyNet, pool: Pool, cfg: PhaseConfig, mcfg: ModelConfig, device: torch.device
) -> dict[str, float]:
    was_training = net.training
    net.eval()
    picks = pool.val[: cfg.val_samples]
    tot: dict[str, float] = {"bce": 0.0, "penalty": 0.0, "brier": 0.0}
    mass = off_mass = 0.0
    acc = MetricAccumulator(mcfg.steps) if cfg.stop_on == "metrics" else None
    for i in range(0, len(picks), 8):
        chunk = picks[i : i + 8]
        b = to_batch(pool.fetch(chunk), mcfg.prior_logit_clip, mcfg.uses_prior, device)
        logits = net(b.inputs, b.prior_logit, b.drivable)
        _, parts = supervised_loss(logits, b, 0.0)
        for k in tot:
            tot[k] += parts[k] * len(chunk)
        h = torch.sigmoid(logits)
        mass += h.sum().item()
        off_mass += (h * (b.drivable < 0).to(h.dtype)[:, None]).sum().item()
        if acc is not None:  # the metrics as `pora train evaluate` computes them, on the cached targets
            acc.add(h.cpu().numpy(), b.target.cpu().numpy())
    net.train(was_training)
    out = {f"val_{k}": v / len(picks) for k, v in tot.items()}
    out["val_nd_share"] = off_mass / mass if mass > 0 else float("nan")
    if acc is not None:
        mean = acc.summary()["mean"]
        out["val_soft_iou"], out["val_pr_auc"] = float(mean["soft_iou"]), float(mean["pr_auc"])  # type: ignore[index]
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
    stop_caches: Mapping[str, Sequence[Path]] | None = None,
) -> dict[str, Any]:
    """Run (or resume, or skip if finished) one phase; returns its summary (done.json).

    `stop_caches` (name -> caches, never trained on): early stopping. Every `eval_every` steps the
    validation BCE on each set is divided by the prior channel's own BCE there and averaged (the
    stopping score; the model at the prior scores 1); the best weights so far are kept, the phase
    stops after `patience` evaluations without a better score, and its weights are the best ones,
    the initial weights included (so a phase that never beats its start returns its start).
    """
    if phase not in PHASES:
        raise ValueError(f"unknown phase {phase!r}; one of {PHASES}")
    if cfg.stop_on not in ("loss", "metrics"):
        raise ValueError(f"stop_on must be 'loss' or 'metrics', got {cfg.stop_on!r}")
    datasets = [CachedDataset.open(p) for p in caches]
    stop_sets = {n: [CachedDataset.open(p) for p in ps] for n, ps in (stop_caches or {}).items()}
    # A stopping set's networks are held out of the training data, whatever the training sets hold.
    held_networks, held_ids = held_out_ids(datasets, [d for ds in stop_sets.values() for d in ds])
    held_out = {"networks": held_networks, "samples_left_out": len(held_ids)} if held_ids else None
    # And a sample whose inputs are not finite (one makes the loss NaN for good) is never trained on.
    broken = non_finite_ids(datasets)
    run = RunDir(
        out,
        {
            "phase": phase,
            "baseline": baseline,
            "phase_config": cfg.to_dict(),
            "model": mcfg.to_dict(),
            "init": str(init) if init else None,
            "data": [d.info for d in datasets],
            **({"stop_data": {n: [d.info for d in ds] for n, ds in stop_sets.items()}} if stop_sets else {}),
            **({"held_out_of_training": held_out} if held_out else {}),
            **({"non_finite_samples_left_out": sorted(broken)} if broken else {}),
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
    transferred: list[str] = []
    if init is not None:
        if cfg.init_transfer:
            transferred = transfer_weights(net, load_file(str(init)))
        else:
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
    pool = Pool(datasets, cfg.val_fraction, vehicle_only=cfg.vehicle_only, drop_ids=held_ids | broken)
    if held_ids and progress:
        tqdm.write(f"held out of training: {len(held_ids)} samples of {', '.join(held_networks)} (the stopping sets')")
    if broken and progress:
        tqdm.write(f"left out of training: {len(broken)} samples with non-finite inputs (listed in config.json)")
    start = run.load_checkpoint(modules, optimizers, rng)
    use_prior = mcfg.uses_prior
    last_val: dict[str, float] = {}
    curve: list[dict[str, float]] = []
    aug = cfg.augmentation()
    grid_geom = (mcfg.x_min, mcfg.y_min, mcfg.resolution_m)
    stop_pools = [(n, Pool.validation_only(ds)) for n, ds in stop_sets.items()]
    stopper = _EarlyStop(run.path, cfg.patience) if stop_pools else None
    if stopper is not None:
        prior_bce = {n: _prior_bce(p, cfg, mcfg, device) for n, p in stop_pools}
        if not stopper.started:
            init_score = _stopping_score(net, stop_pools, prior_bce, cfg, mcfg, device)
            stopper.update(start, init_score, net)
            curve.append({"step": start, "wall_s": run.wall(), **init_score})
            run.log(start, init_score)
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
        if aug.active:  # seeded per step, so a resumed run draws what an uninterrupted one does
            b = augment(
                b, aug, torch.Generator().manual_seed(cfg.seed * 1_000_003 + step), grid_geom, mcfg.prior_logit_clip
            )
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
            if mcfg.gate:
                logits, correction = net.forward_gated(b.inputs, b.prior_logit, b.drivable)
                loss, parts = supervised_loss(
                    logits,
                    b,
                    cfg.penalty_lambda,
                    correction,
                    cfg.residual_lambda,
                    main=cfg.loss,
                    soft_iou_weight=cfg.soft_iou_weight,
                )
            else:
                logits = net(b.inputs, b.prior_logit, b.drivable)
                loss, parts = supervised_loss(
                    logits, b, cfg.penalty_lambda, main=cfg.loss, soft_iou_weight=cfg.soft_iou_weight
                )
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            opt.step()
            row.update({"loss": loss.item(), **parts})
        last_step = step == cfg.steps - 1
        if not gan and ((step + 1) % cfg.eval_every == 0 or last_step):
            last_val = _validate(net, pool, cfg, mcfg, device)
            if stopper is not None:
                last_val.update(_stopping_score(net, stop_pools, prior_bce, cfg, mcfg, device))
                stopper.update(step + 1, last_val, net)
            row.update(last_val)
            curve.append({"step": step + 1, "wall_s": run.wall(), **last_val})
        if (step + 1) % cfg.log_every == 0 or last_step or "val_bce" in row:
            run.log(step + 1, row)
            bar.set_postfix({k: f"{v:.4g}" for k, v in row.items() if k in ("loss", "val_bce", "d_loss", "g_loss")})
        if stopper is not None and stopper.exhausted:
            break
        if (step + 1) % cfg.ckpt_every == 0 and not last_step:
            run.save_checkpoint(step + 1, modules, optimizers, rng)
    bar.close()
    stopping: dict[str, Any] | None = None
    if stopper is not None:
        stopping = stopper.summary() | {"prior_bce": prior_bce, "curve": stopper.history}
        stopper.restore_best(net)
        last_val = _validate(net, pool, cfg, mcfg, device)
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
    if transferred:
        summary["init_transferred"] = len(transferred)
    if stopping is not None:
        summary["early_stopping"] = stopping
    run.finish(net.state_dict(), summary)
    return summary
