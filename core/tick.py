"""The control tick shared by the offline simulator and the live agent. Pure: no I/O, no clock."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Plan:
    """A plan to follow: state ``(pos0, vel0)`` at ``t_s`` and piecewise-constant accelerations
    ``accel_enu_mps2[k]`` over ``[t_s + k·h, t_s + (k+1)·h)`` (eq. (24)). ENU, [m], [m/s], [m/s²]."""

    t_s: float
    h_s: float
    pos0_enu_m: np.ndarray
    vel0_enu_mps: np.ndarray
    accel_enu_mps2: np.ndarray
    knots_pos_enu_m: np.ndarray  #: (K+1, 3) positions at t_s + k·h
    knots_vel_enu_mps: np.ndarray

    @classmethod
    def from_step(cls, step: Any, pos0_enu_m: np.ndarray, vel0_enu_mps: np.ndarray) -> "Plan":
        pos0 = np.asarray(pos0_enu_m, float)
        vel0 = np.asarray(vel0_enu_mps, float)
        kp = np.vstack([pos0, step.pred_pos_enu_m])
        kv = np.vstack([vel0, step.pred_vel_enu_mps])
        return cls(step.t_s, step.h_s, pos0, vel0, np.asarray(step.accel_enu_mps2, float), kp, kv)

    @classmethod
    def hold(cls, t_s: float, pos_enu_m: np.ndarray, h_s: float = 0.2) -> "Plan":
        """Hold still at ``pos_enu_m``."""
        p = np.asarray(pos_enu_m, float).reshape(3)
        z = np.zeros(3)
        return cls(t_s, h_s, p, z, np.zeros((1, 3)), np.vstack([p, p]), np.vstack([z, z]))

    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Position [m] and velocity [m/s] (ENU) at mission time ``t_s``; before the plan: its
        start; after its end: its last position, velocity zero (never extrapolated)."""
        k_n = len(self.accel_enu_mps2)
        tau = t_s - self.t_s
        if tau <= 0:
            return self.knots_pos_enu_m[0].copy(), self.knots_vel_enu_mps[0].copy()
        k = int(tau // self.h_s)
        if k >= k_n:
            return self.knots_pos_enu_m[-1].copy(), np.zeros(3)
        dt = tau - k * self.h_s
        p, v, a = self.knots_pos_enu_m[k], self.knots_vel_enu_mps[k], self.accel_enu_mps2[k]
        return p + v * dt + 0.5 * a * dt * dt, v + a * dt
