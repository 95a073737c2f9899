"""Offline multi-vehicle DMPC simulation (the paper's Matlab study, §4.2–4.3). Pure: no I/O.

Every step ``h_s``, every vehicle's :class:`~core.dmpc.DmpcPlanner` is stepped with only the
predictions the others published at the *previous* step (synchronous DMPC); the first input of
each solution is applied to the exact double-integrator model (eq. (24)). Separation is checked on
the continuous trajectory: acceleration is piecewise constant, so positions between steps are
exact quadratics, sampled every ``check_dt_s`` (default 0.01 s) inside each step.

Neighbour filtering (for speed at 100 vehicles): vehicle j is passed to vehicle i only when the
two previous predictions come within ``r_plan + detect_margin + 2·v_max·h + 0.5 m`` (scaled
metric) somewhere on the horizon. The planner's own conflict test (eq. (36)) compares exactly
those predictions, one step shifted, so the filter drops no neighbour it could constrain.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from core.dmpc import DmpcConfig, DmpcPlanner, MpcStep, NeighbourPrediction
from core.errors import ConfigError
from core.scenarios import Scenario

#: Progress callback: (sim time [s], time limit [s], vehicles within tolerance of their goal).
ProgressFn = Callable[[float, float, int], None]
#: Per-step callback: (sim time [s], positions (N, 3) [m], velocities (N, 3) [m/s] at that time,
#: this step's results, one per vehicle).
StepFn = Callable[[float, np.ndarray, np.ndarray, Sequence[MpcStep]], None]


@dataclass(frozen=True)
class OfflineConfig:
    """Settings of the offline simulation."""

    arrive_tol_m: float = 0.1  #: a vehicle has arrived within this distance of its goal [m]
    arrive_speed_mps: float = 0.1  #: ... and below this speed [m/s]
    max_time_s: float | None = None  #: time limit [s]; None: estimated from the distances
    check_dt_s: float = 0.01  #: sampling of the continuous separation check [s]
    filter_neighbours: bool = True  #: pass only neighbours that can conflict (see module doc)

    def __post_init__(self) -> None:
        if not (self.arrive_tol_m > 0 and self.arrive_speed_mps > 0):
            raise ConfigError("arrival tolerances must be > 0")
        if self.max_time_s is not None and not (self.max_time_s > 0 and math.isfinite(self.max_time_s)):
            raise ConfigError(f"max_time_s must be a positive number of seconds, got {self.max_time_s}")
        if not (0 < self.check_dt_s <= 0.01):
            raise ConfigError(f"check_dt_s must be in (0, 0.01] s, got {self.check_dt_s}")


@dataclass(frozen=True)
class OfflineResult:
    """Outcome of :func:`simulate`. Arrays in the fleet ENU frame; ``pos_enu_m[s, i]`` [m] is
    vehicle i at ``times_s[s]`` [s], ``accel_enu_mps2[s, i]`` the input applied on [t_s, t_s+h)."""

    scenario: str
    n: int
    r_min_m: float
    scale_z_c: float
    times_s: np.ndarray  # (S+1,)
    pos_enu_m: np.ndarray  # (S+1, N, 3)
    vel_enu_mps: np.ndarray  # (S+1, N, 3)
    accel_enu_mps2: np.ndarray  # (S, N, 3)
    goal_enu_m: np.ndarray  # (N, 3)
    dense_times_s: np.ndarray  # (D,) continuous-check sample times [s]
    dense_min_sep_m: np.ndarray  # (D,) smallest Euclidean pair distance at each sample [m]
    dense_min_scaled_sep_m: np.ndarray  # (D,) smallest scaled pair distance [m]
    min_separation_m: float
    min_scaled_separation_m: float
    min_pair: tuple[int, int]
    min_pair_time_s: float
    start_min_scaled_separation_m: float
    goal_min_scaled_separation_m: float
    collision_free: bool
    all_arrived: bool
    arrival_time_s: float | None
    max_final_error_m: float
    steps: int
    vehicle_steps: int
    infeasible_steps: int  #: steps that fell back (QP infeasible / failed), all handled
    slack_steps: int  #: steps whose QP relaxed a collision constraint (ε < −1 mm)
    solve_ms: np.ndarray  # (vehicle_steps,) build + solve per vehicle step [ms]
    iterations: np.ndarray  # (vehicle_steps,)
    wall_s: float
    cpu_s: float  #: process CPU time of the whole simulation [s] (unaffected by other load)
    status_counts: dict[str, int] = field(default_factory=dict)

    @property
    def solve_ms_p50(self) -> float:
        return float(np.percentile(self.solve_ms, 50)) if self.solve_ms.size else 0.0

    @property
    def solve_ms_p99(self) -> float:
        return float(np.percentile(self.solve_ms, 99)) if self.solve_ms.size else 0.0

    def summary(self) -> dict:
        """The JSON summary of ``gcs plan --json``."""
        return {
            "scenario": self.scenario,
            "n": self.n,
            "collision_free": self.collision_free,
            "min_separation_m": round(self.min_separation_m, 4),
            "min_scaled_separation_m": round(self.min_scaled_separation_m, 4),
            "r_min_m": self.r_min_m,
            "scale_z_c": self.scale_z_c,
            "min_pair": list(self.min_pair),
            "min_pair_time_s": round(self.min_pair_time_s, 3),
            "start_min_scaled_separation_m": round(self.start_min_scaled_separation_m, 4),
            "goal_min_scaled_separation_m": round(self.goal_min_scaled_separation_m, 4),
            "all_arrived": self.all_arrived,
            "arrival_time_s": None if self.arrival_time_s is None else round(self.arrival_time_s, 2),
            "max_final_error_m": round(self.max_final_error_m, 4),
            "steps": self.steps,
            "vehicle_steps": self.vehicle_steps,
            "infeasible_steps": self.infeasible_steps,
            "slack_steps": self.slack_steps,
            "solve_ms_p50": round(self.solve_ms_p50, 4),
            "solve_ms_p99": round(self.solve_ms_p99, 4),
            "wall_s": round(self.wall_s, 3),
            "cpu_s": round(self.cpu_s, 3),
            "status_counts": dict(self.status_counts),
        }


def pairwise_scaled(pos_enu_m: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Scaled distances ``||M⁻¹(p_i − p_j)||₂`` over the last two axes: (..., N, 3) → (..., N, N),
    diagonal set to inf."""
    d = (pos_enu_m[..., :, None, :] - pos_enu_m[..., None, :, :]) / scale
    out = np.sqrt(np.sum(d * d, axis=-1))
    n = pos_enu_m.shape[-2]
    idx = np.arange(n)
    out[..., idx, idx] = np.inf
    return out


def _near_pairs(preds_pos: np.ndarray, scale: np.ndarray, radius_m: float) -> np.ndarray:
    """(N, N) bool: pairs whose predictions (N, K, 3) come within ``radius_m`` (scaled) at a
    common sample. Bounding spheres first, exact check on the surviving pairs only."""
    n = preds_pos.shape[0]
    sp = preds_pos / scale
    centre = 0.5 * (sp.max(axis=1) + sp.min(axis=1))
    rad = np.linalg.norm(sp - centre[:, None, :], axis=2).max(axis=1)
    dc = np.linalg.norm(centre[:, None, :] - centre[None, :, :], axis=2)
    cand = dc - rad[:, None] - rad[None, :] < radius_m
    np.fill_diagonal(cand, False)
    ii, jj = np.nonzero(np.triu(cand))
    near = np.zeros((n, n), dtype=bool)
    if ii.size:
        d = np.linalg.norm(sp[ii] - sp[jj], axis=2).min(axis=1)
        hit = d < radius_m
        near[ii[hit], jj[hit]] = True
        near[jj[hit], ii[hit]] = True
    return near


def _dense_check(
    pos: np.ndarray, vel: np.ndarray, acc: np.ndarray, tau: np.ndarray, scale: np.ndarray, check_r: float
) -> tuple[np.ndarray, np.ndarray, tuple[int, int], int]:
    """Smallest scaled and Euclidean pair distances at ``t + tau`` on the exact quadratic
    trajectories of one step. Pairs farther than ``check_r`` (scaled) at the step start are
    skipped: they cannot come close within the step, so the minima are exact whenever they are
    below ``check_r``, and otherwise the smallest start-of-step distance (a lower-accuracy curve
    only far from any conflict). Returns (scaled (T,), Euclidean (T,), closest pair, sample)."""
    d0 = pairwise_scaled(pos, scale)
    ii, jj = np.nonzero(np.triu(d0 < check_r, 1))
    if ii.size == 0:
        flat = int(np.argmin(d0))
        n = pos.shape[0]
        m0 = float(d0.min())
        me0 = float(np.min(pairwise_scaled(pos, np.ones(3))))
        return np.full(tau.shape, m0), np.full(tau.shape, me0), (flat // n, flat % n), 0
    dp = pos[ii] - pos[jj]
    dv = vel[ii] - vel[jj]
    da = acc[ii] - acc[jj]
    rel = dp[None] + tau[:, None, None] * dv[None] + 0.5 * (tau**2)[:, None, None] * da[None]  # (T, P, 3)
    de = np.sqrt(np.sum(rel * rel, axis=2))
    rs = rel / scale
    ds = np.sqrt(np.sum(rs * rs, axis=2))
    ms = ds.min(axis=1)
    k = int(np.argmin(ms))
    p = int(np.argmin(ds[k]))
    return ms, de.min(axis=1), (int(ii[p]), int(jj[p])), k


def estimate_time_limit_s(scenario: Scenario, cfg: DmpcConfig) -> float:
    """A generous time limit for a transition [s]: straight-line time at the speed limits ×1.5
    plus 30 s."""
    d = scenario.goal_enu_m - scenario.start_enu_m
    t_xy = np.linalg.norm(d[:, :2], axis=1) / (cfg.vel_max_xy_mps * math.cos(math.pi / cfg.vel_polygon_sides))
    t_z = np.where(d[:, 2] > 0, d[:, 2] / cfg.vel_max_up_mps, -d[:, 2] / cfg.vel_max_down_mps)
    return float(1.5 * np.max(np.maximum(t_xy, t_z)) + 30.0)


def simulate(
    scenario: Scenario,
    config: DmpcConfig | None = None,
    sim: OfflineConfig | None = None,
    *,
    progress: ProgressFn | None = None,
    on_step: StepFn | None = None,
) -> OfflineResult:
    """Fly ``scenario`` with one DMPC planner per vehicle; see the module docstring."""
    cfg = config or DmpcConfig()
    sim = sim or OfflineConfig()
    t_wall = time.perf_counter()
    t_cpu = time.process_time()
    n = scenario.n
    h = cfg.h_s
    kn = cfg.horizon_k
    scale = cfg.scale_m
    goal = scenario.goal_enu_m
    t_limit = sim.max_time_s if sim.max_time_s is not None else estimate_time_limit_s(scenario, cfg)
    max_steps = int(math.ceil(t_limit / h))
    planners = [DmpcPlanner(i, cfg) for i in range(n)]
    pos = scenario.start_enu_m.copy()
    vel = np.zeros((n, 3))
    # before the first step every vehicle is known to hover at its start
    preds_pos = np.repeat(pos[:, None, :], kn, axis=1)  # (N, K, 3) at t0 = 0
    preds_vel = np.zeros((n, kn, 3))
    preds_t0 = 0.0
    filt_r = cfg.r_plan_m + cfg.detect_margin_m + 2.0 * max(cfg.vel_max_xy_mps, cfg.vel_max_up_mps) * h + 0.5
    # pairs farther apart than this (scaled) at a step start cannot come within r_min in one step
    vmax = max(cfg.vel_max_xy_mps, cfg.vel_max_up_mps, cfg.vel_max_down_mps)
    check_r = cfg.r_min_m + 2.0 * (2.0 * vmax * h + cfg.accel_max_mps2 * h * h) + 1.0
    n_sub = int(math.ceil(h / sim.check_dt_s - 1e-9))
    tau = np.arange(n_sub) * (h / n_sub)  # [0, h)
    times = [0.0]
    pos_hist = [pos.copy()]
    vel_hist = [vel.copy()]
    acc_hist: list[np.ndarray] = []
    dense_t: list[np.ndarray] = []
    dense_e: list[np.ndarray] = []
    dense_s: list[np.ndarray] = []
    best = (math.inf, math.inf, (0, 1), 0.0)  # (scaled, euclid, pair, t)
    solve_ms: list[float] = []
    iters: list[int] = []
    infeasible = 0
    slack_steps = 0
    status_counts: dict[str, int] = {}
    arrival_time: float | None = None
    step = 0
    t = 0.0
    for step in range(max_steps):
        t = step * h
        # neighbour candidates from the previous predictions (module docstring)
        if n > 1 and sim.filter_neighbours:
            near = _near_pairs(preds_pos, scale, filt_r)
        else:
            near = ~np.eye(n, dtype=bool)
        preds = [NeighbourPrediction(j, preds_t0, preds_pos[j], preds_vel[j], h) for j in range(n)]
        results: list[MpcStep] = []
        for i, planner in enumerate(planners):
            nbs = [preds[j] for j in np.nonzero(near[i])[0]]
            r = planner.step(t, pos[i], vel[i], goal[i], nbs)
            results.append(r)
            solve_ms.append(r.total_ms)
            iters.append(r.iterations)
            status_counts[r.status] = status_counts.get(r.status, 0) + 1
            if not r.solved:
                infeasible += 1
            if r.slack and min(r.slack) < -1e-3:
                slack_steps += 1
        if on_step is not None:
            on_step(t, pos, vel, results)
        acc = np.stack([r.accel_enu_mps2[0] for r in results])
        # continuous separation check on [t, t + h): exact quadratic positions
        if n > 1:
            ms, me, pair, k = _dense_check(pos, vel, acc, tau, scale, check_r)
            dense_t.append(t + tau)
            dense_s.append(ms)
            dense_e.append(me)
            if ms[k] < best[0]:
                best = (float(ms[k]), best[1], pair, float(t + tau[k]))
            best = (best[0], min(best[1], float(me.min())), best[2], best[3])
        pos = pos + h * vel + 0.5 * h * h * acc
        vel = vel + h * acc
        preds_pos = np.stack([r.pred_pos_enu_m for r in results])
        preds_vel = np.stack([r.pred_vel_enu_mps for r in results])
        preds_t0 = t + h
        times.append(t + h)
        pos_hist.append(pos.copy())
        vel_hist.append(vel.copy())
        acc_hist.append(acc)
        err = np.linalg.norm(pos - goal, axis=1)
        arrived = (err <= sim.arrive_tol_m) & (np.linalg.norm(vel, axis=1) <= sim.arrive_speed_mps)
        if progress is not None:
            progress(t + h, t_limit, int(arrived.sum()))
        if arrived.all():
            arrival_time = t + h
            break
    # final sample
    if n > 1:
        dfin = pairwise_scaled(pos, scale)
        fin = float(dfin.min())
        dense_t.append(np.array([times[-1]]))
        dense_s.append(np.array([fin]))
        dense_e.append(np.array([float(pairwise_scaled(pos, np.ones(3)).min())]))
        if fin < best[0]:
            flat = int(np.argmin(dfin))
            best = (fin, best[1], (flat // n, flat % n), times[-1])
        best = (best[0], min(best[1], float(dense_e[-1][0])), best[2], best[3])
    err = np.linalg.norm(pos - goal, axis=1)
    start_sep = float(pairwise_scaled(scenario.start_enu_m, scale).min()) if n > 1 else math.inf
    goal_sep = float(pairwise_scaled(goal, scale).min()) if n > 1 else math.inf
    return OfflineResult(
        scenario=scenario.name,
        n=n,
        r_min_m=cfg.r_min_m,
        scale_z_c=cfg.scale_z_c,
        times_s=np.asarray(times),
        pos_enu_m=np.stack(pos_hist),
        vel_enu_mps=np.stack(vel_hist),
        accel_enu_mps2=np.stack(acc_hist) if acc_hist else np.zeros((0, n, 3)),
        goal_enu_m=goal.copy(),
        dense_times_s=np.concatenate(dense_t) if dense_t else np.zeros(0),
        dense_min_sep_m=np.concatenate(dense_e) if dense_e else np.zeros(0),
        dense_min_scaled_sep_m=np.concatenate(dense_s) if dense_s else np.zeros(0),
        min_separation_m=best[1],
        min_scaled_separation_m=best[0],
        min_pair=best[2],
        min_pair_time_s=best[3],
        start_min_scaled_separation_m=start_sep,
        goal_min_scaled_separation_m=goal_sep,
        collision_free=bool(best[0] >= cfg.r_min_m - 1e-9),
        all_arrived=bool(np.all(err <= sim.arrive_tol_m)),
        arrival_time_s=arrival_time,
        max_final_error_m=float(err.max()),
        steps=len(acc_hist),
        vehicle_steps=len(solve_ms),
        infeasible_steps=infeasible,
        slack_steps=slack_steps,
        solve_ms=np.asarray(solve_ms),
        iterations=np.asarray(iters),
        wall_s=time.perf_counter() - t_wall,
        cpu_s=time.process_time() - t_cpu,
        status_counts=status_counts,
    )
