"""Hand-made run logs with known answers (for the analysis tests).

Each factory writes a log with :class:`gcs.runlog.writer.RunLogger` and returns the answers the
analysis must find, worked out by hand in the docstring.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gcs.runlog.writer import RunLogger

NS = 1_000_000_000
T0_NS = 5_000 * NS  # telemetry clock at the first sample (not zero: times are relative)


@dataclass
class Known:
    path: Path
    answers: dict = field(default_factory=dict)


def _meta(r_min_m: float = 1.5, c: float = 2.0) -> dict:
    return {"mission": {"name": "factory"},
            "config": {"dmpc": {"r_min_m": r_min_m, "scale_z_c": c, "norm_n": 2, "h_s": 0.2}},
            "backend": {"name": "factory"}}


def write_tracks(log: RunLogger, tracks: dict[int, Callable[[float], np.ndarray]],
                 duration_s: float, rate_hz: float = 10.0,
                 offsets_s: dict[int, float] | None = None) -> None:
    """Log poses of every vehicle at ``rate_hz``, vehicle i shifted by ``offsets_s[i]``."""
    offsets_s = offsets_s or {}
    n = int(round(duration_s * rate_hz)) + 1
    for k in range(n):
        for i, f in tracks.items():
            t = k / rate_hz + offsets_s.get(i, 0.0)
            if t > duration_s + 1e-9:
                continue
            log.log_pose(i, T0_NS + round(t * NS), f(t))


def two_vehicles_passing(path: Path, d_min_m: float = 0.9, t_cross_s: float = 10.0,
                         speed_mps: float = 1.0, r_min_m: float = 1.5,
                         vertical: bool = False) -> Known:
    """Vehicle 0 flies +x, vehicle 1 flies −x, offset ``d_min_m`` in y (or z if ``vertical``),
    both at ``speed_mps``; they pass at ``t_cross_s``. Vehicle 1's samples are 0.03 s later
    than vehicle 0's (so the analysis must interpolate).

    Distance d(t) = sqrt((2v(t − tc))² + d²): minimum d at tc; d < r_min while
    |t − tc| < sqrt(r² − d²) / (2v), i.e. for sqrt(r² − d²)/v seconds in total.
    Vertical offset: the ellipsoid metric (c = 2) sees d/2.
    """
    v = speed_mps
    off = np.array([0.0, 0.0, d_min_m]) if vertical else np.array([0.0, d_min_m, 0.0])
    tracks = {0: lambda t: np.array([v * (t - t_cross_s), 0.0, 10.0]),
              1: lambda t: np.array([-v * (t - t_cross_s), 0.0, 10.0]) + off}
    with RunLogger(path, _meta(r_min_m)) as log:
        write_tracks(log, tracks, 2 * t_cross_s, offsets_s={1: 0.03})
    below = math.sqrt(max(r_min_m ** 2 - d_min_m ** 2, 0.0)) / v
    return Known(path, {"min_separation_m": d_min_m, "min_time_s": t_cross_s, "min_pair": [0, 1],
                        "time_below_r_min_s": below, "ellipsoid_m": d_min_m / 2 if vertical
                        else d_min_m, "violations": 1 if d_min_m < r_min_m else 0})


def datagram_counts(path: Path) -> Known:
    """Two vehicles hovering 5 m apart; UDP reports are cumulative, so only the last one of
    each vehicle counts: vehicle 0 ends with stale 3 + corrupt 1, vehicle 1 with injected 5:
    9 dropped in total, 40 + 38 = 78 received. Ages 1→0: 10, 20, 30, 40 ms (p50 25);
    0→1: 5 ms."""
    with RunLogger(path, _meta()) as log:
        write_tracks(log, {0: lambda t: np.array([0.0, 0.0, 10.0]),
                           1: lambda t: np.array([5.0, 0.0, 10.0])}, 3.0)
        log.log_udp_stats(0, T0_NS + 1 * NS, received=20, dropped={"stale": 1},
                          age_ms={1: [10.0, 20.0]})
        log.log_udp_stats(0, T0_NS + 2 * NS, received=40, dropped={"stale": 3, "corrupt": 1},
                          age_ms={1: [30.0, 40.0]})
        log.log_udp_stats(1, T0_NS + 1 * NS, received=10, dropped={"injected": 2}, age_ms={0: 5.0})
        log.log_udp_stats(1, T0_NS + 2 * NS, received=38, dropped={"injected": 5})
    return Known(path, {"dropped_datagrams": 9, "received_datagrams": 78,
                        "dropped_by_reason": {"stale": 3, "corrupt": 1, "injected": 5},
                        "age_1_0_p50": 25.0, "age_0_1_p50": 5.0})


def arrival_and_solver(path: Path) -> Known:
    """Two vehicles each fly a straight line to their slot at 1 m/s and stop.

    Assignment logged at t = 2 s (the transform start). Vehicle 0: from (0,0,10) to slot
    (10,0,10) over t = 2..12 s, then hovers 0.2 m short in x... it stops at x = 9.8, so its
    final error is 0.2 m; it is within 0.5 m from x = 9.5 (t = 11.5 s): arrival 9.5 s after
    the transform start. Vehicle 1: from (0,5,10) to (0,15,10) over 2..12 s exactly: within
    0.5 m from t = 11.5 s: arrival 9.5 s, final error 0. Path lengths 9.8 m and 10 m (the
    straight-line distance to the slot is 10 m for both).

    Setpoints lead the pose by 0.3 m in +x for vehicle 0 (RMS tracking error 0.3 m).
    DMPC: vehicle 0 solve_ms 1..100 (p50 50.5), 3 fallback steps, 2 steps late
    (lateness 150 ms > h/2 = 100 ms); vehicle 1 no DMPC messages.
    Velocity (state): vehicle 0 1 m/s in x while moving → max speed 1 m/s.
    """
    def p0(t: float) -> np.ndarray:
        return np.array([min(max(t - 2.0, 0.0), 9.8), 0.0, 10.0])

    def p1(t: float) -> np.ndarray:
        return np.array([0.0, 5.0 + min(max(t - 2.0, 0.0), 10.0), 10.0])

    start = np.array([[0.0, 0.0, 10.0], [0.0, 5.0, 10.0]])
    goal_formation = np.array([[0.0, 15.0, 10.0], [10.0, 0.0, 10.0]])  # slots; 0 -> 1, 1 -> 0
    with RunLogger(path, _meta()) as log:
        write_tracks(log, {0: p0, 1: p1}, 20.0)
        log.log_assignment(T0_NS + 2 * NS, {"method": "improved-ga", "assignment": [1, 0],
                                            "d_sum_m": 20.0, "t_max_s": 2.0, "crossings": 0,
                                            "cost": 2.0},
                           start_enu_m=start, goal_enu_m=goal_formation)
        for k in range(100):
            t = 2.0 + 0.1 * k
            t_ns = T0_NS + round(t * NS)
            log.log_setpoint(0, t_ns, p0(t) + (0.3, 0, 0), (1.0, 0, 0))
            log.log_state(0, t_ns, (1.0 if 2.0 <= t < 11.8 else 0.0, 0.0, 0.0), "GUIDED", True)
            status = "fallback-shift" if k in (10, 20, 30) else "solved"
            log.log_dmpc_step(0, t_ns, {"status": status, "solve_ms": float(k + 1),
                                        "build_ms": 0.5, "iterations": 10,
                                        "active_constraints": [1] if k == 5 else [],
                                        "slack": [], "pred_pos_enu_m": [p0(t).tolist()] * 15},
                              lateness_ms=150.0 if k in (40, 41) else 1.0)
    return Known(path, {"arrival_time_s": 9.5, "final_error_0": 0.2, "final_error_1": 0.0,
                        "max_final_error_m": 0.2, "path_0": 9.8, "path_1": 10.0,
                        "straight_0": 10.0, "rms_track_0": 0.3, "solve_ms_p50": 50.5,
                        "solve_ms_p99": float(np.percentile(np.arange(1, 101), 99)),
                        "fallback_steps": 3, "late_steps": 2, "max_speed_0": 1.0})


def setpoints_with_lead(path: Path, lead_s: float = 0.2, speed_mps: float = 2.0) -> Known:
    """One vehicle flies its plan exactly: x = speed·(t − 2) from t = 2 s. Its agent sends every
    setpoint ``lead_s`` ahead of the plan, and says so (``plan_t_s``). At the plan time, the
    tracking error is 0; at the stamps it would read speed·lead (0.4 m)."""
    def p0(t: float) -> np.ndarray:
        return np.array([speed_mps * max(t - 2.0, 0.0), 0.0, 10.0])

    with RunLogger(path, _meta()) as log:
        write_tracks(log, {0: p0}, 20.0)
        log.log_assignment(T0_NS + 2 * NS, {"method": "fixed", "assignment": [0], "d_sum_m": 20.0,
                                            "t_max_s": 2.0, "crossings": 0, "cost": 2.0},
                           start_enu_m=[[0.0, 0.0, 10.0]], goal_enu_m=[[20.0, 0.0, 10.0]])
        for k in range(80):
            t = 2.0 + 0.1 * k
            plan_t = t + lead_s
            log.log_setpoint(0, T0_NS + round(t * NS), p0(plan_t), (speed_mps, 0, 0), accel_enu_mps2=(0, 0, 0),
                             plan_t_s=plan_t + T0_NS / NS)
    return Known(path, {"rms_track_0": 0.0, "rms_track_at_stamps_0": speed_mps * lead_s})


def datagram_counts_agent_summaries(path: Path) -> Known:
    """UDP reports in the shape the live agents send (gcs.live.exchange.ExchangeStats.to_dict plus
    the lossy wrapper's ``injected``): per-agent age summaries [s], no per-link samples.
    Vehicle 0: dropped_total 2 (bad-mac 2), injected lost 7; vehicle 1: dropped 0, lost 3.
    Dropped = 2 + 7 + 3 = 12. Worst agent age p95: 80 ms."""
    reasons = {r: 0 for r in ("malformed", "truncated", "bad-version", "bad-mac", "replayed")}
    with RunLogger(path, _meta()) as log:
        write_tracks(log, {0: lambda t: np.array([0.0, 0.0, 10.0]),
                           1: lambda t: np.array([5.0, 0.0, 10.0])}, 2.0)
        log.log_udp_stats(0, T0_NS + NS, 50, {**reasons, "bad-mac": 2}, sent=60,
                          age_s_mean=0.03, age_s_p95=0.08, age_s_max=0.1,
                          injected={"lost": 7, "duplicated": 1, "delayed": 0})
        log.log_udp_stats(1, T0_NS + NS, 40, dict(reasons), sent=60, age_s_mean=0.02,
                          age_s_p95=0.05, age_s_max=0.06,
                          injected={"lost": 3, "duplicated": 0, "delayed": 0})
    return Known(path, {"dropped_datagrams": 12, "received_datagrams": 90, "age_ms_p95": 80.0,
                        "dropped_by_reason": {"bad-mac": 2, "injected-lost": 10}})


def transform_then_land(path: Path) -> Known:
    """One vehicle: ``phase transform`` at t = 2 s, flies (0,0,10) → (5,0,10) at 1 m/s
    (t = 2..7 s), stopping 0.1 m short; ``phase landing`` at t = 10 s, then descends to z = 0
    by t = 20 s. Metrics are over the transform window 2..10 s: final error 0.1 m (not the
    ~10 m of the landed vehicle), path 4.9 m, arrival (0.5 m) at t = 6.5 s → 4.5 s after the
    start."""
    def p0(t: float) -> np.ndarray:
        x = min(max(t - 2.0, 0.0), 4.9)
        z = 10.0 - min(max(t - 10.0, 0.0), 10.0)
        return np.array([x, 0.0, z])

    with RunLogger(path, _meta()) as log:
        log.log_phase("takeoff", T0_NS)
        log.log_phase("transform", T0_NS + 2 * NS)
        log.log_goals(T0_NS + 2 * NS, [[5.0, 0.0, 10.0]])
        write_tracks(log, {0: p0}, 20.0)
        log.log_phase("landing", T0_NS + 10 * NS)
    return Known(path, {"final_error_m": 0.1, "path_length_m": 4.9, "arrival_time_s": 4.5,
                        "transform_end_s": 10.0})


def lost_vehicle(path: Path) -> Known:
    """Three vehicles hover at their slots (final error 0, 0, 0.3 m); vehicle 2's telemetry
    stops at t = 5 s of a 20 s transform (its SITL was killed): it is lost, left out of the
    fleet's arrival and max final error (0.3 m is vehicle 1's), listed in lost_vehicles."""
    goals = np.array([[0.0, 0.0, 10.0], [5.0, 0.0, 10.0], [10.0, 0.0, 10.0]])
    with RunLogger(path, _meta()) as log:
        log.log_phase("transform", T0_NS)
        log.log_goals(T0_NS, goals)
        write_tracks(log, {0: lambda t: goals[0], 1: lambda t: goals[1] + (0.3, 0, 0)}, 20.0)
        write_tracks(log, {2: lambda t: goals[2] + (0, 0, -4.0)}, 5.0)
        log.log_event("error", "vehicle 2 lost", T0_NS + 6 * NS)
    return Known(path, {"lost_vehicles": [2], "max_final_error_m": 0.3, "arrival_time_s": 0.0})


def speeds_per_axis(path: Path, bounds: bool = True) -> Known:
    """Two vehicles; the transform starts at t = 2 s (the assignment). Vehicle 0's state
    velocity: (0, 0, 9) before it (a take-off: outside the window, not counted), then (3, 4, 0)
    for t in [2, 4): 5 m/s horizontally; (0, 0, 2.6) for [4, 6): a 2.6 m/s climb; (0, 0, −1.8)
    for [6, 8]: a 1.8 m/s descent. Vehicle 1: (1, 0, 0.5) throughout. With the logged bounds
    (5, 2.5, 1.5 m/s) the fleet's ratios are 1.0, 1.04 and 1.2, all vehicle 0's."""
    def vel0(t: float) -> tuple[float, float, float]:
        if t < 2.0:
            return (0.0, 0.0, 9.0)
        if t < 4.0:
            return (3.0, 4.0, 0.0)
        if t < 6.0:
            return (0.0, 0.0, 2.6)
        return (0.0, 0.0, -1.8)

    meta = _meta()
    if bounds:
        meta["config"]["dmpc"].update(vel_max_xy_mps=5.0, vel_max_up_mps=2.5, vel_max_down_mps=1.5)
    start = np.array([[0.0, 0.0, 10.0], [0.0, 20.0, 10.0]])
    with RunLogger(path, meta) as log:
        write_tracks(log, {0: lambda t: np.array([0.0, 0.0, 10.0]), 1: lambda t: np.array([0.0, 20.0, 10.0])}, 8.0)
        log.log_assignment(T0_NS + 2 * NS, {"method": "improved-ga", "assignment": [0, 1], "d_sum_m": 0.0,
                                            "t_max_s": 0.0, "crossings": 0, "cost": 0.0},
                           start_enu_m=start, goal_enu_m=start)
        for k in range(81):
            t = 0.1 * k
            log.log_state(0, T0_NS + round(t * NS), vel0(t), "GUIDED", True)
            log.log_state(1, T0_NS + round(t * NS), (1.0, 0.0, 0.5), "GUIDED", True)
    return Known(path, {"xy": (5.0, 1.0), "up": (2.6, 0.5), "down": (1.8, 0.0),
                        "ratio": {"xy": 1.0, "up": 1.04, "down": 1.2} if bounds else {"xy": None, "up": None, "down": None}})
