"""Offline multi-vehicle DMPC simulation (the paper's Matlab study, §4.2–4.3). Pure: no I/O.

Every step ``h_s``, every vehicle's :class:`~core.tick.ControlTick` (the same tick the live agent
runs) is stepped with only the predictions the others published at the *previous* step
(synchronous DMPC), after the same stale-neighbour rule (:func:`core.tick.neighbour_views`); the
first input of each plan is applied to the exact double-integrator model (eq. (24)), so the tick's
initial state always comes from its plan. For speed at 100 vehicles each tick is handed only the
neighbours whose published predictions come within :func:`core.tick.prefilter_radius_m` of its own
(:func:`core.tick.near_pairs`, one batched test per step); the planner could constrain no other,
so no plan changes (``filter_neighbours=False`` hands every tick everything, as live). Separation is checked on the continuous trajectory in
both metrics (:mod:`core.separation`): acceleration is piecewise constant, so positions between
steps are exact quadratics, sampled every ``check_dt_s`` (default 0.01 s) inside each step.

A **vehicle model** (``model=``, :class:`VehicleModel`) replaces the exact double integrator by
vehicles that fly the plans as the live ones do: ``sitl.builtin.model.ArduCopterModel`` flies the
embedded simulator's copters in process, with setpoints streamed between ticks as the live agent
streams them, and hands each tick the measured state (so the tick re-plans from the plan or the
measurement, as live). Separation is then checked on the vehicles' true positions at every
physics step of the model.

A **stall** (``OfflineConfig.stall``, :class:`StallFault`) stops the computers of a group of
vehicles, as a stopped or starved agent process stops all the agents it carries: from ``t_s``
for ``duration_s`` their ticks do not step and publish nothing (their neighbours see them go
late, then stale), and their vehicles get no setpoint (the ArduCopter model runs the last
GUIDED target on until GUID_TIMEOUT; the double integrator flies the last plan on, braking
after its end). The group's ticks know each other as co-frozen (one process), as live. Ticks
of a group run in lock-step, so offline this is the live case with every clock exact.

The run ends when every vehicle has been arrived (:class:`core.config.ArrivalConfig`: within
``tol_m`` and slower than ``speed_mps``) for ``hold_s``, as the live run does; ``arrival_time_s``
is the first instant all had arrived.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Protocol, Sequence

import numpy as np

from core.config import ARRIVAL, ArrivalConfig
from core.dmpc import DmpcConfig, MpcStep
from core.errors import ConfigError
from core.scenarios import Scenario
from core.separation import SeparationVerdict, pairwise_distances, verdict_from_minima
from core.tick import (STATIC_ID_BASE, ControlTick, HeardPrediction, Plan, TickConfig, near_pairs, neighbour_views,
                       prefilter_radius_m)

#: Progress callback: (sim time [s], time limit [s], vehicles within tolerance of their goal).
ProgressFn = Callable[[float, float, int], None]
#: Per-step callback: (sim time [s], positions (N, 3) [m], velocities (N, 3) [m/s] at that time,
#: this step's results, one per vehicle).
StepFn = Callable[[float, np.ndarray, np.ndarray, Sequence[MpcStep]], None]


@dataclass(frozen=True)
class ModelFlight:
    """What a :class:`VehicleModel` flew over one tick: true positions ``pos_enu_m`` (M, N, 3)
    [m, ENU] at ``times_s`` (M,) [s], and the measured state at the tick's end (N, 3) [m, m/s]."""

    times_s: np.ndarray
    pos_enu_m: np.ndarray
    end_pos_enu_m: np.ndarray
    end_vel_enu_mps: np.ndarray


class VehicleModel(Protocol):
    """How the vehicles fly their plans between two ticks (default: the exact double integrator
    of the planner itself, eq. (24))."""

    name: str

    def reset(self, start_enu_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Hover every vehicle at ``start_enu_m`` (N, 3) [m]; return measured positions [m] and
        velocities [m/s] (N, 3)."""
        ...

    def fly(self, t_s: float, h_s: float, plans: Sequence[Plan], frozen: Sequence[bool] | None = None) -> ModelFlight:
        """Fly [t_s, t_s + h_s) [s] following one plan per vehicle; a ``frozen`` vehicle gets no
        setpoint (its computer is stopped)."""
        ...


@dataclass(frozen=True)
class StallFault:
    """The computers of ``vehicle_ids`` (one agent process) stop at ``t_s`` [s] for
    ``duration_s`` [s] (module docstring)."""

    vehicle_ids: tuple[int, ...]  #: sorted, distinct
    t_s: float
    duration_s: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "vehicle_ids", tuple(sorted({int(i) for i in self.vehicle_ids})))
        if not self.vehicle_ids or min(self.vehicle_ids) < 0:
            raise ConfigError("a stall needs one or more vehicle ids >= 0")
        if not (math.isfinite(self.t_s) and self.t_s > 0):
            raise ConfigError(f"a stall starts after t = 0 s, got {self.t_s}")
        if not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ConfigError(f"a stall lasts > 0 s, got {self.duration_s}")

    def active(self, t_s: float) -> bool:
        """Whether the group's computers are stopped at ``t_s`` [s]."""
        return self.t_s - 1e-9 <= t_s < self.t_s + self.duration_s - 1e-9


@dataclass(frozen=True)
class OfflineConfig:
    """Settings of the offline simulation."""

    arrival: ArrivalConfig = ARRIVAL  #: when a vehicle has arrived (shared with the live run)
    hold_s: float | None = None  #: end after all held arrival this long [s]; None: arrival.hold_s
    max_time_s: float | None = None  #: time limit [s]; None: estimated from the distances (:func:`run_time_limit_s`)
    check_dt_s: float = 0.01  #: sampling of the continuous separation check [s]
    #: hand each tick only the neighbours it could constrain (core.tick.near_pairs; no plan changes)
    filter_neighbours: bool = True
    stall: StallFault | None = None  #: a group of computers stopped for a while (module docstring)

    def __post_init__(self) -> None:
        if self.hold_s is not None and not (self.hold_s >= 0 and math.isfinite(self.hold_s)):
            raise ConfigError(f"hold_s must be >= 0 s, got {self.hold_s}")
        if self.max_time_s is not None and not (self.max_time_s > 0 and math.isfinite(self.max_time_s)):
            raise ConfigError(f"max_time_s must be a positive number of seconds, got {self.max_time_s}")
        if not (0 < self.check_dt_s <= 0.01):
            raise ConfigError(f"check_dt_s must be in (0, 0.01] s, got {self.check_dt_s}")

    @property
    def hold_time_s(self) -> float:
        return self.arrival.hold_s if self.hold_s is None else self.hold_s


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
    separation: SeparationVerdict  #: the verdict in both metrics, on the continuous trajectory
    start_min_scaled_separation_m: float
    goal_min_scaled_separation_m: float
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
    resets: int = 0  #: ticks that planned from the measurement instead of the plan
    vehicle_model: str = "double-integrator"  #: how the vehicles flew the plans (VehicleModel)
    #: largest distance between a vehicle's measured position and its plan at a tick [m]
    #: (0 for the double integrator, which flies its plan exactly)
    max_tracking_error_m: float = 0.0
    jerk_releases: int = 0  #: steps planned without the jerk rows (core.dmpc, jerk release)

    @property
    def min_separation_m(self) -> float:
        """Smallest Euclidean distance between two vehicles [m]."""
        return self.separation.min_euclidean_m

    @property
    def min_scaled_separation_m(self) -> float:
        """Smallest distance in the planner's ellipsoid metric [m, scaled]."""
        return self.separation.min_scaled_m

    @property
    def min_z_enu_m(self) -> float:
        """The lowest height [m, fleet ENU z; the ground is z = 0] of any vehicle at any sample."""
        return float(self.pos_enu_m[..., 2].min()) if self.pos_enu_m.size else math.inf

    @property
    def min_pair(self) -> tuple[int, int]:
        """The pair of the ellipsoid minimum."""
        return self.separation.pair_scaled or (0, 1)

    @property
    def min_pair_time_s(self) -> float:
        """When the ellipsoid minimum happened [s]."""
        return self.separation.t_scaled_s or 0.0

    @property
    def collision_free(self) -> bool:
        """Both metrics ≥ r_min throughout (core.separation)."""
        return self.separation.collision_free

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
            "separation": self.separation.to_dict(),
            "min_separation_m": round(self.min_separation_m, 4),
            "min_scaled_separation_m": round(self.min_scaled_separation_m, 4),
            "r_min_m": self.r_min_m,
            "scale_z_c": self.scale_z_c,
            "min_pair": list(self.min_pair),
            "min_pair_time_s": round(self.min_pair_time_s, 3),
            "start_min_scaled_separation_m": round(self.start_min_scaled_separation_m, 4),
            "goal_min_scaled_separation_m": round(self.goal_min_scaled_separation_m, 4),
            "min_z_enu_m": round(self.min_z_enu_m, 3),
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
            "resets": self.resets,
            "vehicle_model": self.vehicle_model,
            "max_tracking_error_m": round(self.max_tracking_error_m, 4),
            "jerk_releases": self.jerk_releases,
        }


def _dense_check(
    pos: np.ndarray, vel: np.ndarray, acc: np.ndarray, tau: np.ndarray, scale: np.ndarray, check_r: float
) -> tuple[np.ndarray, np.ndarray, tuple[int, int], int]:
    """Smallest scaled and Euclidean pair distances at ``t + tau`` on the exact quadratic
    trajectories of one step. Pairs farther than ``check_r`` (scaled) at the step start are
    skipped: they cannot come close within the step, so the minima are exact whenever they are
    below ``check_r``, and otherwise the smallest start-of-step distance (a lower-accuracy curve
    only far from any conflict). Returns (scaled (T,), Euclidean (T,), closest pair, sample)."""
    d0 = pairwise_distances(pos, scale)
    ii, jj = np.nonzero(np.triu(d0 < check_r, 1))
    if ii.size == 0:
        flat = int(np.argmin(d0))
        n = pos.shape[0]
        m0 = float(d0.min())
        me0 = float(np.min(pairwise_distances(pos)))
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


def _sample_check(pos_t: np.ndarray, scale: np.ndarray) -> tuple[np.ndarray, np.ndarray, tuple[int, int], int,
                                                                  tuple[int, int], int]:
    """Smallest scaled and Euclidean pair distances at each of M samples of true positions
    ``pos_t`` (M, N, 3) [m]: (scaled (M,), Euclidean (M,), scaled-closest pair, its sample,
    Euclidean-closest pair, its sample)."""
    m, n = pos_t.shape[0], pos_t.shape[1]
    ii, jj = np.triu_indices(n, 1)
    rel = pos_t[:, ii] - pos_t[:, jj]  # (M, P, 3)
    de = np.sqrt(np.sum(rel * rel, axis=2))
    rs = rel / scale
    ds = np.sqrt(np.sum(rs * rs, axis=2))
    ks, ke = np.unravel_index(int(np.argmin(ds)), ds.shape), np.unravel_index(int(np.argmin(de)), de.shape)
    return (ds.min(axis=1), de.min(axis=1), (int(ii[ks[1]]), int(jj[ks[1]])), int(ks[0]),
            (int(ii[ke[1]]), int(jj[ke[1]])), int(ke[0]))


def estimate_time_limit_s(scenario: Scenario, cfg: DmpcConfig) -> float:
    """A generous time limit for a transition [s]: straight-line time at the speed limits ×1.5
    plus 30 s."""
    d = scenario.goal_enu_m - scenario.start_enu_m
    t_xy = np.linalg.norm(d[:, :2], axis=1) / (cfg.vel_max_xy_mps * math.cos(math.pi / cfg.vel_polygon_sides))
    t_z = np.where(d[:, 2] > 0, d[:, 2] / cfg.vel_max_up_mps, -d[:, 2] / cfg.vel_max_down_mps)
    return float(1.5 * np.max(np.maximum(t_xy, t_z)) + 30.0)


def run_time_limit_s(scenario: Scenario, cfg: DmpcConfig, sim: OfflineConfig) -> float:
    """The run's time limit [s]: ``sim.max_time_s``, else :func:`estimate_time_limit_s` plus,
    with a stall, twice the time until it ends (it holds its vehicles back until then, and the
    fleet re-forms around them: 40 vehicles circle -> grid arrive in 27.6 s, but in 46.8 s with
    0-19 stopped at 3 s for 2 s, past the 42 s estimate, and the run read "not all arrived")."""
    if sim.max_time_s is not None:
        return sim.max_time_s
    extra = 0.0 if sim.stall is None else 2.0 * (sim.stall.t_s + sim.stall.duration_s)
    return estimate_time_limit_s(scenario, cfg) + extra


def simulate(
    scenario: Scenario,
    config: DmpcConfig | None = None,
    sim: OfflineConfig | None = None,
    *,
    progress: ProgressFn | None = None,
    on_step: StepFn | None = None,
    tick_config: TickConfig | None = None,
    model: VehicleModel | None = None,
) -> OfflineResult:
    """Fly ``scenario`` with one control tick per vehicle; see the module docstring.

    ``tick_config`` (default: ``config`` and the shared arrival rule) is the live agent's;
    ``model`` (default: the exact double integrator) how the vehicles fly the plans."""
    cfg = config or DmpcConfig()
    sim = sim or OfflineConfig()
    tcfg = tick_config or TickConfig(dmpc=cfg, arrival=sim.arrival)
    if tcfg.dmpc != cfg:
        raise ConfigError("simulate: tick_config.dmpc differs from config")
    t_wall = time.perf_counter()
    t_cpu = time.process_time()
    n = scenario.n
    h = cfg.h_s
    kn = cfg.horizon_k
    scale = cfg.scale_m
    goal = scenario.goal_enu_m
    t_limit = run_time_limit_s(scenario, cfg, sim)
    max_steps = int(math.ceil(t_limit / h))
    ticks = [ControlTick(i, tcfg) for i in range(n)]
    pos = scenario.start_enu_m.copy()
    vel = np.zeros((n, 3))
    if model is not None:
        pos, vel = model.reset(scenario.start_enu_m.copy())
    max_track = 0.0
    releases = 0
    # before the first step every vehicle is known to hover at its start
    heard = [HeardPrediction(j, 0.0, h, np.repeat(pos[j][None], kn + 1, axis=0), np.zeros((kn + 1, 3)), 0.0)
             for j in range(n)]
    filt_r = prefilter_radius_m(cfg)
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
    best_s = (math.inf, (0, 1), 0.0)  # (scaled, pair, t)
    best_e = (math.inf, (0, 1), 0.0)  # (euclidean, pair, t)
    solve_ms: list[float] = []
    iters: list[int] = []
    infeasible = 0
    slack_steps = 0
    status_counts: dict[str, int] = {}
    arrival_time: float | None = None
    held_since: float | None = None
    step = 0
    t = 0.0
    stall = sim.stall
    group = frozenset() if stall is None else frozenset(i for i in stall.vehicle_ids if i < n)
    if stall is not None and not group:
        raise ConfigError(f"the stalled vehicles {sorted(stall.vehicle_ids)} are not in this {n}-vehicle fleet")
    outs: list = []
    for step in range(max_steps):
        t = step * h
        stopped = group if stall is not None and stall.active(t) else frozenset()
        # every vehicle hears every other's last prediction at once (synchronous DMPC)
        views = neighbour_views(heard, t, horizon_k=kn, h_s=h, stale_after_s=cfg.stale_after_s,
                                autopilot=cfg.autopilot)
        # one process's ticks know each other as co-frozen (views by position: ids are 0..n-1)
        views_g = (neighbour_views(heard, t, horizon_k=kn, h_s=h, stale_after_s=cfg.stale_after_s,
                                   co_frozen_ids=group, autopilot=cfg.autopilot) if group else views)
        near = None
        if n > 1 and sim.filter_neighbours:
            near = near_pairs(np.stack([hp.pos_enu_m for hp in heard]), scale, filt_r)
            # the test needs predictions on one time grid: one published before a stall is not,
            # so it is near to all (and a stale one is several views: matched by its vehicle)
            old = np.array([abs(hp.t0_s - (t - h)) > 1e-9 for hp in heard]) if step else np.zeros(n, bool)
            near[old, :] = True
            near[:, old] = True
            np.fill_diagonal(near, False)
        base_v = [v.vehicle_id % STATIC_ID_BASE for v in views]
        base_g = base_v if views_g is views else [v.vehicle_id % STATIC_ID_BASE for v in views_g]

        def tick_views(i: int) -> list:
            vs, base = (views_g, base_g) if i in group else (views, base_v)
            # speed-up only (core.tick.near_pairs): hand each tick the neighbours it could constrain;
            # never its own views (live, nobody hears itself: a stalled vehicle's own stale
            # obstacles would be in its way)
            if near is None:
                return [v for v, b in zip(vs, base) if b != i]
            return [v for v, b in zip(vs, base) if b < n and near[i, b]]

        # a stopped computer's tick does not step: its last plan (and output) stand
        outs = [outs[i] if i in stopped else tick.step(t, pos[i], vel[i], goal[i], tick_views(i))
                for i, tick in enumerate(ticks)]
        results: list[MpcStep] = [o.step for i, o in enumerate(outs) if i not in stopped]
        for r in results:
            solve_ms.append(r.total_ms)
            iters.append(r.iterations)
            status_counts[r.status] = status_counts.get(r.status, 0) + 1
            if not r.solved:
                infeasible += 1
            if r.slack and min(r.slack) < -1e-3:
                slack_steps += 1
            releases += int(r.jerk_released)
        if on_step is not None:
            on_step(t, pos, vel, [o.step for o in outs])
        # a stopped computer's vehicle flies its last plan on (the double integrator; its input
        # over [t, t + h), read at the midpoint: at t itself rounding may give the step before)
        acc = np.stack([o.plan.sample_pva(t + 0.5 * h)[2] if i in stopped else o.plan.accel_enu_mps2[0]
                        for i, o in enumerate(outs)])
        max_track = max(max_track, max((o.tracking_error_m for i, o in enumerate(outs) if i not in stopped), default=0.0))
        if model is not None:
            # the model flies [t, t + h); separation on its true positions at every physics step
            flight = model.fly(t, h, [o.plan for o in outs], [i in stopped for i in range(n)] if stopped else None)
            if n > 1:
                ms, me, pair_s, k, pair_e, ke = _sample_check(flight.pos_enu_m, scale)
                dense_t.append(flight.times_s)
                dense_s.append(ms)
                dense_e.append(me)
                if ms[k] < best_s[0]:
                    best_s = (float(ms[k]), pair_s, float(flight.times_s[k]))
                if me[ke] < best_e[0]:
                    best_e = (float(me[ke]), pair_e, float(flight.times_s[ke]))
            pos, vel = flight.end_pos_enu_m.copy(), flight.end_vel_enu_mps.copy()
        # continuous separation check on [t, t + h): exact quadratic positions
        elif n > 1:
            ms, me, pair, k = _dense_check(pos, vel, acc, tau, scale, check_r)
            dense_t.append(t + tau)
            dense_s.append(ms)
            dense_e.append(me)
            if ms[k] < best_s[0]:
                best_s = (float(ms[k]), pair, float(t + tau[k]))
            ke = int(np.argmin(me))
            if me[ke] < best_e[0]:
                best_e = (float(me[ke]), _closest_pair(pos, vel, acc, float(tau[ke])), float(t + tau[ke]))
        if model is None:
            pos = pos + h * vel + 0.5 * h * h * acc
            vel = vel + h * acc
            for i in stopped:  # exactly on its last plan (its brake to rest ends inside a step)
                pos[i], vel[i] = outs[i].plan.sample(t + h)
        heard = [heard[i] if i in stopped else
                 HeardPrediction(o.vehicle_id, o.t_s, o.h_s, o.published_pos_enu_m, o.published_vel_enu_mps, t + h, o.tube_m,
                                 setpoint_pos_enu_m=o.setpoint_pos_enu_m, setpoint_vel_enu_mps=o.setpoint_vel_enu_mps)
                 for i, o in enumerate(outs)]
        times.append(t + h)
        pos_hist.append(pos.copy())
        vel_hist.append(vel.copy())
        acc_hist.append(acc)
        err = np.linalg.norm(pos - goal, axis=1)
        arrived = (err <= sim.arrival.tol_m) & (np.linalg.norm(vel, axis=1) <= sim.arrival.speed_mps)
        if progress is not None:
            progress(t + h, t_limit, int(arrived.sum()))
        if arrived.all():
            if arrival_time is None:
                arrival_time = t + h
            if held_since is None:
                held_since = t + h
            if t + h - held_since >= sim.hold_time_s - 1e-9:
                break
        else:
            held_since = None
    # final sample
    if n > 1:
        dfin = pairwise_distances(pos, scale)
        efin = pairwise_distances(pos)
        dense_t.append(np.array([times[-1]]))
        dense_s.append(np.array([float(dfin.min())]))
        dense_e.append(np.array([float(efin.min())]))
        if float(dfin.min()) < best_s[0]:
            flat = int(np.argmin(dfin))
            best_s = (float(dfin.min()), (flat // n, flat % n), times[-1])
        if float(efin.min()) < best_e[0]:
            flat = int(np.argmin(efin))
            best_e = (float(efin.min()), (flat // n, flat % n), times[-1])
    err = np.linalg.norm(pos - goal, axis=1)
    start_sep = float(pairwise_distances(scenario.start_enu_m, scale).min()) if n > 1 else math.inf
    goal_sep = float(pairwise_distances(goal, scale).min()) if n > 1 else math.inf
    verdict = verdict_from_minima(cfg.safety, best_e[0], best_s[0], pair_euclidean=best_e[1], pair_scaled=best_s[1],
                                  t_euclidean_s=best_e[2], t_scaled_s=best_s[2],
                                  samples=sum(len(d) for d in dense_t), vehicles=n)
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
        separation=verdict,
        start_min_scaled_separation_m=start_sep,
        goal_min_scaled_separation_m=goal_sep,
        all_arrived=bool(np.all(err <= sim.arrival.tol_m)),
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
        resets=sum(t_.resets for t_ in ticks),
        vehicle_model="double-integrator" if model is None else model.name,
        max_tracking_error_m=max_track,
        jerk_releases=releases,
    )


def _closest_pair(pos: np.ndarray, vel: np.ndarray, acc: np.ndarray, tau_s: float) -> tuple[int, int]:
    """The Euclidean-closest pair at ``t + tau_s`` on the exact quadratic trajectories."""
    p = pos + tau_s * vel + 0.5 * tau_s * tau_s * acc
    d = pairwise_distances(p)
    flat = int(np.argmin(d))
    n = pos.shape[0]
    return (flat // n, flat % n)
