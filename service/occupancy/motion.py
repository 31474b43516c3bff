"""Motion state from a recent track, and constant-turn-rate-and-acceleration (CTRA) propagation.

State per participant: position (x, y), heading theta, speed v >= 0, acceleration a and
yaw rate omega. Propagation integrates dtheta/dt = omega, dv/dt = a with v clamped at 0
(a braking vehicle stops, it never reverses), and dx/dt = v cos(theta), dy/dt = v sin(theta).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "ACCEL_LIMITS_MPS2",
    "YAW_RATE_LIMIT",
    "MotionState",
    "constant_velocity",
    "estimate_state",
    "propagate_ctra",
    "propagate_ctra_each",
]

ACCEL_LIMITS_MPS2 = (-9.0, 5.0)  # physical bounds on an estimated acceleration, m/s^2
YAW_RATE_LIMIT = 1.2  # rad/s; tracks are noisy and an unbounded estimate spins a propagated box
ESTIMATION_WINDOW_S = 1.0  # how much recent track the derivatives are fitted over, s


@dataclass(frozen=True)
class MotionState:
    """Arrays of shape [N]."""

    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    accel: np.ndarray
    yaw_rate: np.ndarray

    @staticmethod
    def stack(states: list[tuple[float, float, float, float, float, float]]) -> MotionState:
        a = np.asarray(states, dtype=np.float64).reshape(-1, 6)
        return MotionState(a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4], a[:, 5])


def _slope(t: np.ndarray, v: np.ndarray) -> float:
    if len(t) < 2:
        return 0.0
    tc = t - t.mean()
    denom = float((tc * tc).sum())
    return float((tc * (v - v.mean())).sum() / denom) if denom > 0 else 0.0


def estimate_state(
    t: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    heading: np.ndarray | None = None,
    vx: np.ndarray | None = None,
    vy: np.ndarray | None = None,
    window_s: float = ESTIMATION_WINDOW_S,
) -> tuple[float, float, float, float, float, float]:
    """(x, y, heading, speed, accel, yaw_rate) at the last sample of a track.

    Velocities and headings are used where given and derived from positions where not.
    Derivatives are least-squares slopes over the last `window_s` seconds.
    """
    t = np.asarray(t, dtype=np.float64)
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    n = len(t)
    if vx is None or vy is None:
        if n >= 2:
            gx, gy = np.gradient(x, t), np.gradient(y, t)
        else:
            gx, gy = np.zeros(1), np.zeros(1)
        vx_a, vy_a = gx, gy
    else:
        vx_a, vy_a = np.asarray(vx, dtype=np.float64), np.asarray(vy, dtype=np.float64)
    speed = np.hypot(vx_a, vy_a)
    if heading is None:
        hd = np.arctan2(vy_a, vx_a)
        # A standing participant's velocity direction is noise: carry the last moving heading.
        moving = speed > 0.5
        if moving.any():
            idx = np.where(moving, np.arange(n), -1)
            idx = np.maximum.accumulate(idx)
            first = int(np.argmax(moving))
            idx[idx < 0] = first
            hd = hd[idx]
        else:
            hd = np.zeros(n)
    else:
        hd = np.asarray(heading, dtype=np.float64)
    sel = t >= t[-1] - window_s - 1e-9
    ts = t[sel]
    accel = float(np.clip(_slope(ts, speed[sel]), *ACCEL_LIMITS_MPS2))
    yaw_rate = float(np.clip(_slope(ts, np.unwrap(hd[sel])), -YAW_RATE_LIMIT, YAW_RATE_LIMIT))
    if speed[-1] < 0.5:
        yaw_rate = 0.0  # turning in place is not how road users move
    return (float(x[-1]), float(y[-1]), float(hd[-1]), float(speed[-1]), accel, yaw_rate)


def propagate_ctra(state: MotionState, times: np.ndarray, substep_s: float = 0.02) -> MotionState:
    """States at `times` (s after the state's own time, ascending, >= 0), each array [N, T]."""
    times = np.asarray(times, dtype=np.float64)
    n = state.x.shape[0]
    t_end = float(times.max()) if times.size else 0.0
    steps = max(int(np.ceil(t_end / substep_s)), 1)
    tau = np.linspace(0.0, steps * substep_s, steps + 1)
    dt = tau[1] - tau[0]
    # Speed is piecewise linear (a, then 0 once stopped): integrate exactly per substep midpoint.
    theta = state.heading[:, None] + state.yaw_rate[:, None] * tau[None, :]
    v = np.maximum(state.speed[:, None] + state.accel[:, None] * tau[None, :], 0.0)
    v_mid = 0.5 * (v[:, 1:] + v[:, :-1])
    th_mid = 0.5 * (theta[:, 1:] + theta[:, :-1])
    x = np.concatenate([state.x[:, None], state.x[:, None] + np.cumsum(v_mid * np.cos(th_mid) * dt, axis=1)], 1)
    y = np.concatenate([state.y[:, None], state.y[:, None] + np.cumsum(v_mid * np.sin(th_mid) * dt, axis=1)], 1)

    idx = np.clip(np.searchsorted(tau, times, side="right") - 1, 0, steps - 1)
    w = np.clip((times - tau[idx]) / dt, 0.0, 1.0)

    def at(arr: np.ndarray) -> np.ndarray:
        return arr[:, idx] * (1.0 - w) + arr[:, idx + 1] * w

    return MotionState(
        at(x),
        at(y),
        state.heading[:, None] + state.yaw_rate[:, None] * times[None, :],
        at(v),
        np.broadcast_to(np.where(v[:, -1:] > 0, state.accel[:, None], 0.0), (n, times.size)).copy(),
        np.broadcast_to(state.yaw_rate[:, None], (n, times.size)).copy(),
    )


def constant_velocity(state: MotionState) -> MotionState:
    """The same participants with a = 0 and omega = 0: CTRA propagation becomes constant velocity."""
    zero = np.zeros_like(state.speed)
    return MotionState(state.x, state.y, state.heading, state.speed, zero, zero.copy())


def propagate_ctra_each(state: MotionState, times: np.ndarray) -> MotionState:
    """Like propagate_ctra, with times [N, T] of each participant's own (e.g. since it was last seen)."""
    times = np.asarray(times, dtype=np.float64)
    union, inverse = np.unique(times, return_inverse=True)
    prop = propagate_ctra(state, union)
    cols = inverse.reshape(times.shape)
    rows = np.arange(times.shape[0])[:, None]
    return MotionState(*(getattr(prop, f)[rows, cols] for f in ("x", "y", "heading", "speed", "accel", "yaw_rate")))
