"""The control tick: one vehicle's step of the distributed MPC, the same object offline and live.

:class:`ControlTick` is pure (no I/O, no clock, no sockets): the measured state, the neighbours'
predictions and the goal go in; the plan to follow, the prediction to publish and diagnostics
come out (:class:`TickOutput`). The offline simulator (:mod:`core.offline`) and the live agent
(:mod:`gcs.live.agent`) both drive it; the live layer adds only the I/O around it (MAVSDK
telemetry and setpoints, the UDP exchange, the mission clock).

One tick at time ``t_s`` [s]:

1. **initial state** ``x0``: the current plan's state at ``t_s`` while the vehicle tracks it
   (within ``replan_reset_m`` / ``replan_reset_mps``, times the fleet's speed scale down to a
   floor), else the measurement (a *reset*, counted).
   Re-planning from the measurement every step would command the vehicle's own current state
   (position error ~0, velocity feed-forward = its current velocity): the autopilot's lag would
   never be corrected and a vehicle could coast past its goal. Offline the model is exact, so the
   plan and the measurement agree and the plan is always used.
2. **neighbours**: the latest prediction heard from each neighbour goes through the
   stale-neighbour rule (:func:`neighbour_views`), then to :meth:`core.dmpc.DmpcPlanner.step`,
   which resamples them onto this vehicle's grid and constrains only those within its detection
   radius (eq. (36)): that test is the neighbour filter, offline and live alike.
3. **plan** with :class:`core.dmpc.DmpcPlanner` from ``x0``.
4. **publish** ``K + 1`` samples starting at ``t_s``: sample 0 is the *measured* state (where the
   vehicle is; a neighbour that loses this vehicle keeps an obstacle there), samples 1..K the plan.
5. **arrival**: within ``arrival.tol_m`` of the goal and slower than ``arrival.speed_mps``.

Degradation rule (tubes, silence, lateness)
  Every published prediction carries a **tube** radius e [m, scaled metric]: the largest
  distance between where the vehicle was measured and where its plan put it, over the last
  ``degrade.tube_window_s``. A planner keeps neighbour j at ``r_plan + max(0, e_i + e_j −
  tube_budget_m)`` (the budget is the part of the live margin that already covers nominal
  tracking error), so the separation it plans for covers what both vehicles have shown they
  deviate by. A neighbour heard **on time** is also kept off its *contingency*: where it would
  go if its computer froze now, on from where it was measured at its velocity (ArduCopter runs
  a GUIDED target on until GUID_TIMEOUT), over the next ``DmpcConfig.contingency_s`` (1 s) at
  r_min + tubes + ``contingency_margin_m`` (``NeighbourPrediction.contingency``): a plan that
  relies on a neighbour turning or braking away stays safe if it does not, until its silence
  shows. A neighbour heard from **later than expected** (past its step and 0.1 s) may
  already fly something else than what it last said: it is kept ½·a·q² farther off, q the time
  since it was heard, beyond the budget, until it goes stale (:func:`quiet_tube_m`), and along
  its frozen run (:func:`frozen_prediction`, at every step) from then on. A neighbour
  that falls **silent** (stale) is avoided along its last prediction (it
  may still fly its plan: its link died, not its agent) and along the segment it settles along
  while it flies its last setpoint (its agent froze; :func:`silent_obstacle`).
  An agent that **cannot re-plan in time** keeps streaming its last plan, the one it published;
  after that plan's last knot the plan brakes to rest (:meth:`Plan.sample`), so a vehicle whose
  agent stops re-planning stops. Its neighbours, who stop hearing from it, avoid it as
  above. A vehicle whose agent comes back re-plans from its measurement (the tracking error is
  then beyond ``replan_reset_m``) and publishes again; silent past ``link_lost_wall_s`` it is
  lost and pinned as an obstacle. Why this is safe: docs/architecture.md, "Degrading safely".

Stale-neighbour rule (:func:`neighbour_views`)
  A neighbour is *fresh* while its newest prediction arrived less than ``stale_after_s`` ago; it
  is passed unchanged (the planner shifts it onto its grid, extending at constant velocity). A
  *stale* neighbour is four obstacles: one along its last prediction, holding the last sample
  (never extrapolated further), one where its last setpoint takes it when MAVSDK keeps re-sending
  it (:func:`silent_prediction`, id ``STATIC_ID_BASE + vehicle_id``), one still where it was
  last measured (id ``2·STATIC_ID_BASE + vehicle_id``: it may have stopped dead), and one where its
  last target runs on (from its plan, at the plan's velocity) until GUID_TIMEOUT when its whole
  computer froze
  (:func:`frozen_prediction`, id ``3·STATIC_ID_BASE + vehicle_id``). A vehicle the orchestrator
  pinned (lost) is the pinned points only, ids ``STATIC_ID_BASE·(k + 1) + vehicle_id``. A stale
  neighbour is never forgotten during a run. Its three moving obstacles are constrained at
  every horizon step they conflict at (``NeighbourPrediction.every_step``), not at one: they
  follow no plan the others re-plan against, and a fast one slipped between the one row's step
  and the next (one plan passing 0.6 m inside it; a row at each step keeps r_plan).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from collections import deque

from core.autopilot import AutopilotModel, stop_offsets_enu_m, stop_tables
from core.config import ARRIVAL, DEGRADE, LIMITS, LIVE, TIMING, ArrivalConfig, DegradeConfig
from core.dmpc import DmpcConfig, DmpcPlanner, MpcStep, NeighbourPrediction, norm3, scaled_norm, stack_rows
from core.dmpc_model import Z_ACC, Z_DES_POS, Z_DES_VEL, Z_POS, Z_VEL, closed_loop_run
from core.errors import ConfigError

#: Synthetic neighbour ids of static obstacles: ``STATIC_ID_BASE·(k + 1) + vehicle_id`` for the
#: k-th point of vehicle ``vehicle_id``'s obstacle (k = 0: its last known position).
STATIC_ID_BASE = 10000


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
    #: after its last knot the plan brakes to rest along its velocity at this rate [m/s²] ...
    brake_mps2: float = LIMITS.accel_max_mps2
    #: ... or slower, so that its vertical part is at most this [m/s²] (None: no such bound;
    #: DmpcConfig.accel_max_z_mps2, ArduCopter's WPNAV_ACCEL_Z live)
    brake_z_mps2: float | None = None

    @classmethod
    def from_step(cls, step: MpcStep, pos0_enu_m: np.ndarray, vel0_enu_mps: np.ndarray,
                  brake_mps2: float = LIMITS.accel_max_mps2, brake_z_mps2: float | None = None) -> "Plan":
        """The plan of a planner step that started from ``(pos0, vel0)`` at ``step.t_s``, braking
        at ``brake_mps2`` [m/s²] after its last knot, vertically at most ``brake_z_mps2``."""
        pos0 = np.asarray(pos0_enu_m, float)
        vel0 = np.asarray(vel0_enu_mps, float)
        if getattr(step, "plan_pos_enu_m", None) is not None:  # planned with an autopilot model: pred_* is the vehicle
            kp = stack_rows(pos0, step.plan_pos_enu_m)
            kv = stack_rows(vel0, step.plan_vel_enu_mps)
        else:
            kp = stack_rows(pos0, step.pred_pos_enu_m)
            kv = stack_rows(vel0, step.pred_vel_enu_mps)
        return cls(step.t_s, step.h_s, pos0, vel0, np.asarray(step.accel_enu_mps2, float), kp, kv, brake_mps2, brake_z_mps2)

    @classmethod
    def hold(cls, t_s: float, pos_enu_m: np.ndarray, h_s: float = TIMING.h_s) -> "Plan":
        """Hold still at ``pos_enu_m``."""
        p = np.asarray(pos_enu_m, float).reshape(3)
        z = np.zeros(3)
        return cls(t_s, h_s, p, z, np.zeros((1, 3)), np.vstack([p, p]), np.vstack([z, z]))

    @property
    def end_s(self) -> float:
        """Time of the last knot [s]."""
        return self.t_s + self.h_s * len(self.accel_enu_mps2)

    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Position [m] and velocity [m/s] (ENU) at mission time ``t_s``; before the plan: its
        start; after its last knot: braking to rest along the last velocity at ``brake_mps2``
        (a vehicle whose agent stopped re-planning stops, and stops where it can)."""
        p, v, _ = self.sample_pva(t_s)
        return p, v

    def sample_pva(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`sample` with the acceleration [m/s², ENU] the plan applies at ``t_s`` (the
        feed-forward that lets ArduCopter's position controller follow the plan without lag)."""
        k_n = len(self.accel_enu_mps2)
        tau = t_s - self.t_s
        if tau <= 0:
            return self.knots_pos_enu_m[0].copy(), self.knots_vel_enu_mps[0].copy(), np.array(self.accel_enu_mps2[0], float)
        k = int(tau // self.h_s)
        if k >= k_n:
            p, v = self.brake_from_end(t_s - self.end_s)
            speed = float(np.linalg.norm(v))
            return p, v, (-v / speed * self.brake_rate_mps2() if speed > 1e-9 else np.zeros(3))
        dt = tau - k * self.h_s
        p, v, a = self.knots_pos_enu_m[k], self.knots_vel_enu_mps[k], self.accel_enu_mps2[k]
        return p + v * dt + 0.5 * a * dt * dt, v + a * dt, np.array(a, float)

    def brake_rate_mps2(self) -> float:
        """The rate [m/s²] the plan brakes at after its last knot, along its last velocity:
        ``brake_mps2``, or less where its vertical part would exceed ``brake_z_mps2`` (a copter
        descending at 1.5 m/s brakes at WPNAV_ACCEL_Z, 1 m/s², not at 2.5)."""
        b = self.brake_mps2
        v = self.knots_vel_enu_mps[-1]
        speed = float(np.linalg.norm(v))
        if self.brake_z_mps2 is not None and speed > 1e-9 and abs(float(v[2])) > 1e-9:
            b = min(b, self.brake_z_mps2 * speed / abs(float(v[2])))
        return b

    def brake_from_end(self, tau_s: float) -> tuple[np.ndarray, np.ndarray]:
        """State ``tau_s`` [s] after the last knot, braking at :meth:`brake_rate_mps2` (b) along
        the last velocity; at rest after ``|v| / b``, ``|v|² / (2·b)`` [m] further on."""
        p, v = self.knots_pos_enu_m[-1], self.knots_vel_enu_mps[-1]
        speed = float(np.linalg.norm(v))
        b = self.brake_rate_mps2()
        if speed < 1e-9 or b <= 0:
            return p.copy(), np.zeros(3)
        u = v / speed
        t_stop = speed / b
        tau = min(max(tau_s, 0.0), t_stop)
        return p + u * (speed * tau - 0.5 * b * tau * tau), u * (speed - b * tau)


@dataclass(frozen=True)
class HeardPrediction:
    """The newest prediction heard from one neighbour: ``pos_enu_m[k]`` / ``vel_enu_mps[k]`` [m;
    m/s; ENU] at ``t0_s + k·h_s`` [s], received at ``recv_s`` [s] (same clock)."""

    vehicle_id: int
    t0_s: float
    h_s: float
    pos_enu_m: np.ndarray
    vel_enu_mps: np.ndarray
    recv_s: float
    tube_m: float = 0.0  #: the sender's tracking-error tube [m, scaled metric]
    #: the sender said it may stay quiet this much longer [s] (a far receiver, core.reach)
    quiet_s: float = 0.0
    #: the setpoint its autopilot tracked at ``t0_s`` (position [m], velocity [m/s], (3,) each,
    #: ENU), when the sender says (it plans with an autopilot model: its samples are the
    #: vehicle's predicted flight, which lags the setpoint); None: sample 1 stands for it
    setpoint_pos_enu_m: np.ndarray | None = None
    setpoint_vel_enu_mps: np.ndarray | None = None

    @property
    def setpoint(self) -> tuple[np.ndarray, np.ndarray] | None:
        """``(position, velocity)`` of the setpoint at ``t0_s``, or None."""
        if self.setpoint_pos_enu_m is None or self.setpoint_vel_enu_mps is None:
            return None
        return np.asarray(self.setpoint_pos_enu_m, float), np.asarray(self.setpoint_vel_enu_mps, float)


@dataclass(frozen=True)
class NeighbourView:
    """What the planner gets for one neighbour after the stale rule: the prediction, whether it is
    stale, and the age of what it was made from [s]."""

    pred: NeighbourPrediction
    stale: bool
    age_s: float

    @property
    def vehicle_id(self) -> int:
        return self.pred.vehicle_id

    @property
    def t0_s(self) -> float:
        return self.pred.t0_s

    @property
    def pos_enu_m(self) -> np.ndarray:
        return self.pred.pos_enu_m

    @property
    def vel_enu_mps(self) -> np.ndarray | None:
        return self.pred.vel_enu_mps


def _sample_held(pred: HeardPrediction, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions/velocities of ``pred`` at times ``t_s``: linear between samples, the first sample
    before ``t0``, the **last sample held** (velocity zero) after the end."""
    k = pred.pos_enu_m.shape[0]
    t_knots = pred.t0_s + pred.h_s * np.arange(k)
    pos = np.column_stack([np.interp(t_s, t_knots, pred.pos_enu_m[:, j]) for j in range(3)])
    vel = np.column_stack([np.interp(t_s, t_knots, pred.vel_enu_mps[:, j]) for j in range(3)])
    vel[t_s >= t_knots[-1]] = 0.0
    return pos, vel


def quiet_tube_m(heard: HeardPrediction, t_s: float, stale_after_s: float, degrade: DegradeConfig = DEGRADE) -> float:
    """How far [m, scaled metric] neighbour ``heard`` may have strayed from its last prediction
    by ``t_s`` [s] because it was not heard from when expected (:class:`DegradeConfig`, quiet):
    nothing until its next expected prediction is late (its step, its announced quiet time, the
    grace), then ½·a·q², q the time since it was heard beyond its announced quiet time (it may
    have stopped flying that prediction any time since it sent it: counted only from the
    lateness, q gave a neighbour that froze as it sent at most 0.075 m before it went stale),
    up to when it went stale (then the silent obstacles of the stale rule cover what it may do,
    and its last prediction keeps the tube it had)."""
    heard_s = min(t_s - heard.recv_s, stale_after_s + heard.quiet_s)
    if heard_s - heard.h_s - heard.quiet_s - degrade.quiet_grace_s <= 0.0:
        return 0.0
    q = heard_s - heard.quiet_s
    return 0.5 * degrade.quiet_accel_mps2 * q * q


def is_stale(heard: HeardPrediction, t_s: float, stale_after_s: float) -> bool:
    """The stale rule's test: nothing heard from this neighbour for more than ``stale_after_s``
    (plus the quiet time it announced, :mod:`core.reach`)."""
    return t_s - heard.recv_s > stale_after_s + heard.quiet_s


def live_collision_margin_m(goal_enu_m: np.ndarray, base: DmpcConfig) -> float:
    """The live planning margin [m]: ``core.config.LIVE``'s, but never so wide that two goal
    slots sit inside each other's planning radius (they could not both arrive): at most the goal
    formation's tightest pair, in the DMPC's scaled metric, minus r_min and 0.1 m, and never
    below the offline default (which covers the chords between samples)."""
    from core.separation import pairwise_distances

    want = LIVE.collision_margin_m
    if len(goal_enu_m) < 2:
        return want
    d = pairwise_distances(np.asarray(goal_enu_m, float), base.scale_m, base.norm_n)
    return float(np.clip(d.min() - base.r_min_m - 0.1, base.collision_margin_m, want))


def live_dmpc_config(base: DmpcConfig, goal_sets_enu_m: Sequence[np.ndarray], ground_z_m: float = 0.0) -> DmpcConfig:
    """The planner a live fleet flies to the formations ``goal_sets_enu_m`` with: ``base`` with
    the live margin (:func:`live_collision_margin_m`, the tightest over the formations), of
    which the part beyond ``base``'s own margin (the chord's share) budgets nominal tracking
    error; tubes beyond it widen the separation (degradation rule). Its floor is
    ``LIVE.floor_m`` above the ground ``ground_z_m`` [m, fleet ENU z: the highest home of the
    fleet], never above 0.5 m below the lowest goal, never below ``base``'s. Without an
    autopilot model it plans vertically as ArduCopter flies (``LIVE.accel_max_z_mps2``,
    ``LIVE.floor_lead_s``), where ``base`` keeps the DmpcConfig defaults (the paper's planner)."""
    margin = min((live_collision_margin_m(g, base) for g in goal_sets_enu_m), default=LIVE.collision_margin_m)
    lowest = min((float(np.asarray(g, float)[:, 2].min()) for g in goal_sets_enu_m if len(g)), default=math.inf)
    lo = base.workspace_min_enu_m
    floor = max(lo[2], min(ground_z_m + LIVE.floor_m, lowest - 0.5))
    if base.autopilot is None:  # an autopilot model's plan already brakes as the autopilot does
        base = dataclasses.replace(
            base, floor_lead_s=base.floor_lead_s or LIVE.floor_lead_s,
            accel_max_z_mps2=LIVE.accel_max_z_mps2 if base.accel_max_z_mps2 is None else base.accel_max_z_mps2)
    return dataclasses.replace(base, collision_margin_m=margin, tube_budget_m=max(0.0, margin - base.collision_margin_m),
                               workspace_min_enu_m=(lo[0], lo[1], floor))


def prefilter_radius_m(cfg: DmpcConfig) -> float:
    """Radius [m, scaled metric] of :func:`near_pairs`: the planner's detection radius (r_plan +
    detect margin, eq. (36)) plus what two vehicles can close in one step, plus 0.5 m. The planner
    compares its own previous prediction with neighbours' predictions shifted by one step, so a
    pair farther apart than this on their published predictions cannot be constrained."""
    return cfg.r_plan_m + cfg.detect_margin_m + 2.0 * max(cfg.vel_max_xy_mps, cfg.vel_max_up_mps) * cfg.h_s + 0.5


def near_pairs(pos_enu_m: np.ndarray, scale: np.ndarray, radius_m: float) -> np.ndarray:
    """(N, N) bool: pairs whose predictions (N, S, 3) [m; ENU], sampled on one common time grid,
    come within ``radius_m`` (scaled by ``scale``) at a common sample. Bounding spheres first, the
    exact check on the surviving pairs only. A speed-up only: with ``radius_m`` ≥
    :func:`prefilter_radius_m`, dropping the other pairs changes no plan."""
    n = pos_enu_m.shape[0]
    sp = pos_enu_m / scale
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


def neighbour_views(
    heard: Sequence[HeardPrediction],
    t_s: float,
    *,
    horizon_k: int,
    h_s: float,
    stale_after_s: float,
    pinned_enu_m: Mapping[int, np.ndarray] | None = None,
    degrade: DegradeConfig = DEGRADE,
    pinned_tube_m: Mapping[int, float] | None = None,
    accel_ff: bool = False,
    co_frozen_ids: frozenset[int] = frozenset(),
    autopilot: AutopilotModel | None = None,
) -> list[NeighbourView]:
    """Apply the stale-neighbour rule (module docstring) at time ``t_s`` [s].

    ``pinned_enu_m`` maps vehicle ids to positions [m; ENU], (3,) or points (P, 3), that stay
    obstacles for the rest of the run (a lost vehicle's last telemetry, or the segment its last
    setpoint takes it along), with tubes ``pinned_tube_m`` [m] (default 0): a
    pinned vehicle is that obstacle only (the orchestrator's word replaces its last prediction).
    A stale neighbour's static obstacle is :func:`silent_obstacle`. ``accel_ff``: the fleet's
    setpoints carry acceleration feed-forward, so a silent neighbour's last target runs on with
    its plan's acceleration too (:func:`frozen_prediction`). A neighbour heard from later than
    expected carries :func:`quiet_tube_m` as ``quiet_m``, which the planner adds to its radius
    beyond the tube budget, so that all of it is planned for. ``co_frozen_ids``: the vehicles
    whose agents run in this process (an agent host; empty offline and for an agent alone in
    its process): one stall stops them together, so each heard on time is also kept apart
    along both straight runs (``NeighbourPrediction.co_frozen``, ``DmpcConfig.co_freeze_s``).
    ``autopilot``: the fleet's autopilot model, which flies a frozen neighbour's stopped target
    (:func:`frozen_prediction`; None: ArduCopter's defaults).
    """
    out: list[NeighbourView] = []
    tubes = pinned_tube_m or {}
    static = {int(k): (np.asarray(v, float).reshape(-1, 3), float(tubes.get(k, 0.0)))
              for k, v in (pinned_enu_m or {}).items()}
    grid = t_s + h_s * np.arange(horizon_k + 1)
    for nb in sorted(heard, key=lambda n: n.vehicle_id):
        age_s = t_s - nb.t0_s
        if nb.vehicle_id in static and is_stale(nb, t_s, stale_after_s):
            continue
        quiet = min(quiet_tube_m(nb, t_s, stale_after_s, degrade), degrade.tube_max_m)
        if not is_stale(nb, t_s, stale_after_s):
            out.append(NeighbourView(NeighbourPrediction(nb.vehicle_id, nb.t0_s, nb.pos_enu_m, nb.vel_enu_mps, nb.h_s,
                                                         nb.tube_m, quiet_m=quiet, contingency=quiet == 0.0,
                                                         co_frozen=quiet == 0.0 and nb.vehicle_id in co_frozen_ids,
                                                         setpoint=nb.setpoint),
                                     False, age_s))
            if quiet > 0.0:
                # late: its computer may have frozen when it last sent, its target running on
                # (frozen_prediction); kept clear of from now, not from stale
                out.append(_frozen_view(nb, grid, h_s, degrade, accel_ff, False, age_s, autopilot))
        else:
            # still flying its last plan (held, its tube grown by the quiet time), or flying its
            # last setpoint (silent_prediction); a pinned vehicle is the pin only (skipped above)
            pos, vel = _sample_held(nb, grid)
            out.append(NeighbourView(NeighbourPrediction(nb.vehicle_id, float(t_s), pos, vel, h_s, nb.tube_m,
                                                         quiet_m=quiet, every_step=True), True, age_s))
            gpos, gvel, gtube = silent_prediction(nb, grid, degrade, accel_ff)
            out.append(NeighbourView(NeighbourPrediction(STATIC_ID_BASE + nb.vehicle_id, float(t_s), gpos, gvel, h_s,
                                                         gtube, every_step=True), True, age_s))
            # ... or it stopped dead where it was last measured (a frozen or killed vehicle
            # stopped short of both: neighbours passed 1.1–1.5 m from it)
            p0 = np.tile(nb.pos_enu_m[0], (len(grid), 1))
            out.append(NeighbourView(NeighbourPrediction(2 * STATIC_ID_BASE + nb.vehicle_id, float(t_s), p0,
                                                         np.zeros_like(p0), h_s, nb.tube_m + degrade.silent_reach_min_m),
                                     True, age_s))
            # ... or its whole computer froze and its target runs on (from its plan) until
            # GUID_TIMEOUT (frozen_prediction)
            out.append(_frozen_view(nb, grid, h_s, degrade, accel_ff, True, age_s, autopilot))
    for vid, (pts, tube) in sorted(static.items()):
        for k, p in enumerate(pts):
            pos = np.tile(p, (horizon_k + 1, 1))
            out.append(NeighbourView(NeighbourPrediction(STATIC_ID_BASE * (k + 1) + vid, float(t_s), pos,
                                                         np.zeros_like(pos), h_s, tube), True, 0.0))
    return out


def _frozen_view(nb: HeardPrediction, grid: np.ndarray, h_s: float, degrade: DegradeConfig, accel_ff: bool,
                 stale: bool, age_s: float, autopilot: AutopilotModel | None = None) -> NeighbourView:
    """Neighbour ``nb``'s frozen run (:func:`frozen_prediction`) on the tick's ``grid`` [s] as an
    obstacle of its own (id ``3·STATIC_ID_BASE + vehicle_id``), constrained at every step."""
    fpos, fvel, ftube = frozen_prediction(nb, grid, degrade, accel_ff, autopilot)
    return NeighbourView(NeighbourPrediction(3 * STATIC_ID_BASE + nb.vehicle_id, float(grid[0]), fpos, fvel, h_s,
                                             ftube, every_step=True), stale, age_s)


def silent_prediction(heard: HeardPrediction, times_s: np.ndarray, degrade: DegradeConfig = DEGRADE,
                      accel_ff: bool = False) -> tuple[np.ndarray, np.ndarray, float]:
    """Where a neighbour silent since its prediction ``heard`` is at ``times_s`` [s] if it flies
    its last setpoint: from its measured sample 0 (p0, v0 at ``t0_s``) towards
    ``p0 + v0·silent_settle_s`` (+ ``a0·silent_accel_s2`` with ``accel_ff``; a0:
    :func:`heard_accel_enu_mps2`),
    approached with time constant ``silent_time_constant_s`` (a copter holding a
    position+velocity target, P = 1/time constant). Returns positions (T, 3)
    [m; ENU], velocities (T, 3) [m/s] and the tube [m]: its own, plus ``silent_reach_min_m``,
    plus a tenth of the segment (the model's error). A prediction that carries its setpoint
    (:attr:`HeardPrediction.setpoint`) settles from that setpoint, at its velocity: the vehicle
    lags it, and it is what is re-sent."""
    p0, v0 = heard.pos_enu_m[0], heard.vel_enu_mps[0]
    sp = heard.setpoint
    seg = _settle_offset_m(v0 if sp is None else sp[1], heard_accel_enu_mps2(heard) if accel_ff else np.zeros(3),
                           degrade)
    if sp is not None:
        seg = seg + (sp[0] - p0)
    tc = degrade.silent_time_constant_s
    tau = np.maximum(np.asarray(times_s, float) - heard.t0_s, 0.0)[:, None]
    decay = np.exp(-tau / tc)
    pos = p0 + seg * (1.0 - decay)
    vel = seg * decay / tc
    return pos, vel, heard.tube_m + degrade.silent_reach_min_m + 0.1 * float(np.linalg.norm(seg))


def frozen_prediction(heard: HeardPrediction, times_s: np.ndarray, degrade: DegradeConfig = DEGRADE,
                      accel_ff: bool = False, autopilot: AutopilotModel | None = None,
                      ) -> tuple[np.ndarray, np.ndarray, float]:
    """Where a neighbour silent since ``heard`` is at ``times_s`` [s] if its whole computer froze
    (no setpoint re-sent): its last target runs on from where its plan was then (sample 1 less
    one step of its velocity; the setpoint itself when the prediction carries it) at the plan's
    velocity there (and, with ``accel_ff``, its plan's acceleration a0,
    :func:`heard_accel_enu_mps2`), until it stops ``frozen_stop_s`` after ``t0_s`` (ArduCopter's
    GUIDED target moves with both until GUID_TIMEOUT, then its velocity is zeroed). From there
    the autopilot's shaper (``autopilot``, default :func:`core.autopilot.prior_model`) brakes
    past the stopped target and flies back to it (:func:`core.autopilot.stop_response`, per axis
    group along the target's velocity then); the vehicle, measured at p0, closes on its target
    with time constant ``silent_time_constant_s``. Positions (T, 3) [m; ENU], velocities (T, 3)
    [m/s], and the tube [m]: its own, ``silent_reach_min_m``, and the stop's spread
    (``frozen_stop_spread_s``) times the target's speed."""
    p0, v0 = heard.pos_enu_m[0], heard.vel_enu_mps[0]
    a0 = heard_accel_enu_mps2(heard) if accel_ff else np.zeros(3)
    target = heard.setpoint  # carried: the autopilot's target itself (the vehicle lags it)
    if target is None and heard.vel_enu_mps is not None and len(heard.pos_enu_m) >= 2 and heard.h_s > 0:
        # the target runs on from the setpoint its agent was streaming, its plan one step on
        # (sample 1), not from the measurement: a vehicle lagging a plan that braked and
        # climbed flew 4.6 m off its measured velocity's run in 2.4 s, and a neighbour that
        # avoided that run came to 0.99 m of it (ellipsoid)
        target = (heard.pos_enu_m[1] - heard.vel_enu_mps[1] * heard.h_s, heard.vel_enu_mps[1])
    pt, vt = (np.asarray(p0, float), np.asarray(v0, float)) if target is None else (
        np.asarray(target[0], float).reshape(3), np.asarray(target[1], float).reshape(3))
    if heard.setpoint is None and target is not None:
        # the setpoints sampled the plan setpoint_lead_s ahead: the target was that far on
        lead = degrade.frozen_lead_s
        pt, vt = pt + vt * lead + 0.5 * a0 * lead * lead, vt + a0 * lead
    tau = np.maximum(np.asarray(times_s, float) - heard.t0_s, 0.0)
    t_stop = degrade.frozen_stop_s
    run = np.minimum(tau, t_stop)[:, None]
    pos = pt + vt * run + 0.5 * a0 * run * run
    vel = np.where(tau[:, None] < t_stop, vt + a0 * run, 0.0)
    v_stop = vt + a0 * t_stop
    off, vel_off = stop_offsets_enu_m(autopilot, v_stop[None], tau - t_stop)
    pos = pos + off[0]
    vel = vel + vel_off[0]
    tc = degrade.silent_time_constant_s
    close = np.exp(-tau / tc)[:, None]
    pos = pos + (p0 - pt) * close
    vel = vel - (p0 - pt) * close / tc
    speed = max(float(np.linalg.norm(vt)), float(np.linalg.norm(v_stop)))
    return pos, vel, heard.tube_m + degrade.silent_reach_min_m + degrade.frozen_stop_spread_s * speed


def _settle_offset_m(v0: np.ndarray, a0: np.ndarray, degrade: DegradeConfig) -> np.ndarray:
    """How far past where it was measured a copter holding its last (re-sent) target with
    velocity ``v0`` [m/s] and acceleration feed-forward ``a0`` [m/s²] settles [m, ENU]."""
    return degrade.silent_settle_s * v0 + degrade.silent_accel_s2 * a0


def heard_accel_enu_mps2(heard: HeardPrediction) -> np.ndarray:
    """The acceleration [m/s², ENU] that neighbour ``heard``'s setpoints carried when it was
    last heard: its plan's second input, (v₂ − v₁)/h (sample 0 is the measurement, so v₁ − v₀
    would count its tracking error; with the jerk rows the first input differs from the second
    by at most j·h). Zero for a prediction of fewer than three samples."""
    v = heard.vel_enu_mps
    if v is None or len(v) < 3 or not heard.h_s > 0:
        return np.zeros(3)
    return (np.asarray(v[2], float) - np.asarray(v[1], float)) / float(heard.h_s)


def _frozen_run_end_enu_m(p0: np.ndarray, v0: np.ndarray, a0: np.ndarray, degrade: DegradeConfig = DEGRADE,
                          target: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, float]:
    """Where a frozen computer's vehicle, measured at ``p0`` [m] with ``v0`` [m/s] (ENU), ends
    when its last target (``target``: position [m] and velocity [m/s] then; None: ``p0``, ``v0``)
    runs on with acceleration ``a0`` [m/s²] for ``frozen_run_s`` and then settles 1/P on (a lost
    vehicle's pin: about as far as the shaper overshoots the stopped target), and the tube [m]:
    ``silent_reach_min_m`` and a tenth of the run's length (it may turn back)."""
    p0, v0, a0 = (np.asarray(x, float).reshape(3) for x in (p0, v0, a0))
    pt, vt = (p0, v0) if target is None else (np.asarray(target[0], float).reshape(3), np.asarray(target[1], float).reshape(3))
    t_run, tc = degrade.frozen_run_s, degrade.silent_time_constant_s
    v_end = vt + a0 * t_run
    end = pt + vt * t_run + 0.5 * a0 * t_run * t_run + v_end * tc
    ts = np.linspace(0.0, t_run, 9)[:, None]
    knots = vt * ts + 0.5 * a0 * ts * ts
    length = float(np.linalg.norm(np.diff(knots, axis=0), axis=1).sum()) + float(np.linalg.norm(v_end)) * tc
    return end, degrade.silent_reach_min_m + 0.1 * length


def silent_ends_enu_m(pos_enu_m: np.ndarray, vel_enu_mps: np.ndarray,
                      degrade: DegradeConfig = DEGRADE,
                      accel_enu_mps2: np.ndarray | None = None,
                      target: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, float]:
    """Where a vehicle silent long enough to have stopped (lost) may be [m; ENU] (4, 3), or
    (6, 3) with ``target``: where it was last seen (``pos_enu_m``), where flying its last
    setpoint settles it, where a frozen computer's run along ``vel_enu_mps`` [m/s] (and its last
    setpoint's ``accel_enu_mps2`` [m/s²]) ends, and where that run ends when it runs on from its
    last setpoint ``target`` (position then [m], velocity [m/s]; :func:`_frozen_run_end_enu_m`: past the
    point where GUIDED stopped the target, as far as its shaper overshoots), then the points
    where the frozen computer's copter comes back to rest (the stopped target,
    :func:`frozen_prediction`: from its velocity, and with ``target`` from that); and the tube
    of each [m] (a tenth of the longest run plus ``silent_reach_min_m``)."""
    p0 = np.asarray(pos_enu_m, float).reshape(3)
    v0 = np.asarray(vel_enu_mps, float).reshape(3)
    a0 = np.zeros(3) if accel_enu_mps2 is None else np.asarray(accel_enu_mps2, float).reshape(3)
    end, tube = _frozen_run_end_enu_m(p0, v0, a0, degrade)
    ends = [p0, p0 + _settle_offset_m(v0, a0, degrade), end]
    if target is not None:
        end_t, tube_t = _frozen_run_end_enu_m(p0, v0, a0, degrade, target)
        ends.append(end_t)
        tube = max(tube, tube_t)
    # ... and it flew back to where its target stopped, where it rests (at 4.4 m/s 5.5 m on:
    # the settling end above is 1.5 m past it, just inside its tube; the ends of the runs 6 m)
    stop = degrade.frozen_lead_s + degrade.frozen_stop_s
    ends.append(p0 + v0 * stop + 0.5 * a0 * stop * stop)
    if target is not None:
        pt, vt = (np.asarray(x, float).reshape(3) for x in target)
        ends.append(pt + vt * degrade.frozen_stop_s + 0.5 * a0 * degrade.frozen_stop_s ** 2)
    return np.stack(ends), tube


def silent_obstacle(pos_enu_m: np.ndarray, vel_enu_mps: np.ndarray, tube_m: float = 0.0,
                    degrade: DegradeConfig = DEGRADE) -> tuple[np.ndarray, float]:
    """Where a lost vehicle last seen at ``pos_enu_m`` [m; ENU] with ``vel_enu_mps`` [m/s] may be
    by now, if it flies its last setpoint (settling, or back towards the target once GUIDED's
    velocity times out): anywhere on the segment ``p0 → p0 + v0·silent_settle_s``, as points (P, 3)
    [m; ENU] at most ``silent_spacing_m`` apart (P ≥ 1), each with the returned tube [m]: half
    the spacing plus ``silent_reach_min_m`` plus the vehicle's own ``tube_m``. A chain of small
    spheres, not one big one: a neighbour caught inside a big sphere is pushed from its centre,
    which can be towards the vehicle."""
    p0 = np.asarray(pos_enu_m, float).reshape(3)
    seg = degrade.silent_settle_s * np.asarray(vel_enu_mps, float).reshape(3)
    length = float(np.linalg.norm(seg))
    n = max(1, math.ceil(length / degrade.silent_spacing_m)) + 1 if length > 1e-9 else 1
    pts = p0 + np.linspace(0.0, 1.0, n)[:, None] * seg
    tube = 0.5 * (length / (n - 1) if n > 1 else 0.0) + degrade.silent_reach_min_m + float(tube_m)
    return pts, tube


def dilated_config(base: DmpcConfig, vel_max_xy_mps: float | None, scale: float,
                   dilate: bool = True, step_s: float | None = None) -> DmpcConfig:
    """``base`` slowed by the fleet's speed ``scale`` in (0, 1]: every speed bound × scale (the
    horizontal one first capped at ``vel_max_xy_mps`` [m/s], None: none) and, with ``dilate``,
    the step h and the stale limit ÷ scale. Dilation keeps v·h, the distance a vehicle may
    travel in one step, and so the chord between knots that the collision margin covers, the
    acceleration bound × scale² and the jerk bound × scale³, so that the slowed fleet flies the
    full-speed fleet's motion in slow motion, p(t) = p_full(scale·t): a stall of T seconds then
    costs what a stall of scale·T costs at full speed (a vehicle that flies on its last
    setpoint for T strays ½·a·T² from its curving plan: with a × 0.2 instead of × 0.04 at
    scale 0.2, a 4-vehicle swap with half of its steps blocked 1 s came to 1.43 m). A vertical
    bound (``accel_max_z_mps2``, an autopilot's own limit) is not scaled but capped at the
    scaled a: slowed, the fleet dodges vertically as much as horizontally, which the autopilot
    can fly (scaled too, at s = 0.33 a vehicle planned 0.11 m/s² and did not climb out of a
    crowd: 70 vehicles, 0.72 m). The
    horizon K·h grows, K stays. ``step_s`` [s]: a shorter dilated step, kept within
    [h, h / scale] (:meth:`ControlTick.step` shortens it while the vehicle is faster than the
    scaled bound, :func:`dilated_step_s`); the stale limit stretches with it."""
    if not (0.0 < scale <= 1.0):
        raise ConfigError(f"speed scale must be in (0, 1], got {scale}")
    xy = base.vel_max_xy_mps if vel_max_xy_mps is None else min(float(vel_max_xy_mps), base.vel_max_xy_mps)
    stretch = 1.0 / scale if dilate else 1.0
    if dilate and step_s is not None:
        stretch = min(max(float(step_s) / base.h_s, 1.0), stretch)
    acc = scale * scale if dilate else 1.0
    accel = base.accel_max_mps2 * acc
    return dataclasses.replace(base, vel_max_xy_mps=xy * scale, vel_max_up_mps=base.vel_max_up_mps * scale,
                               vel_max_down_mps=base.vel_max_down_mps * scale, h_s=base.h_s * stretch,
                               stale_after_s=base.stale_after_s * stretch,
                               accel_max_mps2=accel,
                               accel_max_z_mps2=None if base.accel_max_z_mps2 is None else min(base.accel_max_z_mps2, accel),
                               jerk_max_mps3=(None if base.jerk_max_mps3 is None else
                                              base.jerk_max_mps3 * (scale ** 3 if dilate else 1.0)))


#: The steps a slowed fleet may plan with, as multiples of the nominal h (few, so that the
#: planner's matrices and solvers are set up once per level, not per step).
DILATION_LEVELS = (1.0, 1.25, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0)


def dilated_step_s(base: DmpcConfig, scale: float, speed_mps: float) -> float:
    """The step [s] of a vehicle flying at ``speed_mps`` [m/s] in a fleet slowed to ``scale``:
    the largest of :data:`DILATION_LEVELS` × h that is at most h / scale and at which the
    vehicle travels no farther in one step than at the full speed bound in one nominal step
    (v·h' ≤ v_max·h: the chord between knots stays what the collision margin covers, also
    while a vehicle slowed by the governor is still braking down to its new bound)."""
    limit = base.h_s / scale
    if speed_mps > 1e-9:
        limit = min(limit, base.h_s * base.vel_max_xy_mps / speed_mps)
    best = 1.0
    for m in DILATION_LEVELS:
        if base.h_s * m <= limit + 1e-9:
            best = m
    return base.h_s * best


@dataclass(frozen=True)
class TickConfig:
    """Settings of the control tick (defaults from :mod:`core.config`)."""

    dmpc: DmpcConfig = field(default_factory=DmpcConfig)
    arrival: ArrivalConfig = ARRIVAL
    replan_reset_m: float = LIVE.replan_reset_m  #: plan from the measurement beyond this [m] ...
    replan_reset_mps: float = LIVE.replan_reset_mps  #: ... or this velocity difference [m/s]
    #: ... times the fleet's speed scale (:meth:`ControlTick.set_speed_bound`), but never below
    #: these [m, m/s] (``LiveConfig.replan_reset_floor_m``)
    replan_reset_floor_m: float = LIVE.replan_reset_floor_m
    replan_reset_floor_mps: float = LIVE.replan_reset_floor_mps
    degrade: DegradeConfig = DEGRADE  #: tubes and silent neighbours

    def __post_init__(self) -> None:
        if not (self.replan_reset_m > 0 and self.replan_reset_mps > 0):
            raise ConfigError("replan_reset_m and replan_reset_mps must be > 0")
        if not (self.replan_reset_floor_m > 0 and self.replan_reset_floor_mps > 0):
            raise ConfigError("replan_reset_floor_m and replan_reset_floor_mps must be > 0")

    def replan_reset_at(self, speed_scale: float) -> tuple[float, float]:
        """How far [m] and how much faster or slower [m/s] a vehicle may be off its plan and
        still plan from the plan, with the fleet slowed to ``speed_scale`` in (0, 1]."""
        return (max(min(self.replan_reset_floor_m, self.replan_reset_m), self.replan_reset_m * speed_scale),
                max(min(self.replan_reset_floor_mps, self.replan_reset_mps), self.replan_reset_mps * speed_scale))


@dataclass(frozen=True)
class TickOutput:
    """One tick's result. ``published_*`` (K+1, 3) [m; m/s; ENU] start at ``t_s`` with step
    ``h_s``: the prediction to share (sample 0 measured, then the plan)."""

    vehicle_id: int
    t_s: float
    h_s: float
    step: MpcStep
    plan: Plan
    published_pos_enu_m: np.ndarray
    published_vel_enu_mps: np.ndarray
    x0_source: str  #: "plan" or "measured" (a re-made brake: the measured position, the plan's velocity)
    tracking_error_m: float  #: |measured − previous plan at t_s| [m] (0 before the first plan)
    tube_m: float  #: published tube: largest scaled tracking error over the tube window [m]
    goal_dist_m: float
    speed_mps: float
    arrived: bool
    resets: int  #: resets to the measured state so far
    neighbours: int
    stale_neighbours: tuple[int, ...]
    stalled: bool = False  #: this tick came after a stall of the tick (:meth:`ControlTick.stalled`)
    #: with an autopilot model: the setpoint at ``t_s`` (the plan's start: position [m],
    #: velocity [m/s], ENU), published with the prediction (which is the vehicle's, lagging it)
    setpoint_pos_enu_m: np.ndarray | None = None
    setpoint_vel_enu_mps: np.ndarray | None = None


class ControlTick:
    """One vehicle's control tick (module docstring). Holds that vehicle's planner and plan only,
    so ticks of many vehicles can run in any process."""

    def __init__(self, vehicle_id: int, config: TickConfig | None = None) -> None:
        self.vehicle_id = int(vehicle_id)
        self.config = config or TickConfig()
        self.planner = DmpcPlanner(self.vehicle_id, self.config.dmpc)
        #: (leg's horizontal bound [m/s] or None, the fleet's speed scale, slow motion or not)
        self._speed: tuple[float | None, float, bool] = (None, 1.0, True)
        #: what the planner's config was last made from (_reconfigure), and the config it was
        self._reconfigured: tuple | None = None
        self._reconfigured_to: DmpcConfig | None = None
        self.plan: Plan | None = None  #: the plan of the last tick (None before the first)
        self.resets = 0
        self.steps = 0
        self.stalls = 0  #: ticks that came after a stall of this tick (see :meth:`step`)
        self._last_t_s: float | None = None  # mission time of the last tick [s]
        self._errors: deque[tuple[float, float]] = deque()  # (t_s, scaled tracking error [m])
        #: with an autopilot model: (t_s, closed-loop state, inputs (K, 3), step [s]) of the last plan
        self._loop: tuple[float, np.ndarray, np.ndarray, float] | None = None
        # once per process and model (0.1 s), before a neighbour falls silent
        stop_tables(self.config.dmpc.autopilot)

    def predicted_loop_state(self, t_s: float) -> np.ndarray | None:
        """With an autopilot model: the closed-loop state (21,) the last plan predicts for
        ``t_s`` [s] (None before the first plan, or without a model)."""
        model = self.planner.config.autopilot
        if model is None or self._loop is None:
            return None
        t0, z0, acc, h = self._loop
        return closed_loop_run(model, self.planner.config.autopilot_accel_ff, z0, acc, h, float(t_s) - t0)

    def reset(self) -> None:
        """Forget the plan (e.g. the vehicle was flown by something else meanwhile). The tube's
        history is kept: how far the vehicle strayed stays part of what it publishes."""
        self.plan = None
        self._loop = None
        self.planner.reset()

    def set_speed_bound(self, vel_max_xy_mps: float | None, scale: float = 1.0, dilate: bool = True) -> None:
        """Bound the horizontal speed of the plans from now on [m/s], never above the
        configured one (None: the configured one), and every speed bound (horizontal and
        vertical) by ``scale`` in (0, 1] (the fleet's speed governor, :mod:`core.governor`).
        ``dilate``: the fleet in slow motion (:func:`dilated_config`): the step grows up to
        ``h / scale``, so that its agent steps that much less often and needs that much less
        CPU, but never so far that the vehicle's speed carries it farther in one step than at
        full speed (:meth:`step` picks it, :func:`dilated_step_s`). The plan and its input are kept."""
        if not (0.0 < scale <= 1.0):
            raise ConfigError(f"speed scale must be in (0, 1], got {scale}")
        self._speed = (vel_max_xy_mps, float(scale), bool(dilate))
        speed = 0.0 if self.plan is None else float(np.linalg.norm(self.plan.knots_vel_enu_mps[0]))
        self._reconfigure(dilated_step_s(self.config.dmpc, float(scale), speed))

    def _reconfigure(self, h_s: float) -> None:
        xy, scale, dilate = self._speed
        # a slowed fleet's tick asks at every step; the config is rebuilt (and compared field by
        # field) only when what it is made from changed
        key = (self.config.dmpc, xy, scale, dilate, h_s)
        if self._reconfigured is not None and all(a is b or a == b for a, b in zip(key, self._reconfigured)) \
                and self.planner.config is self._reconfigured_to:
            return
        want = dilated_config(self.config.dmpc, xy, scale, dilate, step_s=h_s)
        if want != self.planner.config:
            self.planner.reconfigure(want)
        self._reconfigured, self._reconfigured_to = key, self.planner.config

    @property
    def h_s(self) -> float:
        """The step the planner plans with now [s, mission time] (dilated when slowed)."""
        return self.planner.config.h_s

    def tube_m(self, t_s: float, error_m: float | None) -> float:
        """Record the scaled tracking error ``error_m`` at ``t_s`` (None: nothing to record) and
        return the tube: the largest error over the last ``tube_window_s``, at most
        ``tube_max_m`` [m] (0 with none in the window)."""
        dg = self.config.degrade
        if error_m is not None:
            self._errors.append((t_s, error_m))
        while self._errors and self._errors[0][0] < t_s - dg.tube_window_s:
            self._errors.popleft()
        return min(max((e for _, e in self._errors), default=0.0), dg.tube_max_m)

    def stalled(self, t_s: float) -> bool:
        """Whether a tick at ``t_s`` [s] comes after a stall of this tick long enough that its
        neighbours held it stale and its vehicle's target stopped: more than the planner's stale
        limit (``stale_after_s``, dilated with the step) and the frozen run
        (``degrade.frozen_run_s``, GUID_TIMEOUT) since the last one. After a shorter stall its
        neighbours trusted its plan, or its vehicle was still running on, and how far it strayed
        from that plan is what its tube must show (four point masses stalled 0.1–0.9 s every
        0.1–0.5 s came to 0.71 m when every stall's stray was left out, and to 1.15–1.48 m in
        3 of about 20 runs when strays past the stale limit were)."""
        last = self._last_t_s
        limit = max(self.planner.config.stale_after_s, self.config.degrade.frozen_run_s)
        return last is not None and t_s - last > limit + 1e-9

    def step(
        self,
        t_s: float,
        pos_enu_m: np.ndarray,
        vel_enu_mps: np.ndarray,
        goal_enu_m: np.ndarray,
        neighbours: Sequence[NeighbourView] = (),
    ) -> TickOutput:
        """Tick at ``t_s`` [s] from the measured state (fleet ENU [m], [m/s]) towards the goal."""
        cfg = self.config
        pos = np.asarray(pos_enu_m, float).reshape(3)
        vel = np.asarray(vel_enu_mps, float).reshape(3)
        goal = np.asarray(goal_enu_m, float).reshape(3)
        model = self.planner.config.autopilot
        # the model's delay is not put on the measurement: measured against the embedded
        # simulator's own trajectory, the telemetry (extrapolated to the tick by the agent) is
        # current, and advancing it by the fitted 40 ms put every prediction 40 ms ahead of the
        # vehicle (0.17 m along its track at cruise). The delay is the setpoints' way to the
        # autopilot's loop: the live fleet sends them that far ahead (TransformConfig.lead_s)
        z_now = self.predicted_loop_state(float(t_s)) if model is not None and self.plan is not None else None
        x_pos, x_vel, source = pos, vel, "measured"
        loop_state: np.ndarray | None = None
        track_err = 0.0
        scaled_err: float | None = 0.0
        stalled = self.stalled(float(t_s))
        self._last_t_s = float(t_s)
        # slowed, a vehicle behind its plan would chase it faster than its neighbours plan for
        reset_m, reset_mps = cfg.replan_reset_at(self._speed[1])
        if self.plan is not None:
            p_ref, v_ref = self.plan.sample(t_s)
            # how far the vehicle is from what was published: the plan, or with an autopilot
            # model the vehicle's predicted flight
            p_pub, v_pub = (p_ref, v_ref) if z_now is None else (z_now[Z_POS], z_now[Z_VEL])
            track_err = norm3(pos - p_pub)
            scaled_err = float(scaled_norm(pos - p_pub, cfg.dmpc.scale_m, cfg.dmpc.norm_n))
            if stalled:
                # this tick stalled (its process was starved or stopped): the vehicle flew its
                # last setpoint on, and how far that took it from the plan is no tracking error
                # of the next plan, which starts from the measurement. In the tube it widened
                # every radius by up to 4 m for 2 s (40 vehicles, a 2.5 s stall of one agent
                # process): no plan could keep them, and the least-violation plans drove two
                # vehicles to 1.05 m. While it was silent its neighbours avoided it as late,
                # then stale (its frozen run). Nor is that plan, or its last input, what this
                # one starts from: the planner forgets both (its rows were linearised about the
                # stale plan run on, seconds off, and its jerk rows held the first input near one
                # applied seconds ago)
                scaled_err = None
                self.planner.reset()
                self.stalls += 1
                self.resets += 1
            elif track_err <= reset_m and norm3(vel - v_pub) <= reset_mps:
                x_pos, x_vel, source = p_ref, v_ref, "plan"
                if z_now is not None:  # the plan goes on; the shaper as predicted, the vehicle as measured
                    loop_state = np.concatenate([z_now[Z_DES_POS], z_now[Z_DES_VEL], pos, vel, z_now[Z_ACC]])
            else:
                self.resets += 1
        tube = self.tube_m(float(t_s), scaled_err)
        if self._speed[1] < 1.0 and self._speed[2]:
            self._reconfigure(dilated_step_s(cfg.dmpc, self._speed[1], norm3(np.asarray(x_vel, float))))
        step = self.planner.step(t_s, x_pos, x_vel, goal, [v.pred for v in neighbours], own_tube_m=tube,
                                 autopilot_state=loop_state)
        if step.safety == "brake" and source == "plan":
            # brake from where the vehicle is, not from where its plan is: a copter lagging its
            # plan kept accelerating towards brake setpoints that started ahead of it (3.0 →
            # 3.8 m/s over five braking steps, and a neighbour closed to 1.36 m). At the plan's
            # velocity, though, not the vehicle's: a copter lags its brake too, and a brake
            # re-made from its velocity at every tick started its deceleration over each time:
            # the copter held 4.4-4.8 m/s through 14 brakes, and two healthy vehicles of 40, with
            # half the fleet's agents stopped, came to 1.03 m. From the plan's velocity the
            # brake goes on where the last one was (docs/architecture.md, "Degrading safely")
            step = self.planner.rebrake(step, pos, x_vel)
            x_pos, source = pos, "measured"
        plan = Plan.from_step(step, x_pos, x_vel, brake_mps2=cfg.dmpc.accel_max_mps2,
                              brake_z_mps2=cfg.dmpc.accel_max_z_mps2)
        self.plan = plan
        if model is not None and self.planner.closed_loop_z0 is not None:
            self._loop = (float(t_s), self.planner.closed_loop_z0.copy(), np.asarray(step.accel_enu_mps2, float), step.h_s)
        self.steps += 1
        dist = norm3(pos - goal)
        speed = norm3(vel)
        return TickOutput(
            vehicle_id=self.vehicle_id,
            t_s=float(t_s),
            h_s=step.h_s,
            step=step,
            plan=plan,
            published_pos_enu_m=stack_rows(pos, step.pred_pos_enu_m),
            published_vel_enu_mps=stack_rows(vel, step.pred_vel_enu_mps),
            x0_source=source,
            tracking_error_m=track_err,
            tube_m=tube,
            goal_dist_m=dist,
            speed_mps=speed,
            arrived=bool(dist <= cfg.arrival.tol_m and speed <= cfg.arrival.speed_mps),
            resets=self.resets,
            neighbours=len(neighbours),
            stale_neighbours=tuple(v.vehicle_id for v in neighbours if v.stale),
            stalled=stalled,
            setpoint_pos_enu_m=None if model is None else plan.knots_pos_enu_m[0].copy(),
            setpoint_vel_enu_mps=None if model is None else plan.knots_vel_enu_mps[0].copy(),
        )
