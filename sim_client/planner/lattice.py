"""A Frenet lattice of candidate trajectories on the AV's route (pure: arrays in, arrays out).

The reference line is the AV's route centreline, resampled every `step_m` and smoothed with a
Gaussian of `sigma_m` so that the corners SUMO's lane shapes leave at junctions (the route is
built without internal lanes: a straight chord joins one edge's last point to the next's first)
become curves a car can follow. On it, each candidate is (target speed) x (lateral offset) x
(manoeuvre duration T), the speeds spread over what the limits let the car reach from its
speed: a quartic in s(t) reaching the target speed with zero acceleration at T, a quintic in
d(t) reaching the target offset with zero lateral speed and acceleration at T (the
Werling et al. 2010 / Frenetix construction), both held constant from T to the horizon. The
states are then mapped to the plane (t, x, y, vx, vy, heading) and checked against the stated
kinematic limits; the last candidate is an emergency stop that is feasible by construction, so a
decision always has somewhere to go.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "FrenetState",
    "Lattice",
    "LatticeConfig",
    "ReferenceLine",
    "build_lattice",
    "quartic_coeffs",
    "quintic_coeffs",
    "reference_line",
    "target_speeds",
    "to_frenet",
]


@dataclass(frozen=True)
class LatticeConfig:
    """The lattice and its feasibility limits; units per field."""

    horizon_s: float = 3.0  # s: every candidate spans (t0, t0 + horizon]
    dt_s: float = 0.1  # s between states (SUMO's step)
    speed_samples: int = 5  # target speeds, evenly from the slowest to the fastest reachable (see target_speeds)
    durations_s: tuple[float, ...] = (1.0, 2.0, 3.0)  # s to reach the target speed and offset
    nudge_m: float = 0.75  # m: the in-lane lateral offsets either side of lane keep
    max_speed_mps: float = 25.0  # m/s: v_ref is min(the lane's speed limit, this)
    max_accel_mps2: float = 3.0  # m/s^2: longitudinal acceleration limit
    max_decel_mps2: float = 6.0  # m/s^2: braking limit (also the emergency stop's deceleration)
    max_curvature_1pm: float = 0.25  # 1/m: path curvature limit (a ~4 m turning radius), checked at >= 1 m/s
    max_lat_accel_mps2: float = 4.0  # m/s^2: lateral acceleration limit (v^2 * curvature)
    max_slip: float = 0.5  # |d'| <= max_slip * s' + 0.1 m/s: no sideways motion of a slow car
    max_fold: float = 0.5  # kappa_ref * d < this: inside a tight bend the Frenet frame folds over

    @property
    def steps(self) -> int:
        return round(self.horizon_s / self.dt_s)


@dataclass(frozen=True)
class ReferenceLine:
    """A smoothed route centreline sampled every `step_m`: arc length s, position, heading, and
    the road's extent either side of it (m, from the route's lane margins)."""

    s: np.ndarray  # [M] m
    x: np.ndarray  # [M]
    y: np.ndarray  # [M]
    heading: np.ndarray  # [M] rad, unwrapped (continuous along s)
    kappa: np.ndarray  # [M] 1/m, curvature (d heading / ds), left turns positive
    right_m: np.ndarray  # [M] how far the road extends to the right of the line
    left_m: np.ndarray  # [M] and to its left

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x, y, heading) at arc lengths s (linear interpolation, clamped to the line)."""
        return np.interp(s, self.s, self.x), np.interp(s, self.s, self.y), np.interp(s, self.s, self.heading)

    def margins(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.interp(s, self.s, self.right_m), np.interp(s, self.s, self.left_m)


def reference_line(
    route_xy: np.ndarray, margins: np.ndarray, step_m: float = 0.5, sigma_m: float = 5.0
) -> ReferenceLine:
    """The reference line of a route polyline [N, 2] with per-point (right, left) margins [N, 2]."""
    seg = np.hypot(*np.diff(route_xy, axis=0).T)
    s_raw = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(int(s_raw[-1] / step_m) + 1, 2)
    s = np.linspace(0.0, s_raw[-1], n)
    x, y = np.interp(s, s_raw, route_xy[:, 0]), np.interp(s, s_raw, route_xy[:, 1])
    half = int(np.ceil(3 * sigma_m / step_m))
    if half > 0 and n > 2:
        k = np.exp(-0.5 * (np.arange(-half, half + 1) * step_m / sigma_m) ** 2)
        k /= k.sum()
        # Edge padding by the end points' tangents keeps the ends where they are (a reflect would bend them).
        t0 = np.array([x[1] - x[0], y[1] - y[0]])
        t1 = np.array([x[-1] - x[-2], y[-1] - y[-2]])
        i = np.arange(1, half + 1)
        px = np.concatenate([x[0] - t0[0] * i[::-1], x, x[-1] + t1[0] * i])
        py = np.concatenate([y[0] - t0[1] * i[::-1], y, y[-1] + t1[1] * i])
        x, y = np.convolve(px, k, mode="valid"), np.convolve(py, k, mode="valid")
    seg = np.hypot(np.diff(x), np.diff(y))
    s = np.concatenate([[0.0], np.cumsum(seg)])
    heading = np.unwrap(np.arctan2(np.gradient(y), np.gradient(x)))
    kappa = np.gradient(heading, s) if n > 2 else np.zeros(n)
    s_m = np.interp(np.linspace(0, 1, n), np.linspace(0, 1, len(s_raw)), s_raw)  # raw s of each sample
    right = np.interp(s_m, s_raw, margins[:, 0])
    left = np.interp(s_m, s_raw, margins[:, 1])
    return ReferenceLine(s, x, y, heading, kappa, right, left)


def to_frenet(ref: ReferenceLine, x: float, y: float, heading: float) -> tuple[float, float, float]:
    """(s, d, heading minus the line's heading, wrapped to [-pi, pi]) of a pose: the nearest
    sample of the line, refined by projecting on its segment."""
    i = int(np.argmin((ref.x - x) ** 2 + (ref.y - y) ** 2))
    i = min(i, len(ref.s) - 2)
    ax, ay = ref.x[i], ref.y[i]
    dx, dy = ref.x[i + 1] - ax, ref.y[i + 1] - ay
    seg2 = max(dx * dx + dy * dy, 1e-12)
    u = ((x - ax) * dx + (y - ay) * dy) / seg2
    s = float(ref.s[i] + u * np.sqrt(seg2))
    d = float((dx * (y - ay) - dy * (x - ax)) / np.sqrt(seg2))
    href = float(np.interp(s, ref.s, ref.heading))
    err = (heading - href + np.pi) % (2 * np.pi) - np.pi
    return s, d, float(err)


@dataclass(frozen=True)
class FrenetState:
    """The AV's state in the Frenet frame at the decision time (m, m/s, m/s^2)."""

    s: float
    s_dot: float
    s_ddot: float
    d: float
    d_dot: float
    d_ddot: float


@dataclass(frozen=True)
class Lattice:
    """C candidates of T states. `states[c, k]` = (t, x, y, vx, vy, heading) at t0 + (k+1) dt;
    `frenet[c, k]` = (s, s', s'', d, d', d''); per-candidate jerk (m/s^3, longitudinal and lateral
    combined) and lateral acceleration (m/s^2) per step for the comfort cost; `feasible[c]`."""

    ids: list[str]
    states: np.ndarray  # [C, T, 6]
    frenet: np.ndarray  # [C, T, 6]
    jerk: np.ndarray  # [C, T]
    lat_accel: np.ndarray  # [C, T]
    feasible: np.ndarray  # [C] bool
    v_ref: float  # m/s: the speed the targets are shares of

    def __len__(self) -> int:
        return len(self.ids)


def quartic_coeffs(s0: float, v0: float, a0: float, v1: Any, T: Any) -> np.ndarray:
    """Coefficients c0..c4 (last axis) of s(t) with s(0)=s0, s'(0)=v0, s''(0)=a0, s'(T)=v1,
    s''(T)=0; v1 and T may be arrays (one polynomial per element)."""
    v1, T = np.asarray(v1, dtype=float), np.asarray(T, dtype=float)
    # The 2x2 system [3T^2 4T^3; 6T 12T^2] [c3 c4] = [b1 b2] in closed form (determinant 12 T^4).
    b1 = v1 - v0 - a0 * T
    b2 = -a0
    det = 12.0 * T**4
    c3 = (b1 * 12 * T**2 - 4 * T**3 * b2) / det
    c4 = (3 * T**2 * b2 - 6 * T * b1) / det
    return np.stack(np.broadcast_arrays(s0, v0, a0 / 2.0, c3, c4), axis=-1)


def quintic_coeffs(d0: float, v0: float, a0: float, d1: Any, T: Any) -> np.ndarray:
    """Coefficients c0..c5 (last axis) of d(t) with d(0)=d0, d'(0)=v0, d''(0)=a0, d(T)=d1,
    d'(T)=0, d''(T)=0; d1 and T may be arrays."""
    d1, T = np.asarray(d1, dtype=float), np.asarray(T, dtype=float)
    c0, c1, c2 = d0, v0, a0 / 2.0
    h = d1 - (c0 + c1 * T + c2 * T**2)
    g = -(c1 + 2 * c2 * T)
    k = -2 * c2
    c3 = (10 * h - 4 * g * T + 0.5 * k * T**2) / T**3
    c4 = (-15 * h + 7 * g * T - k * T**2) / T**4
    c5 = (6 * h - 3 * g * T + 0.5 * k * T**2) / T**5
    return np.stack(np.broadcast_arrays(c0, c1, c2, c3, c4, c5), axis=-1)


def _poly(coeffs: np.ndarray, t: np.ndarray, T: np.ndarray) -> np.ndarray:
    """[C, T, 4] value, first, second and third derivative at t [T] of polynomials [C, n], each held
    from its own end time T[c] on at constant first derivative (values extrapolated linearly)."""
    n = coeffs.shape[1]
    tc = np.minimum(t[None, :], T[:, None])  # [C, T]
    powers = tc[..., None] ** np.arange(n)  # [C, T, n]
    out = np.empty((coeffs.shape[0], t.size, 4))
    for order in range(4):
        p = np.arange(order, n)
        fac = np.array([math.perm(int(q), order) for q in p], dtype=float)  # p! / (p - order)!
        out[..., order] = (coeffs[:, None, order:] * fac * powers[..., : n - order]).sum(axis=-1)
    past = t[None, :] > T[:, None]
    out[..., 0] = np.where(past, out[..., 0] + out[..., 1] * (t[None, :] - tc), out[..., 0])
    out[..., 2] = np.where(past, 0.0, out[..., 2])
    out[..., 3] = np.where(past, 0.0, out[..., 3])
    return out


def target_speeds(cfg: LatticeConfig, v0: float, v_ref: float) -> np.ndarray:
    """`speed_samples` target speeds from the slowest to the fastest the longest manoeuvre can reach
    within the acceleration limits (a quartic's peak acceleration is 1.5 dv / T from rest in
    acceleration, so dv <= 2/3 a T, with 5 % to spare), clipped to [0, v_ref]. Targets spread
    over [0, v_ref] instead would leave a car between two of them unable to reach the next one
    up (at v_ref 25 m/s they are 6.25 m/s apart, more than 3 s at 3 m/s^2 gives)."""
    t_max = max(cfg.durations_s)
    up = 0.95 * 2.0 / 3.0 * cfg.max_accel_mps2 * t_max
    down = 0.95 * 2.0 / 3.0 * cfg.max_decel_mps2 * t_max
    hi = min(v_ref, v0 + up)
    lo = min(max(0.0, v0 - down), hi)
    return np.linspace(lo, hi, cfg.speed_samples)


def lateral_targets(cfg: LatticeConfig, d0: float, right_m: float, left_m: float, lane_w: float) -> list[float]:
    """Lane keep, the in-lane nudges, and the adjacent lanes' centres where the road has them
    (a lane centre at `lane_w` from the reference needs the road to extend lane_w / 2 past it)."""
    out = [0.0, -cfg.nudge_m, cfg.nudge_m]
    if right_m >= 1.5 * lane_w - 0.1:
        out.append(-lane_w)
    if left_m >= 1.5 * lane_w - 0.1:
        out.append(lane_w)
    return out


def build_lattice(
    cfg: LatticeConfig,
    ref: ReferenceLine,
    start: FrenetState,
    t0: float,
    speed_limit_mps: float,
    lane_width_m: float = 3.2,
) -> Lattice:
    """The candidates from `start` at time t0: every (speed, offset, duration), then the emergency stop."""
    v_ref = max(min(speed_limit_mps, cfg.max_speed_mps), 1.0)
    right, left = ref.margins(np.array([start.s]))
    offs = lateral_targets(cfg, start.d, float(right[0]), float(left[0]), lane_width_m)
    speeds = target_speeds(cfg, start.s_dot, v_ref)
    combos = [(float(v), d, T) for v in speeds for d in offs for T in cfg.durations_s]
    ids = [f"v{v:.1f}_d{d:+.2f}_T{T:.1f}" for v, d, T in combos]
    t = np.arange(1, cfg.steps + 1) * cfg.dt_s
    Ts = np.array([c[2] for c in combos])
    lon_c = quartic_coeffs(start.s, start.s_dot, start.s_ddot, np.array([c[0] for c in combos]), Ts)
    lat_c = quintic_coeffs(start.d, start.d_dot, start.d_ddot, np.array([c[1] for c in combos]), Ts)
    lon = _poly(lon_c, t, Ts)
    lat = _poly(lat_c, t, Ts)
    # The emergency stop: maximum deceleration to rest, the lateral offset held where it is.
    v_stop = np.maximum(start.s_dot - cfg.max_decel_mps2 * t, 0.0)
    t_stop = start.s_dot / cfg.max_decel_mps2 if start.s_dot > 0 else 0.0
    tt = np.minimum(t, t_stop)
    s_stop = start.s + start.s_dot * tt - 0.5 * cfg.max_decel_mps2 * tt**2
    stop_lon = np.stack([s_stop, v_stop, np.where(t < t_stop, -cfg.max_decel_mps2, 0.0), np.zeros_like(t)], -1)
    stop_lat = np.stack([np.full_like(t, start.d), np.zeros_like(t), np.zeros_like(t), np.zeros_like(t)], -1)
    lon = np.concatenate([lon, stop_lon[None]], axis=0)
    lat = np.concatenate([lat, stop_lat[None]], axis=0)
    ids.append("stop")
    frenet = np.concatenate([lon[..., :3], lat[..., :3]], axis=-1)
    states, lat_acc = frenet_to_states(ref, frenet, t0 + t)
    jerk = np.hypot(lon[..., 3], lat[..., 3])
    feasible = _feasible(cfg, ref, frenet, states, lat_acc)
    feasible[-1] = True
    return Lattice(ids, states, frenet, jerk, lat_acc, feasible, v_ref)


def frenet_to_states(ref: ReferenceLine, frenet: np.ndarray, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Frenet [C, T, 6] -> (states [C, T, 6] = t, x, y, vx, vy, heading; lateral acceleration [C, T])."""
    s, sd, d, dd = frenet[..., 0], frenet[..., 1], frenet[..., 3], frenet[..., 4]
    rx, ry, rh = ref.at(s)
    nx, ny = -np.sin(rh), np.cos(rh)
    x, y = rx + d * nx, ry + d * ny
    # Velocity: along the line s' (the line's own curvature is small after smoothing and is left
    # out of the (1 - kappa d) factor) plus d' across it.
    tx, ty = np.cos(rh), np.sin(rh)
    vx, vy = sd * tx + dd * nx, sd * ty + dd * ny
    speed = np.hypot(vx, vy)
    # Below 0.1 m/s the direction of v is noise: the line's heading stands in.
    heading = np.where(speed < 0.1, rh, np.arctan2(vy, vx))
    # Lateral acceleration: across the line d'' plus the centripetal part of following it.
    lat_acc = frenet[..., 5] + np.interp(s, ref.s, ref.kappa) * sd * sd
    t = np.broadcast_to(times, s.shape)
    heading = (heading + np.pi) % (2 * np.pi) - np.pi
    return np.stack([t, x, y, vx, vy, heading], axis=-1), lat_acc


def _feasible(
    cfg: LatticeConfig, ref: ReferenceLine, frenet: np.ndarray, states: np.ndarray, lat_acc: np.ndarray
) -> np.ndarray:
    s, sd, sdd, d, dd = frenet[..., 0], frenet[..., 1], frenet[..., 2], frenet[..., 3], frenet[..., 4]
    speed = np.hypot(states[..., 3], states[..., 4])
    ok = (sd >= -0.05).all(axis=1) & (speed <= cfg.max_speed_mps + 0.05).all(axis=1)
    ok &= (sdd <= cfg.max_accel_mps2 + 1e-6).all(axis=1) & (sdd >= -cfg.max_decel_mps2 - 1e-6).all(axis=1)
    ok &= (np.interp(s, ref.s, ref.kappa) * d < cfg.max_fold).all(axis=1)
    ok &= (np.abs(dd) <= cfg.max_slip * np.maximum(sd, 0.0) + 0.1).all(axis=1)
    ok &= (np.abs(lat_acc) <= cfg.max_lat_accel_mps2).all(axis=1)
    curv = np.where(speed >= 1.0, np.abs(lat_acc) / np.maximum(speed, 1.0) ** 2, 0.0)
    ok &= (curv <= cfg.max_curvature_1pm).all(axis=1)
    return np.asarray(ok)
