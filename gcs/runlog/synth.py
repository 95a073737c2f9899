"""Synthetic run logs with realistic rates and sizes (``gcs bench analyze``, tests).

Every vehicle flies a minimum-jerk straight line from a line formation to a grid formation and
hovers; the log carries every channel a live ``gcs transform`` writes, at its real rate
(pose/state 10 Hz, DMPC/setpoint/prediction/GPS 5 Hz, UDP stats 1 Hz, scene 2 Hz, tf 5 Hz).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.config import SAFETY
from gcs.runlog.writer import RunLogger

NS = 1_000_000_000


@dataclass(frozen=True)
class SyntheticRun:
    """What was written (for checking an analysis against it)."""

    path: Path
    n: int
    duration_s: float
    messages: int
    start_enu_m: np.ndarray
    goal_enu_m: np.ndarray
    dropped_total: int


def min_jerk(s: np.ndarray) -> np.ndarray:
    """Minimum-jerk profile 10s³ − 15s⁴ + 6s⁵ of s ∈ [0, 1] (clipped)."""
    s = np.clip(s, 0.0, 1.0)
    return s ** 3 * (10 - 15 * s + 6 * s * s)


def write_synthetic_log(path: str | Path, n: int = 13, duration_s: float = 300.0, *,
                        seed: int = 0, r_min_m: float = SAFETY.r_min_m, t_transform_s: float = 10.0,
                        move_s: float = 60.0, t0_ns: int = 1_000 * NS) -> SyntheticRun:
    """Write a synthetic ``n``-vehicle log of ``duration_s`` to ``path``."""
    rng = np.random.default_rng(seed)
    start = np.array([[4.0 * i, 0.0, 10.0] for i in range(n)])
    cols = max(1, int(math.ceil(math.sqrt(n))))
    goal = np.array([[5.0 * (k % cols), 30.0 + 5.0 * (k // cols), 20.0] for k in range(n)])
    h_s, K = 0.2, 15

    def pos_at(i: int, t: np.ndarray | float) -> np.ndarray:
        s = min_jerk((np.asarray(t, float) - t_transform_s - 0.5 * i) / move_s)
        return start[i] + np.multiply.outer(s, goal[i] - start[i])

    def vel_at(i: int, t: float) -> np.ndarray:
        return (pos_at(i, t + 0.01) - pos_at(i, t - 0.01)) / 0.02

    meta = {"mission": {"start": "line", "goal": "grid", "n": n, "synthetic": True},
            "config": {"dmpc": {"r_min_m": r_min_m, "scale_z_c": 2.0, "norm_n": 2, "h_s": h_s,
                                "horizon_k": K}},
            "backend": {"name": "synthetic"}}
    dropped_total = 0
    with RunLogger(path, meta) as log:
        log.log_phase("takeoff", t0_ns)
        log.log_phase("transform", t0_ns + int(t_transform_s * NS))
        log.log_assignment(t0_ns + int(t_transform_s * NS),
                           {"method": "improved-ga", "assignment": list(range(n)),
                            "d_sum_m": float(np.linalg.norm(goal - start, axis=1).sum()),
                            "t_max_s": 10.0, "crossings": 0, "cost": 3.0, "solve_ms": 50.0},
                           start_enu_m=start, goal_enu_m=goal)
        steps = int(duration_s * 10)
        drops = np.zeros(n, int)
        received = np.zeros(n, int)
        for k in range(steps):
            t = k * 0.1
            pos_now = {}
            for i in range(n):
                ti = t + 0.007 * i  # vehicles' telemetry is not simultaneous
                t_ns = t0_ns + int(ti * NS)
                p = pos_at(i, ti) + rng.normal(0, 0.003, 3)
                v = vel_at(i, ti)
                pos_now[i] = p
                log.log_pose(i, t_ns, p)
                log.log_state(i, t_ns, v, mode="GUIDED", armed=True)
                if k % 2 == 0:
                    log.log_location(i, t_ns, -35.36 + p[1] / 111_111, 149.16 + p[0] / 90_000,
                                     584.0 + p[2], v)
                    tk = ti + h_s * np.arange(1, K + 1)
                    pred = pos_at(i, tk)
                    pv = np.array([vel_at(i, x) for x in tk[:3]] + [vel_at(i, tk[-1])] * (K - 3))
                    solve_ms = float(rng.lognormal(math.log(3.0), 0.3))
                    log.log_setpoint(i, t_ns, pred[0], pv[0])
                    log.log_dmpc_step(i, t_ns, {
                        "vehicle_id": i, "status": "solved" if rng.random() > 0.002 else
                        "fallback-shift", "t_s": ti, "t0_s": ti + h_s, "h_s": h_s,
                        "accel_enu_mps2": rng.normal(0, 0.3, (K, 3)), "pred_pos_enu_m": pred,
                        "pred_vel_enu_mps": pv, "solve_ms": solve_ms,
                        "build_ms": 0.4 + 0.1 * rng.random(), "iterations": int(rng.integers(6, 14)),
                        "active_constraints": [], "slack": [], "conflict_step": -1,
                        "min_pred_sep_m": None, "stale_neighbours": [], "solver_status": "solved",
                        "fallback_count": 0, "lateness_ms": float(rng.exponential(2.0))})
                    log.log_prediction(i, t_ns, ti + h_s, h_s, pred, pv)
                if k % 10 == 9:
                    received[i] += 5 * (n - 1)
                    d = int(rng.random() < 0.3)
                    drops[i] += d
                    log.log_udp_stats(i, t_ns, received=int(received[i]),
                                      dropped={"stale": int(drops[i])},
                                      age_ms={j: list(rng.uniform(5, 40, 5)) for j in range(n)
                                              if j != i})
            t_ns = t0_ns + int(t * NS)
            if k % 2 == 0:
                log.log_tf(t_ns, pos_now)
            if k % 5 == 0:
                log.log_scene(t_ns, pos_now, r_min_m,
                              {i: pos_at(i, t + h_s * np.arange(1, K + 1)) for i in range(n)},
                              ellipsoid_c=2.0)
        log.log_phase("done", t0_ns + int(duration_s * NS))
        dropped_total = int(drops.sum())
        count = log.message_count
    return SyntheticRun(Path(path), n, duration_s, count, start, goal, dropped_total)
