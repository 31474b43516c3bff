"""Closed-loop beta (issue 16, item 4(c); the paper's "calibrate beta through simulations"):
`beta* = argmin_beta J(beta)`, J the collisions and conflicts of the PORA planner in SUMO.

    J(beta) = mean over episodes e of (w_c * collisions_e + conflicts_e)

over the calibration seeds' episodes (scenarios x levels x stress families x seeds), the PORA
planner (`sim_client.planner`) sending `beta` with every request, everything else fixed: the same
episodes for every beta (common random numbers, so a difference between two betas is not seed
noise). Golden-section search on [lo, hi] after evaluating both ends; it assumes J unimodal, and
the answer is the best beta evaluated. Its interval: a paired bootstrap over episodes (the same
resampled episodes for every evaluated beta), the argmin among the evaluated betas per resample,
2.5-97.5 percentiles. The chosen beta and the other candidates (the labelled criterion's, the
separation study's) are then compared on the test seeds with intervals.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from service.risk.calibration import golden_section
from sim_client.evaluation import mean_ci, wilson
from sim_client.planner.evaluate import EvalPlan, evaluate

__all__ = [
    "BetaLoopConfig",
    "argmin_interval",
    "episode_costs",
    "evaluate_beta",
    "search",
    "summarise_beta",
]

Key = tuple[str, str, str, int]  # (scenario, level, family, seed): one episode, the same for every beta


@dataclass(frozen=True)
class BetaLoopConfig:
    """The search; units per field."""

    lo: float = 0.0  # lower end of the beta interval searched
    hi: float = 10.0  # upper end (the separation study's grid went to 10)
    evaluations: int = 6  # golden-section evaluations inside [lo, hi] (>= 2), after both ends
    collision_weight: float = 1.0  # J counts a collision as this many conflicts
    n_boot: int = 500  # bootstrap resamples of episodes for the intervals
    seed: int = 0  # the bootstrap's seed

    def __post_init__(self) -> None:
        if not 0.0 <= self.lo < self.hi:
            raise ValueError(f"--beta-range: need 0 <= lo < hi; got {self.lo}, {self.hi}")
        if self.evaluations < 2:
            raise ValueError(f"--evaluations: at least 2 (the first golden-section pair); got {self.evaluations}")
        if self.collision_weight < 0:
            raise ValueError(f"--collision-weight: must be >= 0; got {self.collision_weight}")


def search(f: Callable[[float], float], lo: float, hi: float, evaluations: int) -> list[tuple[float, float]]:
    """Every (beta, J) evaluated, in order: both ends, then `evaluations` golden-section points
    (service.risk.calibration.golden_section). Betas are rounded to 1e-4 so that a rerun names the
    same evaluations (and resumes them)."""
    seen: dict[float, float] = {}

    def g(x: float) -> float:
        x = round(x, 4)
        if x not in seen:
            seen[x] = f(x)
        return seen[x]

    g(lo)
    g(hi)
    golden_section(g, lo, hi, tol=0.0, max_evaluations=evaluations)
    return list(seen.items())


def episode_costs(rows: Sequence[Mapping[str, Any]], collision_weight: float) -> dict[Key, float]:
    """Each episode's w_c * collisions + conflicts, by episode."""
    return {
        (str(r["scenario"]), str(r["level"]), str(r["family"]), int(r["seed"])): collision_weight * int(r["collisions"])
        + int(r["conflicts"])
        for r in rows
    }


def argmin_interval(
    costs: Mapping[float, Mapping[Key, float]], n_boot: int, seed: int
) -> tuple[float, tuple[float, float]]:
    """The beta of least mean cost over the episodes every beta ran (ties to the smaller beta), and
    the 2.5-97.5 percentiles of that argmin over paired bootstrap resamples of the episodes."""
    betas = sorted(costs)
    keys = sorted(set.intersection(*(set(costs[b]) for b in betas)))
    if not keys:
        raise ValueError("no episode ran under every beta")
    m = np.array([[costs[b][k] for k in keys] for b in betas])  # [betas, episodes]
    best = betas[int(np.argmin(m.mean(axis=1)))]
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, len(keys), size=(n_boot, len(keys)))
    boot = np.array([betas[int(np.argmin(m[:, p].mean(axis=1)))] for p in picks])
    return best, (float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5)))


def _bootstrap_mean(x: np.ndarray, n_boot: int, seed: int) -> tuple[float, float]:
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, len(x), size=(n_boot, len(x)))].mean(axis=1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def summarise_beta(rows: Sequence[Mapping[str, Any]], cfg: BetaLoopConfig) -> dict[str, Any]:
    """J with a bootstrap interval over episodes, and the planner's figures, for one beta's episodes."""
    cost = np.array(list(episode_costs(rows, cfg.collision_weight).values()), dtype=np.float64)
    n = len(rows)
    col = sum(int(r["collisions"]) > 0 for r in rows)
    lo, hi = wilson(col, n)
    conf, conf_h = mean_ci([float(r["conflicts"]) for r in rows])
    comp, comp_h = mean_ci([float(r["route_completion"]) for r in rows])
    speed, speed_h = mean_ci([float(r["mean_speed_mps"]) for r in rows])
    j_lo, j_hi = _bootstrap_mean(cost, cfg.n_boot, cfg.seed)
    return {
        "episodes": n,
        "J": {"value": round(float(cost.mean()), 4), "ci95": [round(j_lo, 4), round(j_hi, 4)]},
        "collisions_per_100": {"value": round(100.0 * col / n, 2), "ci95": [round(100 * lo, 2), round(100 * hi, 2)]},
        "conflicts_per_episode": {"value": round(conf, 4), "ci95_half": round(conf_h, 4)},
        "route_completion": {"value": round(comp, 4), "ci95_half": round(comp_h, 4)},
        "mean_speed_mps": {"value": round(speed, 3), "ci95_half": round(speed_h, 3)},
    }


def evaluate_beta(
    plan: EvalPlan,
    beta: float,
    out_root: Path,
    executor: Literal["local", "ray"] = "local",
    workers: int = 1,
    address: str | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> list[dict[str, Any]]:
    """The PORA planner's episodes at this beta (resumable: OUT/beta-<beta>/episodes.csv)."""
    base = dataclasses.replace(plan.base, pora_beta=float(beta))
    one = dataclasses.replace(plan, base=base, metrics=("pora",), sumo_baseline=False)
    return evaluate(one, out_root / f"beta-{beta:.4f}", executor, workers, address, progress)
