"""Early stopping state of a phase: the best stopping score and its weights, kept in the run folder.

RUN/best.safetensors   the weights at the best score so far (the initial weights count)
RUN/best.json          {"step", "score", "evals_since", "history"}: written with the weights, so a
                       resumed phase continues with the same best and the same patience count
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

__all__ = ["EarlyStop"]


class EarlyStop:
    def __init__(self, run_path: Path, patience: int):
        self.path = Path(run_path)
        self.patience = patience
        self.best_step = -1
        self.best_score = float("inf")
        self.evals_since = 0
        self.history: list[dict[str, float]] = []
        f = self.path / "best.json"
        if f.exists():
            d = json.loads(f.read_text())
            self.best_step, self.best_score = int(d["step"]), float(d["score"])
            self.evals_since, self.history = int(d["evals_since"]), list(d["history"])

    @property
    def started(self) -> bool:
        return self.best_step >= 0

    @property
    def exhausted(self) -> bool:
        return self.patience > 0 and self.evals_since >= self.patience

    def update(self, step: int, scores: dict[str, float], net: torch.nn.Module) -> bool:
        """Record an evaluation; True (and the weights kept) when its `stop_score` is the best so far."""
        if any(h["step"] == step for h in self.history):  # a resumed phase re-evaluating a recorded step
            return False
        score = float(scores["stop_score"])
        self.history.append({"step": step, **{k: float(v) for k, v in scores.items()}})
        better = score < self.best_score
        if better:
            self.best_step, self.best_score, self.evals_since = step, score, 0
            tmp = self.path / "best.tmp.safetensors"
            save_file({k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()}, str(tmp))
            os.replace(tmp, self.path / "best.safetensors")
        else:
            self.evals_since += 1
        self._write()
        return better

    def _write(self) -> None:
        d = {"step": self.best_step, "score": self.best_score, "evals_since": self.evals_since, "history": self.history}
        tmp = self.path / "best.json.tmp"
        tmp.write_text(json.dumps(d, indent=1))
        os.replace(tmp, self.path / "best.json")

    def restore_best(self, net: torch.nn.Module) -> None:
        net.load_state_dict(load_file(str(self.path / "best.safetensors")))

    def summary(self) -> dict[str, Any]:
        return {
            "best_step": self.best_step,
            "best_score": self.best_score,
            "patience": self.patience,
            "stopped_early": self.exhausted,
            "evaluations": len(self.history),
        }
