"""Training: a few steps lower the loss; a phase interrupted and resumed ends where an uninterrupted one does."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from service.occupancy.networks import ModelConfig, OccupancyNet
from service.training import phases
from service.training.cache import CachedDataset, build_cache
from service.training.config import PhaseConfig
from service.training.data import Pool, to_batch
from service.training.phases import run_phase, supervised_loss
from service.training.rundir import RunDir

TRAIN_MINI = Path(__file__).parents[1] / "occupancy" / "fixtures" / "train-mini"  # shared with the occupancy tests


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_cache(TRAIN_MINI, tmp_path_factory.mktemp("cache") / "mini", progress=False)


def test_cache_holds_every_sample(cache: Path) -> None:
    ds = CachedDataset.open(cache)
    assert len(ds) == 4
    b = ds.batch(np.arange(4))
    assert b["target"].shape == (4, 6, 192, 192)
    assert b["target"].sum() > 0 and set(np.unique(b["drivable"])) <= {-1.0, 0.0, 1.0}


def test_a_few_steps_lower_the_loss(cache: Path) -> None:
    torch.manual_seed(0)
    cfg = ModelConfig()
    net = OccupancyNet(cfg)
    pool = Pool([CachedDataset.open(cache)], val_fraction=0.0)
    b = to_batch(pool.fetch(pool.train[:2]), cfg.prior_logit_clip, True, torch.device("cpu"))
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for _ in range(8):
        loss, _ = supervised_loss(net(b.inputs, b.prior_logit, b.drivable), b, 1.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.9 * losses[0], losses


def test_resume_matches_an_uninterrupted_run(cache: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = PhaseConfig(
        steps=4, batch_size=2, ckpt_every=2, eval_every=4, log_every=1, val_samples=2, warmup_steps=1, val_fraction=0.0
    )
    mcfg = ModelConfig()
    whole = run_phase("end-to-end", cfg, mcfg, [cache], tmp_path / "whole", progress=False)

    calls = {"n": 0}
    real_save = RunDir.save_checkpoint

    def save_then_die(self, *a, **kw):  # type: ignore[no-untyped-def]
        real_save(self, *a, **kw)
        calls["n"] += 1
        raise KeyboardInterrupt  # the run is killed right after its first checkpoint

    monkeypatch.setattr(RunDir, "save_checkpoint", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        run_phase("end-to-end", cfg, mcfg, [cache], tmp_path / "cut", progress=False)
    monkeypatch.setattr(RunDir, "save_checkpoint", real_save)
    resumed = run_phase("end-to-end", cfg, mcfg, [cache], tmp_path / "cut", progress=False)
    a, b = load_file(whole["weights"]), load_file(resumed["weights"])
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6)
    rows = (tmp_path / "cut" / "log.csv").read_text().strip().splitlines()
    assert [int(r.split(",")[0]) for r in rows[1:]] == [1, 2, 3, 4]
    assert phases.PHASES  # the module exports its phase names


def test_gan_phase_runs(cache: Path, tmp_path: Path) -> None:
    cfg = PhaseConfig(steps=2, batch_size=1, ckpt_every=10, log_every=1, warmup_steps=1, val_fraction=0.0)
    s = run_phase("decoder-gan", cfg, ModelConfig(), [cache], tmp_path / "gan", progress=False)
    assert Path(s["weights"]).exists()
    assert "d_loss" in (tmp_path / "gan" / "log.csv").read_text().splitlines()[0]
