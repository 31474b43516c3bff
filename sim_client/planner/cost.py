"""The planner's cost (pure: arrays in, arrays out).

cost = w_risk * risk + w_progress * (1 - progress / progress_max) + w_comfort * comfort
       + w_offset * |d_T| / lane_width,   and +inf off the road or outside the kinematic limits.

risk is the metric's risk in [0, 1] from the server; progress the arc length a candidate gains
over the horizon and progress_max what driving at v_ref would gain (a fixed yardstick, so the
term does not depend on which candidates happen to be in the lattice); comfort the RMS jerk and
the peak lateral acceleration, each over its reference value. w_offset is not in the issue's
formula: without it a candidate that ends beside the lane centre costs the same as lane keep once
it is there, and the car stays wherever a nudge left it; it is small and the same for every metric.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["CostWeights", "off_road", "total_cost"]


@dataclass(frozen=True)
class CostWeights:
    """Weights of the cost terms (dimensionless: every term is normalised to about [0, 1])."""

    w_risk: float = 1.0
    w_progress: float = 1.0
    w_comfort: float = 0.1
    w_offset: float = 0.05
    jerk_ref_mps3: float = 5.0  # m/s^3: RMS jerk that counts as 1
    lat_accel_ref_mps2: float = 3.0  # m/s^2: peak lateral acceleration that counts as 1
    lane_width_m: float = 3.2  # m: the offset term's unit
    road_tolerance_m: float = 0.3  # m: how far the AV's side may be over the outer lane edge


def off_road(
    d: np.ndarray, right_m: np.ndarray, left_m: np.ndarray, av_width_m: float, tolerance_m: float
) -> np.ndarray:
    """[C] True where any state [C, T] puts the AV's side more than tolerance past the road's edge."""
    half = 0.5 * av_width_m - tolerance_m
    return np.asarray(((d - half < -right_m) | (d + half > left_m)).any(axis=1))


def total_cost(
    w: CostWeights,
    risk: np.ndarray,
    progress_m: np.ndarray,
    progress_max_m: float,
    jerk: np.ndarray,
    lat_accel: np.ndarray,
    end_offset_m: np.ndarray,
    feasible: np.ndarray,
    on_road: np.ndarray,
) -> np.ndarray:
    """[C] the cost of each candidate; +inf where it is infeasible or leaves the road."""
    prog = 1.0 - np.clip(progress_m / max(progress_max_m, 1e-6), 0.0, 1.0)
    rms_jerk = np.sqrt(np.mean(jerk**2, axis=1))
    peak_lat = np.max(np.abs(lat_accel), axis=1)
    comfort = 0.5 * rms_jerk / w.jerk_ref_mps3 + 0.5 * peak_lat / w.lat_accel_ref_mps2
    cost = (
        w.w_risk * risk
        + w.w_progress * prog
        + w.w_comfort * comfort
        + w.w_offset * np.abs(end_offset_m) / w.lane_width_m
    )
    return np.where(feasible & on_road, cost, np.inf)
