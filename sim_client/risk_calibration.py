"""Each metric's risk weight gamma, set so that its risk costs SUMO's driver the same share of its progress.

With one gamma for every metric (the paper's `r = -alpha T - delta C - gamma R`), the metrics' scales
decide the comparison: on the study's urban training scenario PORA's risk charges SUMO's own driver, who
arrives, about as much as its progress is paid, TTC-2's a tenth of it (docs/results/rl_study.md, "Sixth
sitting"), so under PORA a controller that stands is paid about as well as one that drives.
Calibrated, every metric charges the reference driver `share` of its progress pay,

    gamma_m = share / mean_s( sum(R_m) / sum(w_p * progress_m) )

the sums over SUMO's driver's decision steps in training scenario s, the mean over the scenarios (each
counts once: pooled, the highway's 3 km routes would set the weight and leave the urban charge above
the pay), so the metrics differ in where along a drive their penalty falls, not in how much it is on average.
The episodes are the training scenarios at the training level (never a holdout city); the numbers are
kept in a JSON file beside the study and reused while its inputs are the same.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from sim_client.env import METRICS, EnvConfig, Metric, PoraDrivingEnv

__all__ = ["CalibrationInputs", "calibrated_gammas", "reference_risk", "risk_weights"]


def risk_weights(share: float, per_scenario: Sequence[tuple[float, dict[str, float]]]) -> dict[str, float]:
    """gamma per metric: `share / mean_s(risk_sum_s / progress_pay_s)`; per_scenario: for each scenario
    the reference driver's summed progress reward and each metric's summed risk over the same steps."""
    if not share > 0.0:
        raise ValueError(f"risk share: {share}; must be > 0")
    if not per_scenario:
        raise ValueError("no reference episodes to calibrate on")
    if any(not pay > 0.0 for pay, _ in per_scenario):
        raise ValueError("the reference driver was paid no progress in a scenario: nothing to calibrate on")
    ratio = {m: float(np.mean([sums[m] / pay for pay, sums in per_scenario])) for m in per_scenario[0][1]}
    bad = [m for m, v in ratio.items() if not v > 0.0]
    if bad:
        raise ValueError(f"no risk from {', '.join(bad)} on the reference driver's episodes: its gamma is unbounded")
    return {m: share / v for m, v in ratio.items()}


@dataclass(frozen=True)
class CalibrationInputs:
    """What the calibration depends on (a saved one is reused only for the same)."""

    share: float
    scenarios: tuple[str, ...]
    level: str
    episodes: int  # per scenario
    seed: int  # the first episode's seed
    warmup_s: float
    max_episode_s: float | None


def reference_risk(
    inputs: CalibrationInputs,
    server_url: str,
    api_key: str | None = None,
    on_episode: Callable[[dict[str, float | str | int]], None] | None = None,
) -> list[dict[str, float | str | int]]:
    """SUMO's driver on every scenario x episode: per episode its summed progress reward and each
    metric's summed risk (every metric logged on the same steps: the motion is the driver's)."""
    rows: list[dict[str, float | str | int]] = []
    for scen in inputs.scenarios:
        env = PoraDrivingEnv(
            EnvConfig(
                scenario_dir=Path(scen),
                level=inputs.level,
                server_url=server_url,
                api_key=api_key,
                metric=None,
                log_risks=METRICS,
                control="sumo",
                observation="state",  # SUMO drives: no observation is read, so no latent is asked for
                warmup_s=inputs.warmup_s,
                max_episode_s=inputs.max_episode_s,
            )
        )
        try:
            for k in range(inputs.episodes):
                env.reset(seed=inputs.seed + k)
                sums = dict.fromkeys(METRICS, 0.0)
                pay, steps = 0.0, 0
                while True:
                    _obs, _r, term, trunc, info = env.step(np.zeros(2, dtype=np.float32))
                    pay += info["reward_terms"]["progress"]
                    steps += 1
                    for m in METRICS:
                        sums[m] += info["risks"][m]
                    if term or trunc:
                        break
                row: dict[str, float | str | int] = {
                    "scenario": Path(scen).name,
                    "seed": inputs.seed + k,
                    "steps": steps,
                    "progress_pay": pay,
                    "arrived": int(bool(info["arrived"])),
                    **{f"risk_{m}": v for m, v in sums.items()},
                }
                rows.append(row)
                if on_episode is not None:
                    on_episode(row)
        finally:
            env.close()
    return rows


def calibrated_gammas(
    inputs: CalibrationInputs,
    path: Path,
    server_url: str,
    api_key: str | None = None,
    metrics: Sequence[Metric] = METRICS,
    log: Callable[[str], None] = print,
) -> dict[str, float]:
    """gamma per metric, from `path` when it holds a calibration of the same inputs, else measured
    (reference_risk) and written there."""
    if path.exists():
        saved = json.loads(path.read_text())
        if saved.get("inputs") == json.loads(json.dumps(asdict(inputs))):
            return {m: float(saved["gamma"][m]) for m in metrics}
        raise ValueError(
            f"{path}: a risk calibration of other inputs ({saved.get('inputs')}); the study's runs were "
            "trained with it: use a new study folder, or delete the file to recalibrate"
        )
    log(
        f"pora rl study: calibrating the risk weights on SUMO's driver "
        f"({len(inputs.scenarios)} scenarios x {inputs.episodes} episodes)"
    )
    rows = reference_risk(inputs, server_url, api_key)
    per: dict[str, tuple[float, dict[str, float]]] = {}
    for name in dict.fromkeys(str(r["scenario"]) for r in rows):
        mine = [r for r in rows if r["scenario"] == name]
        per[name] = (
            float(sum(float(r["progress_pay"]) for r in mine)),
            {m: float(sum(float(r[f"risk_{m}"]) for r in mine)) for m in METRICS},
        )
    gamma = risk_weights(inputs.share, list(per.values()))
    path.write_text(
        json.dumps(
            {
                "inputs": asdict(inputs),
                "gamma": gamma,
                "risk_per_progress": {n: {m: v / pay for m, v in sums.items()} for n, (pay, sums) in per.items()},
                "episodes": rows,
            },
            indent=2,
        )
        + "\n"
    )
    return {m: gamma[m] for m in metrics}
