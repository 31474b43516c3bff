"""The lattice and cost written the slow, obvious way: one candidate, one step at a time, the
polynomials from the boundary conditions solved as linear systems."""

from __future__ import annotations

import bisect
import math

import numpy as np

from sim_client.planner.cost import CostWeights
from sim_client.planner.lattice import FrenetState, LatticeConfig, ReferenceLine, lateral_targets


def poly_solve(start: tuple[float, float, float], end: list[tuple[int, float]], T: float, degree: int) -> np.ndarray:
    """Coefficients of the polynomial with value, slope, curvature `start` at 0 and the
    (derivative order, value) conditions `end` at T."""
    rows, rhs = [], []
    for order, value in enumerate(start):
        rows.append(
            [
                math.factorial(p) / math.factorial(p - order) * 0.0 ** (p - order) if p >= order else 0.0
                for p in range(degree + 1)
            ]
        )
        rhs.append(value)
    for order, value in end:
        rows.append(
            [
                math.factorial(p) / math.factorial(p - order) * T ** (p - order) if p >= order else 0.0
                for p in range(degree + 1)
            ]
        )
        rhs.append(value)
    return np.linalg.solve(np.array(rows), np.array(rhs))


def poly_eval(c: np.ndarray, t: float, order: int) -> float:
    return sum(math.factorial(p) / math.factorial(p - order) * c[p] * t ** (p - order) for p in range(order, len(c)))


def held(c: np.ndarray, t: float, T: float) -> tuple[float, float, float, float]:
    """Value and three derivatives, the polynomial held at constant slope after T."""
    if t <= T:
        return tuple(poly_eval(c, t, k) for k in range(4))  # type: ignore[return-value]
    v = poly_eval(c, T, 1)
    return poly_eval(c, T, 0) + v * (t - T), v, 0.0, 0.0


def interp(xs: np.ndarray, ys: np.ndarray, x: float) -> float:
    if x <= xs[0]:
        return float(ys[0])
    if x >= xs[-1]:
        return float(ys[-1])
    i = bisect.bisect_right(list(xs), x) - 1
    f = (x - xs[i]) / (xs[i + 1] - xs[i])
    return float(ys[i] + f * (ys[i + 1] - ys[i]))


def candidate(ref: ReferenceLine, start: FrenetState, v1: float, d1: float, T: float, t0: float, cfg: LatticeConfig):
    lon = poly_solve((start.s, start.s_dot, start.s_ddot), [(1, v1), (2, 0.0)], T, 4)
    lat = poly_solve((start.d, start.d_dot, start.d_ddot), [(0, d1), (1, 0.0), (2, 0.0)], T, 5)
    states, frenet, jerk, lat_acc = [], [], [], []
    for k in range(1, cfg.steps + 1):
        t = k * cfg.dt_s
        s, sd, sdd, sddd = held(lon, t, T)
        d, dd, ddd, dddd = held(lat, t, T)
        rx, ry, rh = interp(ref.s, ref.x, s), interp(ref.s, ref.y, s), interp(ref.s, ref.heading, s)
        x, y = rx - d * math.sin(rh), ry + d * math.cos(rh)
        vx = sd * math.cos(rh) - dd * math.sin(rh)
        vy = sd * math.sin(rh) + dd * math.cos(rh)
        h = rh if math.hypot(vx, vy) < 0.1 else math.atan2(vy, vx)
        h = (h + math.pi) % (2 * math.pi) - math.pi
        states.append((t0 + t, x, y, vx, vy, h))
        frenet.append((s, sd, sdd, d, dd, ddd))
        jerk.append(math.hypot(sddd, dddd))
        lat_acc.append(ddd + interp(ref.s, ref.kappa, s) * sd * sd)
    return np.array(states), np.array(frenet), np.array(jerk), np.array(lat_acc)


def feasible(
    cfg: LatticeConfig, ref: ReferenceLine, frenet: np.ndarray, states: np.ndarray, lat_acc: np.ndarray
) -> bool:
    for (s, sd, sdd, d, dd, _ddd), st, a in zip(frenet, states, lat_acc, strict=True):
        if interp(ref.s, ref.kappa, s) * d >= cfg.max_fold:
            return False
        speed = math.hypot(st[3], st[4])
        if sd < -0.05 or speed > cfg.max_speed_mps + 0.05:
            return False
        if sdd > cfg.max_accel_mps2 + 1e-6 or sdd < -cfg.max_decel_mps2 - 1e-6:
            return False
        if abs(dd) > cfg.max_slip * max(sd, 0.0) + 0.1:
            return False
        if abs(a) > cfg.max_lat_accel_mps2:
            return False
        if speed >= 1.0 and abs(a) / speed**2 > cfg.max_curvature_1pm:
            return False
    return True


def lattice(cfg: LatticeConfig, ref: ReferenceLine, start: FrenetState, t0: float, limit: float, lane_w: float):
    """(ids, states, frenet, jerk, lat_acc, feasible) of every (speed, offset, duration), emergency stop excluded."""
    v_ref = max(min(limit, cfg.max_speed_mps), 1.0)
    right = interp(ref.s, ref.right_m, start.s)
    left = interp(ref.s, ref.left_m, start.s)
    # Speeds: evenly between the slowest and fastest reachable in the longest manoeuvre (dv = 2/3 a T, 5 % spare).
    t_max = max(cfg.durations_s)
    hi = min(v_ref, start.s_dot + 0.95 * 2 / 3 * cfg.max_accel_mps2 * t_max)
    lo = min(max(0.0, start.s_dot - 0.95 * 2 / 3 * cfg.max_decel_mps2 * t_max), hi)
    speeds = [lo + (hi - lo) * i / (cfg.speed_samples - 1) for i in range(cfg.speed_samples)]
    out = []
    for v in speeds:
        for d1 in lateral_targets(cfg, start.d, right, left, lane_w):
            for T in cfg.durations_s:
                st, fr, j, a = candidate(ref, start, v, d1, T, t0, cfg)
                out.append((f"v{v:.1f}_d{d1:+.2f}_T{T:.1f}", st, fr, j, a, feasible(cfg, ref, fr, st, a)))
    return out


def cost(
    w: CostWeights,
    risk: float,
    progress: float,
    progress_max: float,
    jerk: np.ndarray,
    lat_acc: np.ndarray,
    end_d: float,
    ok: bool,
) -> float:
    if not ok:
        return math.inf
    p = 1.0 - min(max(progress / progress_max, 0.0), 1.0)
    rms = math.sqrt(sum(j * j for j in jerk) / len(jerk))
    peak = max(abs(a) for a in lat_acc)
    comfort = 0.5 * rms / w.jerk_ref_mps3 + 0.5 * peak / w.lat_accel_ref_mps2
    return w.w_risk * risk + w.w_progress * p + w.w_comfort * comfort + w.w_offset * abs(end_d) / w.lane_width_m
