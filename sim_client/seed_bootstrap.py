"""Intervals that count the training seeds: a crossed bootstrap over seeds and evaluation tasks.

Each risk metric's controllers are trained from k seeds, and every one drives the same n tasks
(scenario, demand level, episode seed). Pooling the k x n episodes as if independent leaves the
seed-to-seed spread out of the interval, and two PPO seeds of one metric can differ by more than
two metrics do. The crossed bootstrap resamples both sources at once. Per replicate b:

* one draw of n tasks with replacement, shared by every metric and seed (they drove the same
  tasks, so a difference between two metrics is paired on the tasks);
* for each metric, a draw of its k seeds with replacement, independent across metrics (they were
  trained independently);
* the statistic: mean over the drawn seeds of the mean over the drawn tasks,
  theta_b = 1/(k n) sum_i sum_j x[S_b,i, T_b,j].

The interval is the 2.5-97.5 % percentile range of theta_b (of theta_b(a) - theta_b(c) for a
difference). With one seed it is the task bootstrap; with few seeds it is coarse (two seeds give
three seed draws), and the percentile bootstrap is known to be narrow at k = 2-3, so read it as a
lower bound on the uncertainty, never as a guarantee.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

__all__ = ["CrossedInterval", "crossed_bootstrap"]


@dataclass(frozen=True)
class CrossedInterval:
    """A mean over seeds and tasks with its 95 % crossed-bootstrap range."""

    mean: float
    lo: float
    hi: float


def _draws(values: Mapping[str, np.ndarray], n_boot: int, seed: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The index draws, in a fixed order (tasks first, then each metric's seeds in key order), so a
    reference can replay them."""
    n_tasks = next(iter(values.values())).shape[1]
    rng = np.random.default_rng(seed)
    tasks = rng.integers(n_tasks, size=(n_boot, n_tasks))
    seeds = {m: rng.integers(values[m].shape[0], size=(n_boot, values[m].shape[0])) for m in sorted(values)}
    return tasks, seeds


def _counts(idx: np.ndarray, size: int) -> np.ndarray:
    """[n_boot, draws] indices -> [n_boot, size] how often each was drawn."""
    out = np.zeros((idx.shape[0], size))
    np.add.at(out, (np.arange(idx.shape[0])[:, None], idx), 1.0)
    return out


def crossed_bootstrap(
    values: Mapping[str, np.ndarray], n_boot: int = 2000, seed: int = 0
) -> tuple[dict[str, CrossedInterval], dict[tuple[str, str], CrossedInterval]]:
    """Per metric, and per ordered pair (a, c) of the difference a - c, the crossed-bootstrap intervals.

    `values[m]` is [k_m seeds, n tasks], the same tasks in the same column order for every metric.
    Returns ({m: interval}, {(a, c): interval of a - c}) for every ordered pair of metrics a != c.
    """
    if not values:
        return {}, {}
    shapes = {m: np.shape(v) for m, v in values.items()}
    if any(len(s) != 2 or s[0] < 1 for s in shapes.values()) or len({s[1] for s in shapes.values()}) != 1:
        raise ValueError(f"values: every metric needs [seeds >= 1, tasks] with the same tasks; got {shapes}")
    x = {m: np.asarray(v, dtype=np.float64) for m, v in values.items()}
    n_tasks = next(iter(x.values())).shape[1]
    if n_tasks == 0:
        raise ValueError("values: no tasks")
    tasks, seeds = _draws(x, n_boot, seed)
    w = _counts(tasks, n_tasks) / n_tasks  # [b, n] task weights, summing to 1
    theta = {}
    for m, v in x.items():
        u = _counts(seeds[m], v.shape[0]) / v.shape[0]  # [b, k] seed weights, summing to 1
        theta[m] = np.einsum("bs,st,bt->b", u, v, w)

    def interval(point: float, reps: np.ndarray) -> CrossedInterval:
        lo, hi = np.percentile(reps, [2.5, 97.5])
        return CrossedInterval(point, float(lo), float(hi))

    means = {m: float(v.mean()) for m, v in x.items()}
    one = {m: interval(means[m], theta[m]) for m in x}
    pairs = {(a, c): interval(means[a] - means[c], theta[a] - theta[c]) for a in x for c in x if a != c}
    return one, pairs
