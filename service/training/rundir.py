"""A run folder: CSV log (+ TensorBoard when installed), resumable checkpoints, final weights.

RUN/config.json          the phase and model configs
RUN/log.csv              step, wall_s, lr, losses, validation loss
RUN/tb/                  TensorBoard events (only if `tensorboard` is importable)
RUN/checkpoint/          weights (safetensors) + optimiser and RNG state (torch, weights_only)
RUN/model.safetensors    the final weights of the phase
RUN/done.json            written last: the phase finished (a rerun then does nothing)
"""

from __future__ import annotations

import csv
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

__all__ = ["LOG_FIELDS", "RunDir"]

LOG_FIELDS = (
    "step",
    "wall_s",
    "lr",
    "loss",
    "bce",
    "penalty",
    "residual",
    "val_bce",
    "val_penalty",
    "val_nd_share",
    "d_loss",
    "g_loss",
    "fake_mean",
    "real_mean",
    "stop_score",
)


class RunDir:
    def __init__(self, path: Path, config: dict[str, Any]):
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        cfg_file = self.path / "config.json"
        if cfg_file.exists():
            old = json.loads(cfg_file.read_text())
            if old != json.loads(json.dumps(config)):
                raise ValueError(f"{cfg_file}: a run with another config is there; use a new --out")
        else:
            cfg_file.write_text(json.dumps(config, indent=1))
        self._csv_fields: list[str] | None = None
        self._tb: Any = None
        try:
            from torch.utils.tensorboard import SummaryWriter

            self._tb = SummaryWriter(str(self.path / "tb"))
        except Exception:  # tensorboard not installed: CSV only
            self._tb = None
        self.t_start = time.perf_counter()
        self.wall_offset = 0.0

    # ------------------------------------------------------------------ logging

    def log(self, step: int, row: dict[str, float]) -> None:
        row = {"step": step, "wall_s": round(self.wall(), 3), **row}
        f = self.path / "log.csv"
        new = not f.exists()
        if self._csv_fields is None:
            if new:
                self._csv_fields = list(LOG_FIELDS)
            else:
                with f.open() as fh:
                    self._csv_fields = next(csv.reader(fh))
        with f.open("a", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=self._csv_fields, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow({k: row.get(k, "") for k in self._csv_fields})
        if self._tb is not None:
            for k, v in row.items():
                if k not in ("step", "wall_s") and v == v:
                    self._tb.add_scalar(k, v, step)

    def wall(self) -> float:
        return self.wall_offset + time.perf_counter() - self.t_start

    # ------------------------------------------------------------------ checkpoints

    def save_checkpoint(
        self,
        step: int,
        modules: dict[str, torch.nn.Module],
        optimizers: dict[str, torch.optim.Optimizer],
        rng: np.random.Generator,
    ) -> None:
        ck = self.path / "checkpoint"
        tmp = self.path / "checkpoint.tmp"
        tmp.mkdir(exist_ok=True)
        for name, m in modules.items():
            save_file(
                {k: v.detach().cpu().contiguous() for k, v in m.state_dict().items()}, str(tmp / f"{name}.safetensors")
            )
        torch.save(
            {
                "step": step,
                "wall_s": self.wall(),
                "optimizers": {k: o.state_dict() for k, o in optimizers.items()},
                "torch_rng": torch.get_rng_state(),
                "numpy_rng": rng.bit_generator.state,
            },
            tmp / "state.pt",
        )
        if ck.exists():
            old = self.path / "checkpoint.old"
            os.replace(ck, old)
            os.replace(tmp, ck)
            for f in old.iterdir():
                f.unlink()
            old.rmdir()
        else:
            os.replace(tmp, ck)

    def load_checkpoint(
        self,
        modules: dict[str, torch.nn.Module],
        optimizers: dict[str, torch.optim.Optimizer],
        rng: np.random.Generator,
    ) -> int:
        """The step to resume from (0 when there is no checkpoint); restores everything in place."""
        ck = self.path / "checkpoint"
        if not (ck / "state.pt").exists():
            return 0
        for name, m in modules.items():
            m.load_state_dict(load_file(str(ck / f"{name}.safetensors")))
        state = torch.load(ck / "state.pt", weights_only=True)
        for k, o in optimizers.items():
            o.load_state_dict(state["optimizers"][k])
        torch.set_rng_state(state["torch_rng"])
        rng.bit_generator.state = state["numpy_rng"]
        self.wall_offset = float(state["wall_s"])
        self.t_start = time.perf_counter()
        return int(state["step"])

    # ------------------------------------------------------------------ results

    def done(self) -> dict[str, Any] | None:
        f = self.path / "done.json"
        return json.loads(f.read_text()) if f.exists() else None

    def finish(self, weights: dict[str, torch.Tensor], summary: dict[str, Any]) -> None:
        save_file({k: v.detach().cpu().contiguous() for k, v in weights.items()}, str(self.path / "model.safetensors"))
        (self.path / "done.json").write_text(json.dumps(summary, indent=1))
        if self._tb is not None:
            self._tb.flush()
