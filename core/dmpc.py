"""Distributed MPC trajectory planner, one QP per vehicle per step (paper §3).

Each :class:`DmpcPlanner` owns one vehicle's state only (its last plan and last applied input),
so a step can run in any process. A step, every ``h_s`` seconds:

1. resample the neighbours' latest predictions onto this vehicle's time grid
   ``t_s + (k+1)·h_s, k = 0..K-1`` using each prediction's ``t0_s`` (linear interpolation; before
   the first / after the last sample: constant-velocity extension); a prediction older than
   ``stale_after_s`` is held still at its last extrapolated position (reported as stale);
2. compare them with the vehicle's own previous prediction (same grid) in the ellipsoid n-norm
   ``ϑ = ||M⁻¹(d_i − d_j)||_n``, M = diag(1, 1, c), eq. (34); neighbour j conflicts when
   ``ϑ < r_min + collision_margin + detect_margin`` at some horizon step, eq. (36);
3. for each conflicting neighbour add one relaxed linear constraint at one horizon step: the
   first-order Taylor expansion of ϑ about the own previous prediction, eqs. (37)–(45), written in
   its homogeneous form ``g·(d_i[k] − d_j[k]) ≥ r_plan + ε_ij`` (for any n-norm
   ``∇f(w)·w = f(w)``, so this equals ``ϑ + g·(d − d̄)``; f is convex, so it is conservative);
   ``ε_ij ≤ 0`` is penalised ``τ ε² − ς ε``, eqs. (48)–(50). Which step (``conflict_steps``):

   * ``"first"`` — the paper: the first horizon step k_C with a predicted conflict, all
     conflicting neighbours at k_C only;
   * ``"urgent"`` (default) — each conflicting neighbour at one step: the first step where the
     predictions are closer than r_plan (a real predicted violation), else — only inside the
     detection margin — the step of predicted closest approach (a pre-emptive, usually inactive
     row that stops this step's plan from jumping into the neighbour); a neighbour marked
     ``every_step`` (a stale neighbour's moving obstacles) also at each further violating step,
     after every neighbour's first row;
   * ``"closest"`` — each conflicting neighbour at its predicted closest approach;
   * ``"each"`` (each neighbour at its own first step), ``"first+closest"``, ``"all"`` (every
     conflicting step; slowest) for comparison.

   Measured on the random 100-vehicle transitions of ``gcs bench dmpc`` (20 seeds): "first"
   puts the row where ϑ just crosses the detection radius, where it is already satisfied, and the
   real conflict a few steps later is only constrained once it is too late at 2.5 m/s²
   (collisions); "closest" failed 3/20 when a neighbour had two conflict episodes in one horizon
   (the early one went unconstrained); "urgent" passed 20/20. The paper's scenarios pass with
   any of them.

   The detection margin (1 m) is wide on purpose: a neighbour just outside r_plan whose plan
   changes this step (pushed by a third vehicle) must already be constrained, else both plans
   can jump into each other in one step. When more neighbours conflict than there are
   ``max_neighbour_slots``, the closest ones get the slots;
4. solve the QP in ``Y = [U; E]`` with PIQP: tracking of the goal over the last κ steps, effort R,
   input change S against the last applied input, eqs. (28)–(33); acceleration bounds (variable
   box) and position box, eq. (46)–(47); velocity bounds (beyond the paper, see below).

Separation is measured in the scaled (ellipsoid) metric: ``||M⁻¹ Δ||_n`` with M = diag(1, 1, c),
so ``r_min_m`` is the horizontal clearance and ``c·r_min_m`` the vertical one (paper eq. (35)).
The planner plans to ``r_plan = r_min_m + collision_margin_m``: the QP only sees the sample
instants, the margin covers the chord between them (the offline simulator checks the continuous
trajectory at 0.01 s against ``r_min_m`` itself).

Velocity bounds (linear): horizontally an inscribed regular polygon with ``vel_polygon_sides``
faces (default 8), so the speed never exceeds ``vel_max_xy_mps`` (at a face centre it is
``cos(π/P)`` of it, 92 % for P = 8); vertically ``−vel_max_down_mps ≤ v_z ≤ vel_max_up_mps``.
When the measured velocity is already beyond a bound (live vehicles overshoot), that bound is
relaxed for the first steps by what the acceleration limit can remove, so the QP stays feasible.

Vertical bounds for an autopilot that brakes more gently than the planner (the live planner,
``core.tick.live_dmpc_config``): ``accel_max_z_mps2`` bounds |a_z| (ArduCopter's WPNAV_ACCEL_Z,
where its shaper caps a GUIDED target), and ``floor_lead_s`` makes the vertical box rows bound
``z + lead·v_z`` instead of z, so that a descent is braked where the autopilot, braking at its
own rate, still stops above the floor (the chord of its stopping distance v²/2a over the descent
rates, v_max/2a). A vehicle already beyond a box row (z + lead·v_z under the floor while it
descends, or below the floor itself) has that row relaxed at each knot to where braking at once
puts it.

Symmetry breaker (right-hand rule): the constraint normal is rotated about the up axis by
``right_hand_rad`` (default 0.3 rad, counter-clockwise in the direction *from the neighbour to
this vehicle*), which makes each of two head-on vehicles veer to its own right; four vehicles
meeting in the middle turn it into a roundabout. For the 2-norm the rotated constraint is still a
tangent half-space of the scaled ball, so it stays conservative. Set 0 to disable: symmetric
encounters are then broken only by solver round-off (a head-on pair still passed in our runs,
but later and by chance, not by design).

PIQP with fixed dimensions (``qp_mode="update"``, default): the dense solver is set up once per
layout and re-used through ``update()`` (PIQP has no warm start; ``update`` only needs the
dimensions fixed). Three layouts per set of boxed axes: without collision rows (most steps:
measured ~0.3 ms, 11 iterations), with 3 and with ``max_neighbour_slots`` rows and slacks (the
smallest that fits this step's conflicts), the unused ones inert
(``0·U − ε ≥ −1000``; finite, because a row infinite on both sides makes PIQP print a warning on
every update; a zero-cost slack instead of the linear ς term costs 5 more iterations).
Carrying the slots when nothing conflicts was measured 2× slower (16 vs 11 iterations), which is
why the no-slot layout exists. Position-box rows are only included for axes the vehicle can reach
within the horizon (45 extra rows doubled the solve time). ``gcs bench dmpc`` measures
dense/sparse × update/rebuild (quiet machine, 4764 vehicle steps, build + solve): dense update
p50 0.64 / p99 1.37 ms, dense rebuild 0.64 / 1.11 ms (a tie: setup() is cheap at this size and
an exact-size QP needs one iteration fewer), sparse update 0.87 / 1.35, sparse rebuild
0.98 / 1.44. Dense update is the default: no per-step allocation, same median.

Hot start (``hot_start``, default on; :mod:`core.active_set`). A step's QP differs little from
the last one's, and so does the set of rows that hold with equality at its optimum. Given that
set, the optimum is one linear solve, and the KKT conditions say whether it is the QP's optimum
(P is positive definite, so the optimum is unique): the active rows at their bounds, every other
row inside, each multiplier on its side. So each layout keeps the active set of its last solve
(PIQP's multipliers above 1e-7, or the set the hot start certified); the next step first solves
on it, with up to 3 fix-ups (violated rows in, wrong-signed rows out), and calls PIQP only when
no set is certified. On ``gcs bench dmpc``'s steps 89 % are solved that way, and the step's p50
falls from 1.44 to 0.75 ms (solve 0.83 to 0.16 ms). The plans are PIQP's to its tolerance
(positions within 6e-6 m over whole flights; the certified point's cost is at least as low).
Safety check (beyond the paper): the collision rows are soft and each neighbour is constrained
at one step, so in a squeeze (or after a plan jumps into a neighbour it had no row for) the QP
can return a plan that passes closer than r_min. Every plan's first ``safety_check_steps`` (1 s)
are therefore checked against every neighbour's resampled prediction at
``r_min + max(0, e_i + e_j − tube_budget_m)`` (no planning or chord margin; later conflicts are
left to the next re-plans: checking the whole horizon braked so often that fleets deadlocked
offline); one that fails is replaced by braking to rest as hard as the bounds allow when
that keeps more clearance (``MpcStep.safety == "brake"``), r_min itself first: a plan that
comes inside r_min is braked when braking comes less far inside, and a plan that keeps r_min is
never replaced by a brake that does not (when the tubes widen every radius beyond reach, the
widened clearances of both are deep below zero and do not tell them apart). The vehicle
publishes the braking plan, so its neighbours plan around a vehicle that is stopping.
Jerk bound (beyond the paper, ``jerk_max_mps3``, default 5 m/s³ = ArduCopter's PSC_JERK_XY/Z):
jerk rows |u_k − u_{k−1}| ≤ j·h per axis (x and y j/√2 each: ArduCopter limits the horizontal
jerk as a vector), the first against the input applied last, so that the plan is one the
autopilot's position controller can fly; the brakes ramp at the bound and ease off to end at
rest (``_QpTemplate.brake_inputs``), and the velocity rows are relaxed by what that brake leaves
of them. **Jerk release**: a jerk-limited plan also swerves slower, so when it cannot keep a
collision row (slack below −``jerk_release_slack_m``) or does not solve, the step is planned
again without the jerk rows and that plan is taken when its total slack is smaller
(``MpcStep.jerk_released``; its safety brake is then the unlimited one too). It is off by
default: the autopilot flies that swerve at its own jerk limit, so the plan published is one
the vehicle does not fly, at the moment it matters. Measured on the 4-vehicle swap with a
neighbour silent 2 s (point masses, which fly any plan), 8 runs each: 2.13–2.77 m with the
release, 1.92–2.72 m without (the quiet tubes of core.tick did most of the work: with the
release but without them, 1.34–2.11 m); on 13 ArduCopter-like vehicles with one agent frozen
10 s, one run in three with it came to 1.47 m (ellipsoid) between two healthy vehicles whose
released plans jumped, none of three without it.
A failed or infeasible solve never raises: the step falls back to the previous plan shifted by
one step (or a braking plan when there is none) and says so in ``MpcStep.status``. Only PIQP's
own outcome counts as a failed solve (its status, or a ValueError/RuntimeError it raises); any
other exception is a bug of ours and propagates.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, fields
from typing import Any, Mapping, Sequence

import numpy as np

from core.config import DEGRADE, LIMITS, SAFETY, TIMING, LimitsConfig, RunConfig, SafetyConfig, TimingConfig
from core.autopilot import AutopilotModel
from core.active_set import prepare as prepare_active_set, solve_on_active_set
from core.dmpc_model import Z_POS, PredictionMatrices, build_closed_loop_prediction, build_prediction
from core.errors import ConfigError

#: a neighbour's contingency rows carry the id ``CONTINGENCY_ID_BASE + its id`` (beyond
#: core.tick's synthetic obstacle ids)
CONTINGENCY_ID_BASE = 1_000_000
#: ... and its co-freeze rows (DmpcConfig.co_freeze_s) ``CO_FREEZE_ID_BASE + its id``
CO_FREEZE_ID_BASE = 2_000_000
#: Where the collision constraints go, see DmpcConfig.conflict_steps.
CONFLICT_STEP_MODES = ("first", "each", "closest", "urgent", "first+closest", "all")
#: collision-row schemes (:func:`with_collision_rows`): "paper", its rows (the default);
#: "planes", each vehicle keeps its half of the gap from the plane between its and an on-time
#: neighbour's previous plans, at every conflicting step (``collision_share`` 0.5,
#: ``rows_every_step``, 30 rows)
COLLISION_ROWS = ("paper", "planes")
_INF = 1e30  # PIQP treats |bound| >= 1e30 as infinite
#: lower bound of an unused collision slot row (0·U − ε ≥ −1000: never binds). Finite on purpose:
#: a row infinite on both sides makes PIQP print a warning on every update.
_UNUSED_SLOT_LO = -1e3
_DUAL_ACTIVE = 1e-7  # a PIQP multiplier above this marks its row active (the next step's guess)
#: a third layout with this many collision slots serves the common case of a few conflicts
_SMALL_SLOTS = 3
#: a vehicle this close outside the box [m] counts as inside it (the solver's tolerance: one at
#: rest on the floor keeps the box's own rows, not rows relaxed to its brake)
_BOX_TOL_M = 0.01


@dataclass(frozen=True)
class DmpcConfig:
    """Configuration of one vehicle's DMPC planner (defaults suit full-size SITL copters).

    Units in the names: [s], [m], [m/s], [m/s²]; frame ENU (x east, y north, z up).
    """

    h_s: float = TIMING.h_s  #: discretisation step s of eq. (24) [s]
    horizon_k: int = TIMING.horizon_k  #: prediction horizon K [steps]
    kappa: int = 3  #: goal tracked over the last κ steps of the horizon, eq. (28)
    q_weight: float = 10.0  #: Q = q·I₃, tracking weight of eq. (29)
    r_weight: float = 0.05  #: R = r·I₃, input effort weight of eq. (30)
    s_weight: float = 0.5  #: S = s·I₃, input change weight of eq. (32)
    track_clip_m: float = 40.0  #: the tracked goal is clipped to this distance from the vehicle [m]
    r_min_m: float = SAFETY.r_min_m  #: minimum separation l_min in the scaled metric, eq. (34) [m]
    collision_margin_m: float = 0.35  #: r_plan = r_min + margin, covers between-sample chords [m]
    detect_margin_m: float = 1.0  #: conflict when ϑ < r_plan + this, eq. (36) [m]
    norm_n: int = SAFETY.norm_n  #: the n of the n-norm of eq. (34)
    scale_z_c: float = SAFETY.scale_z_c  #: c of M = diag(1, 1, c), eq. (35)
    slack_quad_tau: float = 1e5  #: τ of H_ε, eq. (50)
    slack_lin_sigma: float = 1e4  #: ς of f_ε, eq. (50)
    accel_max_mps2: float = LIMITS.accel_max_mps2  #: |a| per axis, eq. (46) [m/s²]
    #: |a_z| when lower than ``accel_max_mps2`` [m/s²]: ArduCopter's shaper caps a GUIDED
    #: target's vertical acceleration at WPNAV_ACCEL_Z, so a steeper vertical plan is not flown;
    #: None: ``accel_max_mps2``
    accel_max_z_mps2: float | None = None
    #: |Δa| per axis and second between consecutive inputs, the first against the input applied
    #: last [m/s³] (ArduCopter's PSC_JERK_XY / PSC_JERK_Z: its position controller ramps the
    #: acceleration feed-forward at this rate, so a plan with steeper steps is not flown);
    #: None: no jerk rows (the paper's planner)
    jerk_max_mps3: float | None = LIMITS.jerk_max_mps3
    #: with a jerk bound: when the jerk-limited plan cannot keep a neighbour at r_plan (a
    #: collision row's slack below −this [m]) or does not solve, the step is planned again
    #: without the jerk rows and that plan is taken if it keeps more clearance; None (default):
    #: never, because the autopilot cannot fly that plan, so neighbours are told a swerve that
    #: will not happen (see the module docstring, "Jerk release")
    jerk_release_slack_m: float | None = None
    #: a neighbour violating r_plan already within this many steps (which the inputs can barely
    #: move) also gets a row at its predicted closest approach after them, while that is inside
    #: its radius too
    unfixable_steps: int = 2
    #: a ``contingency`` neighbour is also kept off where it goes if its computer froze now (on
    #: from its sample 0 at its velocity), over this long [s]: by then it is late, and avoided
    #: as frozen (core.tick); these rows come after every other and are not safety-checked;
    #: None: off
    contingency_s: float | None = 1.0
    #: ... at r_min, the tubes beyond the budget and this [m] (not r_plan: it is what happens
    #: only if that neighbour freezes)
    contingency_margin_m: float = 0.5
    #: a ``co_frozen`` neighbour (one stall stops both agents) is also kept apart where both
    #: go if the stall came now: this vehicle on from its plan's step 1 at that step's velocity,
    #: the neighbour from its sample at that time at its velocity, for this long [s] (a stalled
    #: computer's target runs on: DegradeConfig.frozen_run_s). One row per such neighbour, at
    #: the half or the whole run, whichever is closer, while the runs close in, at r_min + tubes
    #: + contingency_margin_m but never more than they are apart now, after every other row.
    #: Without it, 20 agents of one process stopped 3 s at full speed: two of them, both
    #: stalled, came to 1.09 / 0.72 m. None: off
    co_freeze_s: float | None = 1.6
    #: a frozen computer's vehicle closes on its target, which runs on from the setpoint, with
    #: this time constant [s] (``DegradeConfig.silent_time_constant_s``): the contingency and
    #: co-freeze runs of a neighbour that publishes its setpoint, and with an autopilot model
    #: this vehicle's own co-freeze run (its prediction lags its setpoints)
    frozen_time_constant_s: float = DEGRADE.silent_time_constant_s
    vel_max_xy_mps: float = LIMITS.vel_max_xy_mps  #: horizontal speed bound [m/s]
    vel_max_up_mps: float = LIMITS.vel_max_up_mps  #: climb rate bound [m/s]
    vel_max_down_mps: float = LIMITS.vel_max_down_mps  #: descent rate bound [m/s]
    vel_polygon_sides: int = 8  #: faces of the inscribed horizontal-velocity polygon (even)
    workspace_min_enu_m: tuple[float, float, float] = (-5000.0, -5000.0, 0.0)  #: eq. (46) [m]
    workspace_max_enu_m: tuple[float, float, float] = (5000.0, 5000.0, 1000.0)  #: eq. (46) [m]
    #: the vertical box rows bound z + this · v_z at each knot, not z [s]: a plan descending at
    #: v brakes that much higher, where an autopilot that brakes a descent more gently than the
    #: planner (ArduCopter: WPNAV_ACCEL_Z) still stops above the floor. The chord of its
    #: stopping distance v²/2a over the descent rates it flies: v_max/2a. 0: the paper's box
    floor_lead_s: float = 0.0
    max_neighbour_slots: int = 10  #: fixed number of collision rows (closest conflicts kept)
    #: a collision row whose pair was closing at its step (in the previous plans, by
    #: differences) bounds the led gap g·(Δp + this·Δv), not g·Δp [s]: a pair closing at c keeps
    #: this·c more room there, room to brake in when one of the two does not fly its prediction
    #: (a stall). 0 (default, live too): the paper's rows. A variant for the stall sweep
    #: (``--dmpc closing_lead_s=0.5``), not kept live: of its 90 stalls 0.4 / 0.5 / 0.6 s let
    #: 14 / 8 / 19 inside r_min, against 18, and slowed the fleet (docs/architecture.md)
    closing_lead_s: float = 0.0
    #: the share of the gap this vehicle keeps from a neighbour heard on time (both plan): its
    #: row bounds g·(p − m) ≥ share·r_plan with m the point that parts the two previous plans
    #: at the row's step in the ratio (1 − share) : share (0.5: the plane halfway between
    #: them, as buffered Voronoi cells; two vehicles that both keep their rows are then r_plan
    #: apart there, where each keeping r_plan from the other's *previous* plan lets them close
    #: to 2·r_plan − θ). 1 (default): the paper's rows. Late, stale and frozen neighbours,
    #: which may not plan, always get the whole gap
    collision_share: float = 1.0
    #: a row at every conflicting step of each neighbour (after the ``conflict_steps`` rows,
    #: closest first, within ``max_neighbour_slots``), not one or two: False (default), the
    #: paper's rows
    rows_every_step: bool = False
    #: tracking-error tubes: neighbour j is kept at r_plan + max(0, e_i + e_j − this), e the two
    #: vehicles' published tube radii [m, scaled metric]; the part of collision_margin_m that
    #: already budgets for tracking error (live: the margin beyond the chord's 0.35 m)
    tube_budget_m: float = 0.0
    #: check every plan at r_min (+ tubes) over its first safety_check_steps steps, and brake
    #: instead when that keeps more clearance (later conflicts are left to the next re-plans)
    safety_check: bool = True
    safety_check_steps: int = 5
    stale_after_s: float = TIMING.stale_after_s  #: a neighbour prediction older than this is held still [s]
    right_hand_rad: float = 0.3  #: symmetry breaker: rotation of the constraint normal [rad]
    #: "first": all constraints at the first conflict step k_C (paper eqs. (36)–(37));
    #: "urgent" (default): each conflicting neighbour at its first real violation, else at its
    #: predicted closest approach (see the module docstring); "closest", "each",
    #: "first+closest", "all": variants for comparison
    conflict_steps: str = "urgent"
    solver: str = "dense"  #: PIQP backend: "dense" or "sparse"
    qp_mode: str = "update"  #: "update" (fixed slots, setup once) or "rebuild" (setup each step)
    max_iter: int = 60  #: PIQP iteration limit
    #: first try the last step's active set of the same QP layout (core.active_set): when its
    #: KKT conditions hold, that is the QP's optimum, exactly, without PIQP; else PIQP solves it
    #: (``qp_mode="update"`` only). False: PIQP every step
    hot_start: bool = True
    #: plan with this model of the autopilot's closed loop (core.autopilot; ``gcs sitl
    #: identify``): the rows, the cost and the published prediction are the *vehicle's*
    #: predicted positions and velocities, the plan only its setpoints. None: the vehicle is
    #: assumed to fly its plan exactly (the paper's double integrator)
    autopilot: AutopilotModel | None = None
    #: the setpoints carry the plan's acceleration (the model's feed-forward term)
    autopilot_accel_ff: bool = False

    def __post_init__(self) -> None:
        def need(cond: bool, msg: str) -> None:
            if not cond:
                raise ConfigError(f"DmpcConfig: {msg}")

        if isinstance(self.autopilot, Mapping):  # rebuilt from JSON (an agent's config message)
            object.__setattr__(self, "autopilot", AutopilotModel.from_dict(self.autopilot))
        need(self.autopilot is None or isinstance(self.autopilot, AutopilotModel),
             "autopilot must be an AutopilotModel (or None)")

        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, float):
                need(math.isfinite(v), f"{f.name} must be finite, got {v}")
        need(self.h_s > 0, f"h_s must be > 0 s, got {self.h_s}")
        need(self.horizon_k >= 2, f"horizon_k must be >= 2, got {self.horizon_k}")
        need(1 <= self.kappa <= self.horizon_k, f"kappa must be in 1..horizon_k, got {self.kappa}")
        need(self.q_weight > 0, "q_weight must be > 0")
        need(self.r_weight > 0, "r_weight must be > 0")
        need(self.s_weight >= 0, "s_weight must be >= 0")
        need(self.track_clip_m > 0, "track_clip_m must be > 0 m")
        need(self.r_min_m > 0, f"r_min_m must be > 0 m, got {self.r_min_m}")
        need(self.collision_margin_m >= 0, "collision_margin_m must be >= 0 m")
        need(self.detect_margin_m >= 0, "detect_margin_m must be >= 0 m")
        need(self.norm_n >= 1, "norm_n must be >= 1")
        need(self.scale_z_c > 0, "scale_z_c must be > 0")
        need(self.slack_quad_tau > 0 and self.slack_lin_sigma >= 0, "slack weights must be positive")
        need(self.accel_max_mps2 > 0, "accel_max_mps2 must be > 0")
        need(self.accel_max_z_mps2 is None or (math.isfinite(self.accel_max_z_mps2) and self.accel_max_z_mps2 > 0),
             "accel_max_z_mps2 must be > 0 (or None)")
        need(self.jerk_max_mps3 is None or self.jerk_max_mps3 > 0, "jerk_max_mps3 must be > 0 (or None)")
        need(self.unfixable_steps >= 0, "unfixable_steps must be >= 0")
        need(self.contingency_s is None or self.contingency_s > 0, "contingency_s must be > 0 (or None)")
        need(self.contingency_margin_m >= 0, "contingency_margin_m must be >= 0 m")
        need(self.frozen_time_constant_s > 0, "frozen_time_constant_s must be > 0 s")
        need(self.co_freeze_s is None or self.co_freeze_s > 0, "co_freeze_s must be > 0 (or None)")
        need(self.jerk_release_slack_m is None or self.jerk_release_slack_m >= 0,
             "jerk_release_slack_m must be >= 0 (or None)")
        need(self.vel_max_xy_mps > 0, "vel_max_xy_mps must be > 0")
        need(self.vel_max_up_mps > 0 and self.vel_max_down_mps > 0, "vertical speed bounds must be > 0")
        need(
            self.vel_polygon_sides >= 4 and self.vel_polygon_sides % 2 == 0,
            "vel_polygon_sides must be an even number >= 4",
        )
        need(len(self.workspace_min_enu_m) == 3 and len(self.workspace_max_enu_m) == 3, "workspace bounds are 3-vectors")
        need(math.isfinite(self.floor_lead_s) and self.floor_lead_s >= 0.0, "floor_lead_s must be >= 0")
        need(
            all(lo < hi for lo, hi in zip(self.workspace_min_enu_m, self.workspace_max_enu_m)),
            "workspace_min_enu_m must be below workspace_max_enu_m on every axis",
        )
        need(self.max_neighbour_slots >= 1, "max_neighbour_slots must be >= 1")
        need(self.closing_lead_s >= 0.0, "closing_lead_s must be >= 0 s")
        need(0.0 < self.collision_share <= 1.0, f"collision_share must be in (0, 1], got {self.collision_share}")
        need(self.safety_check_steps >= 1, "safety_check_steps must be >= 1")
        need(self.tube_budget_m >= 0, "tube_budget_m must be >= 0 m")
        need(self.stale_after_s > 0, "stale_after_s must be > 0 s")
        need(abs(self.right_hand_rad) < math.pi / 2, "right_hand_rad must be within ±π/2")
        need(self.solver in ("dense", "sparse"), f"solver must be 'dense' or 'sparse', got {self.solver!r}")
        need(self.qp_mode in ("update", "rebuild"), f"qp_mode must be 'update' or 'rebuild', got {self.qp_mode!r}")
        need(self.max_iter >= 5, "max_iter must be >= 5")
        need(
            self.conflict_steps in CONFLICT_STEP_MODES,
            f"conflict_steps must be one of {', '.join(CONFLICT_STEP_MODES)}, got {self.conflict_steps!r}",
        )

    @property
    def r_plan_m(self) -> float:
        """Separation the QP plans to: r_min + collision margin [m, scaled metric]."""
        return self.r_min_m + self.collision_margin_m

    @property
    def scale_m(self) -> np.ndarray:
        """Diagonal of M, eq. (35)."""
        return np.array([1.0, 1.0, self.scale_z_c])

    @property
    def safety(self) -> SafetyConfig:
        """The separation this planner keeps, as every verdict checks it."""
        return SafetyConfig(self.r_min_m, self.scale_z_c, self.norm_n)

    def run_config(self, **sections: Any) -> RunConfig:
        """The run configuration (as logged) of a run planned with this config; ``sections``
        replaces other sections (``arrival=...``, ``live=...``, ``ports=...``)."""
        return RunConfig(
            safety=self.safety,
            limits=LimitsConfig(self.accel_max_mps2, self.vel_max_xy_mps, self.vel_max_up_mps, self.vel_max_down_mps),
            timing=TimingConfig(self.h_s, self.horizon_k, self.stale_after_s),
            dmpc=dataclasses.asdict(self),
            **sections,
        )

    def accel_axes_mps2(self) -> np.ndarray:
        """|a| per axis (x, y, z) [m/s²]: ``accel_max_mps2``, and with an autopilot model never
        above what its shaper delivers vertically (WPNAV_ACCEL_Z: ArduCopter caps the vertical
        acceleration of a GUIDED target there, so a plan steeper than that is not flown)."""
        a = self.accel_max_mps2
        a_z = a if self.accel_max_z_mps2 is None else min(a, self.accel_max_z_mps2)
        if self.autopilot is None:
            return np.array([a, a, a_z])
        xy = min(a, self.autopilot.horizontal.accel_max_mps2 / math.sqrt(2.0))
        return np.array([xy, xy, min(a_z, self.autopilot.vertical.accel_max_mps2)])

    @property
    def horizon_s(self) -> float:
        """Horizon length K·h [s]."""
        return self.horizon_k * self.h_s

    def neighbour_range_m(self) -> float:
        """Distance beyond which another vehicle cannot conflict within one horizon [m]
        (two vehicles closing at full speed plus the planning radius, z scaled by c)."""
        v = max(self.vel_max_xy_mps, self.vel_max_up_mps, self.vel_max_down_mps)
        return 2.0 * v * self.horizon_s + self.r_plan_m + self.detect_margin_m


def with_collision_rows(cfg: "DmpcConfig", rows: str) -> "DmpcConfig":
    """``cfg`` with the collision-row scheme ``rows`` (:data:`COLLISION_ROWS`); ConfigError in
    one line for another name."""
    if rows == "paper":
        return dataclasses.replace(cfg, collision_share=1.0, rows_every_step=False)
    if rows == "planes":
        return dataclasses.replace(cfg, collision_share=0.5, rows_every_step=True,
                                   max_neighbour_slots=max(cfg.max_neighbour_slots, 30))
    raise ConfigError(f"collision rows must be one of {', '.join(COLLISION_ROWS)}, got {rows!r}")


def closing_run_enu_m(pos_enu_m: np.ndarray, target_enu_m: np.ndarray, target_vel_enu_mps: np.ndarray,
                      dt_s: np.ndarray, time_constant_s: float) -> np.ndarray:
    """(T, 3) [m, ENU]: a vehicle at ``pos_enu_m`` whose frozen computer's target runs on
    straight from ``target_enu_m`` at ``target_vel_enu_mps``, ``dt_s`` (T,) [s] on; it closes on
    the target with ``time_constant_s`` [s] (a position loop with velocity feed-forward)."""
    dt = np.asarray(dt_s, float)[:, None]
    return target_enu_m + target_vel_enu_mps * dt + (pos_enu_m - target_enu_m) * np.exp(-np.maximum(dt, 0.0) / time_constant_s)


@dataclass(frozen=True)
class NeighbourPrediction:
    """Another vehicle's predicted trajectory.

    ``pos_enu_m[k]`` [m; ENU] is the position at ``t0_s + k·h_s`` (k = 0..K-1) [s], ``h_s`` that of
    the sender's planner (the receiver's is assumed when None); ``vel_enu_mps`` optional.
    ``tube_m`` [m, scaled metric]: how far the vehicle may be from these positions (its measured
    tracking error, grown while it is silent; see :mod:`core.tick`).
    """

    vehicle_id: int
    t0_s: float
    pos_enu_m: np.ndarray
    vel_enu_mps: np.ndarray | None = None
    h_s: float | None = None
    tube_m: float = 0.0
    #: [m, scaled metric] added to this neighbour's planning and safety radius beyond the tube
    #: budget: how far it may have strayed while it was not heard from (core.tick.quiet_tube_m)
    quiet_m: float = 0.0
    #: constrained at every horizon step it conflicts at, not at one: a stale neighbour's
    #: moving obstacles (core.tick.neighbour_views), which may run fast and off any plan, so
    #: that the plan cannot slip between two sampled steps of one row
    every_step: bool = False
    #: also kept off its contingency, where it goes if its computer froze now (on from its
    #: sample 0 at its velocity: ArduCopter runs the last GUIDED target on), over the planner's
    #: ``contingency_s``: a neighbour heard on time (core.tick.neighbour_views)
    contingency: bool = False
    #: its agent runs in this vehicle's agent process (an agent host), so one stall stops both
    #: computers: neither would turn away, both targets run on straight. Kept apart along both
    #: straight runs too (``DmpcConfig.co_freeze_s``)
    co_frozen: bool = False
    #: the setpoint its autopilot tracked at ``t0_s`` (position [m], velocity [m/s], ENU), when
    #: its samples are the vehicle's predicted flight (it plans with an autopilot model): a
    #: frozen computer's target runs on from there, and the vehicle closes on it
    #: (``DmpcConfig.frozen_time_constant_s``); None: on from sample 0 at its velocity
    setpoint: tuple[np.ndarray, np.ndarray] | None = None

    def frozen_line(self, times_s: np.ndarray, time_constant_s: float) -> np.ndarray:
        """(T, 3) [m, ENU]: where it is at ``times_s`` [s] if its computer froze at ``t0_s`` and its
        target ran on straight: on from sample 0 at its velocity, or with a :attr:`setpoint` the
        setpoint's run, the vehicle closing on it with ``time_constant_s`` [s]."""
        dt = np.asarray(times_s, float) - self.t0_s
        p0 = self.pos_enu_m[0]
        if self.setpoint is None:
            v0 = np.zeros(3) if self.vel_enu_mps is None else np.asarray(self.vel_enu_mps, float)[0]
            return p0 + v0 * dt[:, None]
        return closing_run_enu_m(p0, *self.setpoint, dt, time_constant_s)

    def __post_init__(self) -> None:
        pos = np.asarray(self.pos_enu_m, dtype=float)
        if pos.ndim != 2 or pos.shape[1] != 3 or pos.shape[0] < 1:
            raise ConfigError(f"NeighbourPrediction {self.vehicle_id}: pos_enu_m must be (K, 3), got {pos.shape}")
        object.__setattr__(self, "pos_enu_m", pos)
        if not (math.isfinite(self.tube_m) and self.tube_m >= 0):
            raise ConfigError(f"NeighbourPrediction {self.vehicle_id}: tube_m must be finite and >= 0, got {self.tube_m}")
        if self.vel_enu_mps is not None:
            vel = np.asarray(self.vel_enu_mps, dtype=float)
            if vel.shape != pos.shape:
                raise ConfigError(f"NeighbourPrediction {self.vehicle_id}: vel_enu_mps shape {vel.shape} != {pos.shape}")
            object.__setattr__(self, "vel_enu_mps", vel)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (lists of floats)."""
        return {
            "vehicle_id": int(self.vehicle_id),
            "t0_s": float(self.t0_s),
            "h_s": None if self.h_s is None else float(self.h_s),
            "pos_enu_m": self.pos_enu_m.tolist(),
            "vel_enu_mps": None if self.vel_enu_mps is None else self.vel_enu_mps.tolist(),
            "tube_m": float(self.tube_m),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "NeighbourPrediction":
        """Inverse of :meth:`to_dict`."""
        vel = d.get("vel_enu_mps")
        return cls(
            vehicle_id=int(d["vehicle_id"]),
            t0_s=float(d["t0_s"]),
            pos_enu_m=np.asarray(d["pos_enu_m"], dtype=float),
            vel_enu_mps=None if vel is None else np.asarray(vel, dtype=float),
            h_s=None if d.get("h_s") is None else float(d["h_s"]),
            tube_m=float(d.get("tube_m", 0.0)),
        )


@dataclass(frozen=True)
class MpcStep:
    """Result of one planner step.

    ``accel_enu_mps2[0]`` [m/s²; ENU] is the input to apply now (at ``t_s``); ``pred_pos_enu_m[k]``
    / ``pred_vel_enu_mps[k]`` [m; m/s; ENU] are the predicted state at ``t0_s + k·h_s``,
    ``t0_s = t_s + h_s`` [s]. ``status`` is "solved", "fallback-shift" or "fallback-brake".
    Times in [ms]. ``active_constraints`` are the neighbour ids constrained at ``conflict_step``
    (0-based horizon index, -1 when none), ``slack`` their ε_ij [m] (≤ 0).
    """

    vehicle_id: int
    status: str
    t_s: float
    t0_s: float
    h_s: float
    accel_enu_mps2: np.ndarray
    pred_pos_enu_m: np.ndarray
    pred_vel_enu_mps: np.ndarray
    solve_ms: float
    build_ms: float
    iterations: int
    active_constraints: tuple[int, ...] = ()
    slack: tuple[float, ...] = ()
    conflict_step: int = -1
    constraint_steps: tuple[int, ...] = ()  #: horizon index of each active constraint
    min_pred_sep_m: float = math.inf  #: smallest scaled distance to a neighbour's (resampled) prediction
    stale_neighbours: tuple[int, ...] = ()
    solver_status: str = ""
    fallback_count: int = 0  #: fallbacks so far on this planner
    #: "brake" when the safety check replaced the plan by braking to a stop (see DmpcPlanner.step)
    safety: str = ""
    #: True when this step's plan is the one planned without the jerk rows (jerk release)
    jerk_released: bool = False
    #: with an autopilot model: the plan (the setpoints) at the same times; ``pred_*`` are then
    #: the vehicle's predicted flight. None: the vehicle is predicted to fly the plan
    plan_pos_enu_m: np.ndarray | None = None
    plan_vel_enu_mps: np.ndarray | None = None

    @property
    def solved(self) -> bool:
        """True when the QP solved (no fallback)."""
        return self.status == "solved"

    @property
    def total_ms(self) -> float:
        """Build + solve time [ms]."""
        return self.build_ms + self.solve_ms

    def prediction(self) -> NeighbourPrediction:
        """This step's plan as a prediction to share with the neighbours."""
        return NeighbourPrediction(self.vehicle_id, self.t0_s, self.pred_pos_enu_m, self.pred_vel_enu_mps, self.h_s)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (arrays as nested lists, inf as None)."""
        out: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, np.ndarray):
                v = v.tolist()
            elif isinstance(v, tuple):
                v = list(v)
            elif isinstance(v, float) and not math.isfinite(v):
                v = None
            out[f.name] = v
        return out


def frozen_lines(preds: Sequence["NeighbourPrediction"], times_s: np.ndarray, time_constant_s: float) -> np.ndarray:
    """:meth:`NeighbourPrediction.frozen_line` of each of ``preds`` at ``times_s`` (T,) [s] →
    (C, T, 3) [m, ENU]; those without a setpoint in one pass (the same operations)."""
    tt = np.asarray(times_s, float)
    out = np.empty((len(preds), len(tt), 3))
    plain = [c for c, p in enumerate(preds) if p.setpoint is None]
    if plain:
        ps = [preds[c] for c in plain]
        p0 = np.array([p.pos_enu_m[0] for p in ps])  # (P, 3)
        v0 = np.array([np.zeros(3) if p.vel_enu_mps is None else p.vel_enu_mps[0] for p in ps])
        dt = tt[None, :] - np.array([p.t0_s for p in ps], float)[:, None]  # (P, T)
        lines = p0[:, None, :] + v0[:, None, :] * dt[:, :, None]
        if len(plain) == len(preds):  # no setpoints: no scatter
            return lines
        out[plain] = lines
    for c, p in enumerate(preds):
        if p.setpoint is not None:
            out[c] = p.frozen_line(tt, time_constant_s)
    return out


def resample_prediction(
    pred: NeighbourPrediction, times_s: np.ndarray, h_default_s: float, stale_after_s: float, now_s: float
) -> tuple[np.ndarray, bool]:
    """Positions ``(len(times_s), 3)`` [m; ENU] of ``pred`` at ``times_s`` [s] (see
    :func:`resample_batch`); returns the positions and whether the prediction was stale."""
    vel = None if pred.vel_enu_mps is None else pred.vel_enu_mps[None]
    out, stale = resample_batch(
        pred.t0_s, pred.h_s or h_default_s, pred.pos_enu_m[None], vel, times_s, stale_after_s, now_s
    )
    return out[0], stale


def resample_many(
    t0_s: np.ndarray,
    h_s: np.ndarray,
    pos_enu_m: np.ndarray,
    vel_enu_mps: np.ndarray | None,
    times_s: np.ndarray,
    stale_after_s: float,
    now_s: float,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`resample_batch` for J predictions of K samples each on grids of their own
    (``t0_s`` (J,), ``h_s`` (J,) [s]; live, every agent steps at its own instant): (J, T, 3)
    [m; ENU] at ``times_s`` (T,), and which were stale (J,). The same rule, in one pass."""
    pos = pos_enu_m
    j_n, n = pos.shape[0], pos.shape[1]
    t0 = np.asarray(t0_s, float).reshape(j_n)
    h = np.asarray(h_s, float).reshape(j_n)
    if vel_enu_mps is not None:
        v_first, v_last = vel_enu_mps[:, 0], vel_enu_mps[:, -1]
    elif n >= 2:
        v_first = (pos[:, 1] - pos[:, 0]) / h[:, None]
        v_last = (pos[:, -1] - pos[:, -2]) / h[:, None]
    else:
        v_first = v_last = np.zeros((j_n, 3))
    t_end = t0 + (n - 1) * h
    stale = t_end < now_s - stale_after_s
    tt = np.broadcast_to(np.asarray(times_s, float)[None, :], (j_n, len(times_s))).copy()
    tt[stale] = now_s - stale_after_s
    u = (tt - t0[:, None]) / h[:, None]  # (J, T)
    if n >= 2:
        i0 = np.clip(np.floor(u).astype(int), 0, n - 2)
        fr = np.clip(u - i0, 0.0, 1.0)[:, :, None]
        rows = np.arange(j_n)[:, None]
        out = pos[rows, i0] * (1.0 - fr) + pos[rows, i0 + 1] * fr
    else:
        out = np.repeat(pos[:, :1], len(times_s), axis=1)
    lo = u <= 0.0
    hi = u >= n - 1
    if lo.any():
        ext = pos[:, :1] + (tt - t0[:, None])[:, :, None] * v_first[:, None, :]
        out = np.where(lo[:, :, None], ext, out)
    if hi.any():
        ext = pos[:, -1:] + (tt - t_end[:, None])[:, :, None] * v_last[:, None, :]
        out = np.where(hi[:, :, None], ext, out)
    return out, stale


def resample_batch(
    t0_s: float,
    h_s: float,
    pos_enu_m: np.ndarray,
    vel_enu_mps: np.ndarray | None,
    times_s: np.ndarray,
    stale_after_s: float,
    now_s: float,
) -> tuple[np.ndarray, bool]:
    """Resample J predictions sharing one time grid (``pos_enu_m`` (J, K, 3), sample k at
    ``t0_s + k·h_s``) at ``times_s`` (T,) [s] → (J, T, 3) [m; ENU].

    Linear interpolation between samples; before the first / after the last sample,
    constant-velocity extension (the given velocity, else the finite difference). Predictions whose
    last sample is older than ``now_s − stale_after_s`` are *stale*: held at the position
    extrapolated to ``now_s − stale_after_s`` (extrapolating old data far ahead is worse than
    assuming the vehicle stopped)."""
    pos = pos_enu_m
    n = pos.shape[1]
    if vel_enu_mps is not None:
        v_first, v_last = vel_enu_mps[:, 0], vel_enu_mps[:, -1]
    elif n >= 2:
        v_first = (pos[:, 1] - pos[:, 0]) / h_s
        v_last = (pos[:, -1] - pos[:, -2]) / h_s
    else:
        v_first = v_last = np.zeros((pos.shape[0], 3))
    t_end = t0_s + (n - 1) * h_s
    stale = t_end < now_s - stale_after_s
    tt = np.asarray(times_s, dtype=float)
    if stale:
        tt = np.full_like(tt, now_s - stale_after_s)
    u = (tt - t0_s) / h_s
    r = np.round(u)
    if len(u) and (np.abs(u - r) < 1e-9).all():
        # fast path (the offline simulator, and any receiver on the sender's grid): whole-sample
        # shift, no interpolation
        idx = r.astype(int)
        t_n = len(idx)
        i0 = int(idx[0])
        if int(idx[-1]) - i0 == t_n - 1 and (t_n < 2 or (idx[1:] - idx[:-1] == 1).all()):
            # consecutive samples (a horizon's times): slices, the same values
            nb = min(max(-i0, 0), t_n)  # before the first sample
            na = min(max(i0 + t_n - n, 0), t_n - nb)  # after the last
            if nb == 0 and na == 0:
                return pos[:, i0 : i0 + t_n].copy(), bool(stale)
            out = np.empty((pos.shape[0], t_n, 3))
            if t_n - na > nb:
                out[:, nb : t_n - na] = pos[:, i0 + nb : i0 + t_n - na]
            if na:
                out[:, t_n - na :] = pos[:, -1:] + ((idx[t_n - na :] - (n - 1)) * h_s)[None, :, None] * v_last[:, None, :]
            if nb:
                out[:, :nb] = pos[:, :1] + (idx[:nb] * h_s)[None, :, None] * v_first[:, None, :]
            return out, bool(stale)
        inside = (idx >= 0) & (idx <= n - 1)
        out = np.empty((pos.shape[0], len(tt), 3))
        if inside.all():
            return pos[:, idx], bool(stale)
        if inside.any():
            out[:, inside] = pos[:, idx[inside]]
        after = idx > n - 1
        if after.any():
            out[:, after] = pos[:, -1:] + ((idx[after] - (n - 1)) * h_s)[None, :, None] * v_last[:, None, :]
        before = idx < 0
        if before.any():
            out[:, before] = pos[:, :1] + (idx[before] * h_s)[None, :, None] * v_first[:, None, :]
        return out, bool(stale)
    out = np.empty((pos.shape[0], len(tt), 3))
    lo = u <= 0.0
    hi = u >= n - 1
    mid = ~(lo | hi)
    if lo.any():
        out[:, lo] = pos[:, :1] + (tt[lo] - t0_s)[None, :, None] * v_first[:, None, :]
    if hi.any():
        out[:, hi] = pos[:, -1:] + (tt[hi] - t_end)[None, :, None] * v_last[:, None, :]
    if mid.any():
        um = u[mid]
        i0 = np.floor(um).astype(int)
        fr = (um - i0)[None, :, None]
        out[:, mid] = pos[:, i0] * (1.0 - fr) + pos[:, i0 + 1] * fr
    return out, bool(stale)


def norm3(vec: np.ndarray) -> float:
    """Euclidean length of a 1-D float vector: ``np.linalg.norm``'s own arithmetic (√(v·v)),
    without its overhead (a third of its time on a 3-vector)."""
    return math.sqrt(vec.dot(vec))


def stack_rows(first: np.ndarray, rest: np.ndarray) -> np.ndarray:
    """``np.vstack([first, rest])`` for a row ``first`` (D,) and rows ``rest`` (N, D) → (N+1, D)."""
    out = np.empty((rest.shape[0] + 1, rest.shape[1]))
    out[0] = first
    out[1:] = rest
    return out


def scaled_norm(delta: np.ndarray, scale: np.ndarray, n: int) -> np.ndarray:
    """``||M⁻¹ Δ||_n`` over the last axis (eq. 34) [m, scaled metric]."""
    if n == 2:  # |w|² = w²: no abs, squared in place (IEEE-identical to the general form)
        w = delta / scale
        w *= w
        return np.sqrt(w.sum(axis=-1))
    w = np.abs(delta / scale)
    return np.sum(w**n, axis=-1) ** (1.0 / n)


def brake_is_safer(dist_plan_m: np.ndarray, dist_brake_m: np.ndarray, r_safe_m: np.ndarray, r_min_m: float) -> bool:
    """The safety check's choice: whether braking replaces the plan. ``dist_*_m`` (J, k):
    scaled distance to each neighbour at each checked step along the plan and along the brake;
    ``r_safe_m`` (J,): the radius each must keep (r_min + tubes) [m]. r_min comes first: a plan
    inside r_min is braked when the brake comes less far inside; otherwise a plan inside r_safe
    is braked when the brake keeps more clearance to r_safe and keeps r_min."""
    hard = float(dist_plan_m.min()) - r_min_m
    hard_b = float(dist_brake_m.min()) - r_min_m
    if hard < 0.0:
        return hard_b > hard
    clear = float((dist_plan_m - r_safe_m[:, None]).min())
    clear_b = float((dist_brake_m - r_safe_m[:, None]).min())
    return clear < 0.0 and clear_b > clear and hard_b >= 0.0


def constraint_normal(rel_enu_m: np.ndarray, scale: np.ndarray, n: int, right_hand_rad: float) -> np.ndarray:
    """Gradient g of ``f(d) = ||M⁻¹(d − d_j)||_n`` at ``d − d_j = rel_enu_m`` (eq. 38), its
    horizontal part rotated counter-clockwise by ``right_hand_rad`` (symmetry breaker).

    ``g·rel`` = f(rel) for the unrotated gradient (Euler, f is 1-homogeneous)."""
    w = rel_enu_m / scale
    f = float(scaled_norm(rel_enu_m, scale, n))
    if f <= 1e-9:
        raise ValueError("zero relative position")
    g = (f ** (1 - n)) * np.sign(w) * np.abs(w) ** (n - 1) / scale
    if right_hand_rad:
        c, s = math.cos(right_hand_rad), math.sin(right_hand_rad)
        gx, gy = g[0], g[1]
        g = np.array([c * gx - s * gy, s * gx + c * gy, g[2]])
    return g


def constraint_normals(rel_enu_m: np.ndarray, scale: np.ndarray, n: int, right_hand_rad: float) -> np.ndarray:
    """:func:`constraint_normal` for a stack of relative positions (C, 3) → (C, 3)."""
    w = rel_enu_m / scale
    f = scaled_norm(rel_enu_m, scale, n)[:, None]
    if n == 2:
        g = w / f / scale
    else:
        g = (f ** (1 - n)) * np.sign(w) * np.abs(w) ** (n - 1) / scale
    if right_hand_rad:
        c, s = math.cos(right_hand_rad), math.sin(right_hand_rad)
        gx, gy = g[:, 0], g[:, 1]
        out = np.empty_like(g)
        out[:, 0] = c * gx - s * gy
        out[:, 1] = s * gx + c * gy
        out[:, 2] = g[:, 2]
        g = out
    return g


class DmpcPlanner:
    """One vehicle's DMPC planner (holds only its own state).

    Call :meth:`step` every ``config.h_s``; apply ``result.accel_enu_mps2[0]`` (or track
    ``pred_pos_enu_m[0]``/``pred_vel_enu_mps[0]`` as setpoints) and share ``result.prediction()``.
    """

    _k_h: np.ndarray
    _k_h_of: tuple[float, int] | None = None  # (h_s, horizon_k) that _k_h was made for

    def __init__(self, vehicle_id: int, config: DmpcConfig | None = None) -> None:
        self.vehicle_id = int(vehicle_id)
        config = config or DmpcConfig()
        #: the vehicle's own acceleration and jerk bounds [m/s², m/s³]: its brakes use them
        #: whatever a slowed fleet plans with (:meth:`reconfigure`)
        self.brake_limits: tuple[float, float | None, float | None] = (config.accel_max_mps2, config.jerk_max_mps3,
                                                                       config.accel_max_z_mps2)
        self.reconfigure(config)
        self._last: MpcStep | None = None
        self._u_last = np.zeros(3)
        self._u_before = np.zeros(3)  # the input applied before the last step's (rebrake)
        #: with an autopilot model: the closed-loop state (21,) the last plan starts from
        self.closed_loop_z0: np.ndarray | None = None
        self.fallback_count = 0
        self.safety_brakes = 0
        self.hot_starts = 0  #: QPs solved on the last active set, without PIQP (core.active_set)
        self.steps = 0

    def reconfigure(self, config: DmpcConfig) -> None:
        """Plan with ``config`` from now on (e.g. a leg's speed bound); the last plan, input and
        counters are kept."""
        self.config = config
        self._pm: PredictionMatrices = _cached_prediction(config)
        #: the plan's own (double-integrator) matrices: the setpoints, with an autopilot model
        self._pm_plan: PredictionMatrices = _cached_prediction(config, plan=True)
        self._qp = _QpTemplate.get(config)
        # the same QP without the jerk rows, for the jerk release (None: no release)
        self._qp_free = (None if config.jerk_max_mps3 is None or config.jerk_release_slack_m is None
                         else _QpTemplate.get(dataclasses.replace(config, jerk_max_mps3=None)))
        # brakes (safety check, fallback, rebrake) at the vehicle's own bounds: a fleet slowed
        # to s plans with a·s² and j·s³ (core.tick.dilated_config), 0.18 m/s² at s = 0.27, and a
        # vehicle still at 2 m/s then had no brake that could stop it short of a neighbour
        # 3.2 m ahead (40 vehicles --force with a hog: 1.55 m)
        a_b, j_b, az_b = self.brake_limits
        self._qp_brake = (self._qp if (a_b, j_b, az_b) == (config.accel_max_mps2, config.jerk_max_mps3, config.accel_max_z_mps2)
                          else _QpTemplate.get(dataclasses.replace(config, accel_max_mps2=a_b, jerk_max_mps3=j_b,
                                                                   accel_max_z_mps2=az_b)))
        self._solvers: dict[Any, Any] = {}  # one PIQP instance per layout (update mode)
        self._active: dict[Any, tuple[np.ndarray, np.ndarray]] = {}  # last active set per layout
        if config.hot_start:
            prepare_active_set()

    @property
    def last_step(self) -> MpcStep | None:
        """The previous step's result (None before the first step)."""
        return self._last

    def reset(self) -> None:
        """Forget the previous plan and input (e.g. after a vehicle was repositioned)."""
        self._last = None
        self._u_last = np.zeros(3)
        self._u_before = np.zeros(3)

    def step(
        self,
        t_s: float,
        pos_enu_m: Sequence[float] | np.ndarray,
        vel_enu_mps: Sequence[float] | np.ndarray,
        goal_enu_m: Sequence[float] | np.ndarray,
        neighbours: Sequence[NeighbourPrediction] = (),
        own_tube_m: float = 0.0,
        autopilot_state: np.ndarray | None = None,
    ) -> MpcStep:
        """Plan from the measured state at time ``t_s`` [s] towards ``goal_enu_m`` [m; ENU].

        ``own_tube_m`` [m, scaled]: this vehicle's tracking-error tube; each neighbour j is kept
        at ``r_plan + max(0, own_tube_m + j.tube_m − tube_budget_m)`` (detection likewise).

        With an autopilot model (``config.autopilot``), ``pos/vel`` are where the plan (the
        setpoints) starts and ``autopilot_state`` (15,) is the rest of the closed-loop state
        (core.dmpc_model: the shaper's desired position and velocity, the vehicle's position,
        velocity and acceleration [ENU]; None: the vehicle at rest on its plan's start).

        Never raises on solver trouble (falls back); raises ConfigError on malformed input
        (non-finite state or goal)."""
        t_start = time.perf_counter()
        cfg, pm, qp = self.config, self._pm, self._qp
        kn = cfg.horizon_k
        p0 = np.asarray(pos_enu_m, dtype=float).reshape(3)
        v0 = np.asarray(vel_enu_mps, dtype=float).reshape(3)
        goal = np.asarray(goal_enu_m, dtype=float).reshape(3)
        x0 = np.concatenate([p0, v0])
        if not (np.isfinite(x0).all() and np.isfinite(goal).all()):
            raise ConfigError(f"vehicle {self.vehicle_id}: non-finite state or goal")
        if cfg.autopilot is not None:
            x0 = self._closed_loop_x0(p0, v0, autopilot_state)
            p_veh = x0[Z_POS]
        else:
            p_veh = p0
        if self._k_h_of != (cfg.h_s, kn):  # the horizon's times after now [s], made once a config
            self._k_h, self._k_h_of = cfg.h_s * np.arange(1, kn + 1), (cfg.h_s, kn)
        times = t_s + self._k_h

        # own previous prediction on this grid (eq. (34) uses d_i[k | k_t - 1])
        prev = self._last
        if prev is not None and abs(prev.t0_s - t_s) < 1e-9 and prev.h_s == cfg.h_s:  # on time: shift by one
            own_prev = np.empty((kn, 3))
            own_prev[:-1] = prev.pred_pos_enu_m[1:]
            own_prev[-1] = prev.pred_pos_enu_m[-1] + cfg.h_s * prev.pred_vel_enu_mps[-1]
        elif prev is not None:
            own_prev, _ = resample_prediction(prev.prediction(), times, cfg.h_s, math.inf, t_s)
        else:
            own_prev = p_veh + np.outer(times - t_s, v0)

        # neighbours on this grid; conflicts, eq. (36)
        scale = cfg.scale_m
        stale_ids: list[int] = []
        nb_ids: list[int] = []
        nb_every: list[bool] = []
        nb_tube: list[float] = []
        nb_quiet: list[float] = []
        nb_first: list[NeighbourPrediction] = []  # in the order of nb_ids
        nb_pos: list[np.ndarray] = []
        # batch the neighbours into one resample: those that share a time grid (offline: all of
        # them) by a whole-sample shift, the others (live: each agent steps at its own instant)
        # together on grids of their own
        groups: dict[tuple[float, float, int, bool], list[NeighbourPrediction]] = {}
        for nb in neighbours:
            if nb.vehicle_id == self.vehicle_id:
                continue
            key = (float(nb.t0_s), float(nb.h_s or cfg.h_s), nb.pos_enu_m.shape[0], nb.vel_enu_mps is not None)
            groups.setdefault(key, []).append(nb)
        loose: dict[tuple[int, bool], list[NeighbourPrediction]] = {}
        for (g_t0, g_h, g_k, has_vel), members in groups.items():
            if len(members) == 1 and len(groups) > 1:
                loose.setdefault((g_k, has_vel), []).append(members[0])
                continue
            pos_b = np.array([m.pos_enu_m for m in members])  # (np.stack's values, a third of its cost)
            vel_b = np.array([m.vel_enu_mps for m in members]) if has_vel else None
            pj, stale = resample_batch(g_t0, g_h, pos_b, vel_b, times, cfg.stale_after_s, t_s)
            ids = [m.vehicle_id for m in members]
            nb_tube.extend(m.tube_m for m in members)
            nb_quiet.extend(m.quiet_m for m in members)
            nb_every.extend(m.every_step for m in members)
            nb_first.extend(members)
            if stale:
                stale_ids.extend(ids)
            nb_ids.extend(ids)
            nb_pos.append(pj)
        for (_, has_vel), members in loose.items():
            pos_b = np.array([m.pos_enu_m for m in members])
            vel_b = np.array([m.vel_enu_mps for m in members]) if has_vel else None
            pj, stale_b = resample_many(np.array([m.t0_s for m in members]),
                                        np.array([float(m.h_s or cfg.h_s) for m in members]),
                                        pos_b, vel_b, times, cfg.stale_after_s, t_s)
            ids = [m.vehicle_id for m in members]
            nb_tube.extend(m.tube_m for m in members)
            nb_quiet.extend(m.quiet_m for m in members)
            nb_every.extend(m.every_step for m in members)
            nb_first.extend(members)
            stale_ids.extend(i for i, st in zip(ids, stale_b) if st)
            nb_ids.extend(ids)
            nb_pos.append(pj)
        act_ids: list[int] = []
        act_steps: list[int] = []
        rows_g: list[np.ndarray] = []
        rows_lo: list[float] = []
        k_c = -1
        min_sep = math.inf
        nbp_all: np.ndarray | None = None
        r_safe = np.zeros(0)
        if nb_pos:
            nbp = np.concatenate(nb_pos) if len(nb_pos) > 1 else nb_pos[0]  # (J, K, 3)
            nbp_all = nbp
            # what separation must really hold (the safety check below): r_min, widened by the
            # tubes beyond the budget, no chord or planning margin
            widen = np.maximum(0.0, float(own_tube_m) + np.asarray(nb_tube) - cfg.tube_budget_m) + np.asarray(nb_quiet)
            r_safe = cfg.r_min_m + widen
            theta = scaled_norm(own_prev[None, :, :] - nbp, scale, cfg.norm_n)  # (J, K)
            min_sep = float(theta.min())
            # per-neighbour planning radius: r_plan widened by the tubes beyond the budget
            r_j = cfg.r_plan_m + widen
            n_real = len(nb_ids)
            cont = [j for j, m in enumerate(nb_first) if m.contingency and m.vel_enu_mps is not None]
            if cfg.contingency_s is not None and cont:
                # contingencies: each on from its sample 0 at its velocity (or after its setpoint's
                # run, NeighbourPrediction.frozen_line), over contingency_s only
                tc = cfg.frozen_time_constant_s
                line = frozen_lines([nb_first[j] for j in cont], times, tc)  # (C, K, 3)
                th_c = scaled_norm(own_prev[None, :, :] - line, scale, cfg.norm_n)
                th_c[:, max(1, min(kn, int(math.ceil(cfg.contingency_s / cfg.h_s - 1e-9)))):] = np.inf
                nbp = np.concatenate([nbp, line])
                theta = np.concatenate([theta, th_c])
                r_j = np.concatenate([r_j, r_j[cont] - cfg.collision_margin_m + cfg.contingency_margin_m])
                nb_ids = nb_ids + [CONTINGENCY_ID_BASE + nb_ids[j] for j in cont]
                nb_every = nb_every + [False] * len(cont)
            conflict = theta < (r_j + cfg.detect_margin_m)[:, None]
            if conflict.any():
                k_c = int(np.argmax(conflict.any(axis=0)))
                if cfg.conflict_steps == "first":  # paper: all constraints at the first conflict step
                    cands = np.nonzero(conflict[:, k_c])[0]
                    ks = np.full(len(cands), k_c)
                    order = np.argsort(theta[cands, k_c], kind="stable")
                elif cfg.conflict_steps == "each":  # every conflicting neighbour at its own first step
                    cands = np.nonzero(conflict.any(axis=1))[0]
                    ks = np.argmax(conflict[cands], axis=1)
                    order = np.lexsort((theta[cands, ks], ks))
                elif cfg.conflict_steps == "closest":  # ... at its predicted closest approach
                    cands = np.nonzero(conflict.any(axis=1))[0]
                    ks = np.argmin(theta[cands], axis=1)
                    order = np.argsort(theta[cands, ks], kind="stable")  # slots to the closest first
                elif cfg.conflict_steps == "urgent":  # first real violation, else closest approach
                    cands = np.nonzero(conflict.any(axis=1))[0]
                    viol = theta[cands] < r_j[cands, None]
                    k_near = np.argmin(theta[cands], axis=1)
                    ks = np.where(viol.any(axis=1), np.argmax(viol, axis=1), k_near)
                    order = np.argsort(theta[cands, ks], kind="stable")
                    every = np.asarray(nb_every, bool)[cands]
                    # violated already at the first steps (a tube grew, a neighbour turned in):
                    # that row cannot be kept and says nothing of later steps, so a second row
                    # at the closest approach among the steps the inputs can move keeps the plan
                    # from closing in further, and opens the gap there (every_step ones get a
                    # row there anyway). Also when the prediction already parts (closest at step
                    # 0): two vehicles that did not follow their parting plans kept closing at
                    # 0.7 m/s, each with one row at step 0 only, to 1.52 m
                    u0 = min(max(cfg.unfixable_steps, 1), kn - 1)
                    k_late = u0 + np.argmin(theta[cands, u0:], axis=1)
                    late_viol = theta[cands, k_late] < r_j[cands]
                    two = viol.any(axis=1) & (ks < cfg.unfixable_steps) & late_viol & ~every
                    c_two, k_two = cands[two], k_late[two]
                    if every.any():
                        # a stale neighbour's moving obstacles: a row at every further violating
                        # step too (after every neighbour's first row, closest first)
                        xc, xk = np.nonzero(viol & every[:, None])
                        keep_x = xk != ks[xc]
                        xc, xk = cands[xc[keep_x]], xk[keep_x]
                        if xc.size:
                            n1 = len(cands)
                            cands = np.concatenate([cands, xc])
                            ks = np.concatenate([ks, xk])
                            order = np.concatenate([order, n1 + np.argsort(theta[xc, xk], kind="stable")])
                    if c_two.size:
                        n1 = len(cands)
                        cands = np.concatenate([cands, c_two])
                        ks = np.concatenate([ks, k_two])
                        order = np.concatenate([order, n1 + np.argsort(theta[c_two, k_two], kind="stable")])
                elif cfg.conflict_steps == "all":  # every conflicting (neighbour, step) pair
                    cands, ks = np.nonzero(conflict)
                    order = np.lexsort((theta[cands, ks], ks))
                else:  # "first+closest": both (two rows when they differ)
                    c1 = np.nonzero(conflict.any(axis=1))[0]
                    k1 = np.argmax(conflict[c1], axis=1)
                    k2 = np.argmin(theta[c1], axis=1)
                    two = k2 != k1
                    cands = np.concatenate([c1, c1[two]])
                    ks = np.concatenate([k1, k2[two]])
                    order = np.lexsort((theta[cands, ks], ks))
                if cfg.rows_every_step and cfg.conflict_steps != "all":
                    # every further conflicting step of each neighbour too, after the mode's
                    # rows, closest first: the plan is kept clear of it along the horizon, not
                    # at one step (with collision_share, the plane at each step)
                    rest = conflict.copy()
                    rest[cands, ks] = False
                    xc, xk = np.nonzero(rest)
                    if xc.size:
                        n1 = len(cands)
                        cands = np.concatenate([cands, xc])
                        ks = np.concatenate([ks, xk])
                        order = np.concatenate([order, n1 + np.argsort(theta[xc, xk], kind="stable")])
                if len(nb_ids) > n_real:  # contingency rows only after every other row
                    order = np.concatenate([order[cands[order] < n_real], order[cands[order] >= n_real]])
                keep = order[: cfg.max_neighbour_slots]
                jj, kk = cands[keep], ks[keep]
                rel = own_prev[kk] - nbp[jj, kk]  # (C, 3) own − neighbour at the constraint step
                for c in np.nonzero(theta[jj, kk] <= 1e-6)[0]:  # own plan on top of theirs
                    rel[c] = p_veh - nbp[jj[c], 0]  # use the current offset
                    if scaled_norm(rel[c], scale, cfg.norm_n) <= 1e-6:
                        ang = 2.399963 * (self.vehicle_id + 1)  # golden angle: distinct per id
                        rel[c] = np.array([math.cos(ang), math.sin(ang), 0.0])
                g = constraint_normals(rel, scale, cfg.norm_n, cfg.right_hand_rad)  # (C, 3)
                # g·(Λ_k U + A0_k x0 − d_j) − ε ≥ r_plan   (eq. (45), homogeneous form)
                lam_k = pm.lam.reshape(kn, 3, -1)[kk]  # (C, 3, 3K)
                free_k = (pm.a0 @ x0).reshape(kn, 3)[kk]  # (C, 3)
                d_nb = nbp[jj, kk]  # (C, 3) the neighbour at each row's step
                own_k = own_prev[kk]  # (C, 3) this vehicle's previous plan there
                if cfg.closing_lead_s > 0.0 and kn >= 2:
                    # closing at the row's step (previous plans, by differences): lead the gap
                    k1 = np.minimum(kk + 1, kn - 1)
                    k0 = k1 - 1
                    v_nb_k = (nbp[jj, k1] - nbp[jj, k0]) / cfg.h_s  # (C, 3)
                    v_own_k = (own_prev[k1] - own_prev[k0]) / cfg.h_s
                    closing = np.einsum("cd,cd->c", g, v_own_k - v_nb_k) < 0.0
                    if closing.any():
                        w = np.where(closing, cfg.closing_lead_s, 0.0)  # (C,) [s]
                        lam_k = lam_k + w[:, None, None] * pm.lam_v.reshape(kn, 3, -1)[kk]
                        free_k = free_k + w[:, None] * (pm.b0 @ x0).reshape(kn, 3)[kk]
                        d_nb = d_nb + w[:, None] * v_nb_k
                        own_k = own_k + w[:, None] * v_own_k
                r_row = r_j[jj]
                if cfg.collision_share < 1.0:
                    # a neighbour heard on time plans too: this vehicle keeps its share of the
                    # gap, from the point that parts the previous plans (led as the row is)
                    jr = np.minimum(jj, n_real - 1)  # contingency lines (jj >= n_real) never plan
                    coop = (jj < n_real) & ~np.asarray(nb_every, bool)[jr] & (np.asarray(nb_quiet)[jr] == 0.0)
                    s_c = np.where(coop, cfg.collision_share, 1.0)  # (C,)
                    d_nb = d_nb + (1.0 - s_c)[:, None] * (own_k - d_nb)
                    r_row = s_c * r_row
                rows_g = list(np.einsum("cd,cdn->cn", g, lam_k))
                rows_lo = list(r_row + np.einsum("cd,cd->c", g, d_nb - free_k))
                act_ids = [int(nb_ids[j]) for j in jj]
                act_steps = [int(k) for k in kk]
            mutual = [j for j in range(n_real) if nb_first[j].co_frozen]
            if cfg.co_freeze_s is not None and mutual and len(rows_g) < cfg.max_neighbour_slots and kn >= 2:
                # both computers stall now: own target on from step 1 at its velocity, the
                # neighbour's from its sample there at its velocity; a row at the closer of the
                # run's half and end (the lines may cross in between)
                # (with an autopilot model the vehicle runs on after its plan's target, closing
                # on it; a neighbour that publishes its setpoint likewise: frozen_line)
                mj = np.asarray(mutual)
                taus = np.array([0.5, 1.0]) * cfg.co_freeze_s
                tc = cfg.frozen_time_constant_s
                decay = np.exp(-taus / tc)  # (2,)
                t_run = times[0] + taus
                own_t = own_prev[0]
                v_own = (own_prev[1] - own_prev[0]) / cfg.h_s
                if (cfg.autopilot is not None and prev is not None and prev.plan_pos_enu_m is not None
                        and abs(prev.t0_s + cfg.h_s - times[0]) < 1e-9 and prev.h_s == cfg.h_s and kn >= 2):
                    own_t, v_own = prev.plan_pos_enu_m[1], prev.plan_vel_enu_mps[1]  # type: ignore[index]
                own_run = closing_run_enu_m(own_prev[0], own_t, v_own, taus, tc)  # (2, 3)
                q0 = nbp_all[mj, 0]
                w0 = (nbp_all[mj, 1] - nbp_all[mj, 0]) / cfg.h_s
                nb_run = q0[:, None, :] + taus[None, :, None] * w0[:, None, :]  # (M, 2, 3)
                for m, j in enumerate(mj):
                    if nb_first[j].setpoint is not None:
                        nb_run[m] = nb_first[j].frozen_line(t_run, tc)
                rel_t = own_run[None, :, :] - nb_run  # (M, 2, 3)
                th_t = scaled_norm(rel_t, scale, cfg.norm_n)  # (M, 2)
                pick = np.argmin(th_t, axis=1)
                th_m = th_t[np.arange(len(mj)), pick]
                # never more than they are apart now: two agents flying side by side closer
                # than r_c (a dense formation, a grown tube) are asked not to close in, not to
                # part at once, which no step can do and whose slack pulled the plans off their
                # real rows (50 vehicles grid -> O: 1.29 / 1.25 m between two such agents)
                th_now = theta[mj, 0]  # apart now (step 1 of the previous plan)
                r_c = np.minimum(cfg.r_min_m + widen[mj] + cfg.contingency_margin_m, th_now)
                hit = np.nonzero((th_m < r_c + cfg.detect_margin_m) & (th_m < th_now))[0]
                if hit.size:
                    hit = hit[np.argsort(th_m[hit], kind="stable")][: cfg.max_neighbour_slots - len(rows_g)]
                    tau_h = taus[pick[hit]]
                    e_h = decay[pick[hit]][:, None, None]
                    rel = rel_t[hit, pick[hit]]
                    for c in np.nonzero(th_m[hit] <= 1e-6)[0]:
                        ang = 2.399963 * (self.vehicle_id + 1)
                        rel[c] = np.array([math.cos(ang), math.sin(ang), 0.0])
                    g = constraint_normals(rel, scale, cfg.norm_n, cfg.right_hand_rad)  # (C, 3)
                    # step 1's position and velocity rows: x = Λ U + A0 x0, v = Λv U + B0 x0
                    if cfg.autopilot is None:
                        lam_c = pm.lam[None, :3] + tau_h[:, None, None] * pm.lam_v[None, :3]  # (C, 3, 3K)
                        free_c = (pm.a0[:3] @ x0)[None] + tau_h[:, None] * (pm.b0[:3] @ x0)[None]  # (C, 3)
                    else:  # the plan's target run on from step 1, the vehicle (pm) closing on it
                        pp = self._pm_plan
                        lam_c = ((1.0 - e_h) * pp.lam[None, :3] + tau_h[:, None, None] * pp.lam_v[None, :3]
                                 + e_h * pm.lam[None, :3])
                        free_c = ((1.0 - e_h[:, :, 0]) * (pp.a0[:3] @ x0[:6])[None]
                                  + tau_h[:, None] * (pp.b0[:3] @ x0[:6])[None] + e_h[:, :, 0] * (pm.a0[:3] @ x0)[None])
                    d_c = nb_run[hit, pick[hit]]
                    rows_g = list(rows_g) + list(np.einsum("cd,cdn->cn", g, lam_c))
                    rows_lo = list(rows_lo) + list(r_c[hit] + np.einsum("cd,cd->c", g, d_c - free_c))
                    act_ids = act_ids + [CO_FREEZE_ID_BASE + int(nb_ids[mj[h]]) for h in hit]
                    act_steps = act_steps + [0] * len(hit)

        # tracking goal, clipped for conditioning (the plan is speed-limited anyway)
        dgoal = goal - p0
        dist = norm3(dgoal)
        goal_t = goal if dist <= cfg.track_clip_m else p0 + dgoal * (cfg.track_clip_m / dist)

        c_u = qp.linear_cost(pm, x0, goal_t, self._u_last)
        h_l, h_u, box_axes = qp.bounds(pm, x0, self._u_last)
        build_ms = (time.perf_counter() - t_start) * 1e3

        status, u, slack, iters, solver_status, solve_ms = self._solve(qp, c_u, h_l, h_u, box_axes, rows_g, rows_lo)
        if status != "solved" and any(box_axes):
            # a vehicle that can no longer stop before the box (the floor) made the QP
            # infeasible, and the fallback shifted its last plan on through it (real SITL, 13
            # vehicles at 4 m: three shifted plans at 1.6-1.9 m/s down, the copter to 0.83 m
            # above the ground): again with the box relaxed to braking at once where that brake
            # crosses it
            r_hl, r_hu, r_axes = qp.bounds(pm, x0, self._u_last, relax_box=True)
            r_status, r_u, r_slack, r_iters, r_name, r_ms = self._solve(qp, c_u, r_hl, r_hu, r_axes, rows_g, rows_lo)
            solve_ms += r_ms
            if r_status == "solved":
                status, u, slack, iters, solver_status = r_status, r_u, r_slack, r_iters, r_name
        released = False
        free = self._qp_free
        if free is not None and rows_g and (status != "solved" or float(slack.min(initial=0.0)) < -cfg.jerk_release_slack_m):
            # jerk release: the jerk-limited plan cannot swerve in time; plan as the paper's
            # planner does and take that plan when it keeps more clearance (less total slack:
            # a violation both plans share, at the first steps, does not decide it)
            f_hl, f_hu, f_axes = free.bounds(pm, x0, self._u_last)
            f_status, f_u, f_slack, f_iters, f_name, f_ms = self._solve(free, c_u, f_hl, f_hu, f_axes, rows_g, rows_lo)
            solve_ms += f_ms
            if f_status == "solved" and (status != "solved" or float(f_slack.sum()) > float(slack.sum())):
                status, u, slack, iters, solver_status, released = f_status, f_u, f_slack, f_iters, f_name, True
        t_after = time.perf_counter()
        if status != "solved":
            u = self._fallback_inputs(v0)
            status = "fallback-shift" if self._last is not None else "fallback-brake"
            self.fallback_count += 1
            slack = np.zeros(len(act_ids))
        pos_pred = (pm.a0 @ x0 + pm.lam @ u).reshape(kn, 3)
        vel_pred = (pm.b0 @ x0 + pm.lam_v @ u).reshape(kn, 3)
        safety = ""
        if nbp_all is not None and cfg.safety_check:
            # Safety check (the soft collision rows can be outweighed in a squeeze, or miss a
            # neighbour the new plan jumped into): a plan that would bring a neighbour inside
            # r_safe is kept only if braking to a stop now would be worse.
            # r_min itself comes first: when the tubes widen every radius past what any plan can
            # keep, the widened clearances of plan and brake are both deep below zero and say
            # little; a plan that comes inside r_min is braked whenever braking comes less far
            # inside, and braking never replaces a plan that keeps r_min by one that does not
            ks = min(cfg.safety_check_steps, kn)
            near = nbp_all[:, :ks]
            d_plan = scaled_norm(pos_pred[None, :ks] - near, scale, cfg.norm_n)
            if float((d_plan - r_safe[:, None]).min()) < 0.0:
                # brake as hard as the planner does now (released: without the jerk bound)
                u_b = free.brake_inputs(v0) if released and free is not None else self._brake_inputs(v0)
                pos_b = (pm.a0 @ x0 + pm.lam @ u_b).reshape(kn, 3)
                d_b = scaled_norm(pos_b[None, :ks] - near, scale, cfg.norm_n)
                if brake_is_safer(d_plan, d_b, r_safe, cfg.r_min_m):
                    u, pos_pred, safety = u_b, pos_b, "brake"
                    vel_pred = (pm.b0 @ x0 + pm.lam_v @ u).reshape(kn, 3)
                    self.safety_brakes += 1
        acc = u.reshape(kn, 3)
        plan_pos = plan_vel = None
        if cfg.autopilot is not None:
            pp = self._pm_plan
            plan_pos = (pp.a0 @ x0[:6] + pp.lam @ u).reshape(kn, 3)
            plan_vel = (pp.b0 @ x0[:6] + pp.lam_v @ u).reshape(kn, 3)
        build_ms += (time.perf_counter() - t_after) * 1e3
        res = MpcStep(
            vehicle_id=self.vehicle_id,
            status=status,
            t_s=float(t_s),
            t0_s=float(t_s + cfg.h_s),
            h_s=cfg.h_s,
            accel_enu_mps2=acc,
            pred_pos_enu_m=pos_pred,
            pred_vel_enu_mps=vel_pred,
            solve_ms=solve_ms,
            build_ms=build_ms,
            iterations=iters,
            active_constraints=tuple(act_ids),
            slack=tuple(slack[: len(act_ids)].tolist()),
            conflict_step=k_c,
            constraint_steps=tuple(act_steps),
            min_pred_sep_m=min_sep,
            stale_neighbours=tuple(stale_ids),
            solver_status=solver_status,
            fallback_count=self.fallback_count,
            safety=safety,
            jerk_released=released,
            plan_pos_enu_m=plan_pos,
            plan_vel_enu_mps=plan_vel,
        )
        self._last = res
        self._u_before = self._u_last
        self._u_last = acc[0].copy()
        self.steps += 1
        return res

    # -- solving -------------------------------------------------------------------------------

    def _solve(
        self,
        qp: "_QpTemplate",
        c_u: np.ndarray,
        h_l: np.ndarray,
        h_u: np.ndarray,
        box_axes: tuple[bool, bool, bool],
        rows_g: list[np.ndarray],
        rows_lo: list[float],
    ) -> tuple[str, np.ndarray, np.ndarray, int, str, float]:
        """Solve the QP of template ``qp`` (the planner's, or the one without jerk rows); return
        (status, U, slacks, iterations, solver status name, solve_ms)."""
        cfg = self.config
        n_u = qp.n_u
        n_c = len(rows_g)
        t0 = time.perf_counter()
        import piqp  # a hard dependency: its absence is a broken install, not a solver failure

        # Our own matrix building stays outside the try: a bug of ours must raise, not become a
        # "solver fallback". Only what PIQP itself raises (setup/update/solve) is a failed solve.
        if cfg.qp_mode == "update":
            # fixed layouts per set of boxed axes: without collision rows (most steps), with
            # _SMALL_SLOTS and with max_neighbour_slots rows; unused slots are inert
            # (0·U − ε ≥ −1000)
            slots = 0 if n_c == 0 else (_SMALL_SLOTS if n_c <= _SMALL_SLOTS < cfg.max_neighbour_slots else cfg.max_neighbour_slots)
            key: Any = (qp is self._qp, box_axes, slots)
            layout = qp.layout(box_axes, slots)
            m0 = layout.m_base
            m_rows = m0 + slots
            # the rows' bounds then the variables' ([G; I] of the active-set solve), in one
            # array each; PIQP gets the rows' part and the variables' upper bounds as views
            lo = np.empty(m_rows + n_u + slots)
            hi = np.empty(m_rows + n_u + slots)
            lo[:m0] = h_l
            lo[m0:m_rows] = _UNUSED_SLOT_LO
            lo[m_rows:] = layout.x_l_fixed
            hi[:m0] = h_u
            hi[m0:m_rows] = _INF
            hi[m_rows:] = layout.x_u_fixed
            hl, hu, x_u = lo[:m_rows], hi[:m_rows], hi[m_rows:]
            if n_c:
                rows_a = np.asarray(rows_g)
                hl[m0 : m0 + n_c] = rows_lo
            x_u[n_u + n_c :] = _INF
            c = np.empty(n_u + slots)
            c[:n_u] = c_u
            c[n_u : n_u + n_c] = -cfg.slack_lin_sigma
            # an unused slot's slack is a free variable with cost τε² (optimum 0, no active
            # bound): pinning it at its bound ε ≤ 0 by the linear term cost ~5 iterations
            c[n_u + n_c :] = 0.0
            guess = self._active.get(key) if cfg.hot_start else None
            if guess is not None:
                rows = layout.rows
                if n_c:
                    rows = rows.copy()
                    rows[m0 : m0 + n_c, :n_u] = rows_a
                hot = solve_on_active_set(layout.p_inv, c, rows, lo, hi, guess[0], guess[1])
                if hot is not None:
                    self._active[key] = (hot.at_lo, hot.at_hi)
                    self.hot_starts += 1
                    a_u = qp.accel_u
                    return ("solved", np.minimum(np.maximum(hot.x[:n_u], -a_u), a_u), np.minimum(hot.x[n_u : n_u + n_c], 0.0), 0,
                            "hot-start", (time.perf_counter() - t0) * 1e3)
            g_arg = None
            if n_c:
                g_arg = layout.g_fixed.copy(order="F")
                g_arg[m0 : m0 + n_c, :n_u] = rows_a
            solver = self._solvers.get(key)
            g0m = qp.as_solver_matrix(g_arg if g_arg is not None else layout.g_fixed, layout.g_pattern)
        else:
            key = (qp is self._qp, box_axes, -1)
            layout = qp.layout(box_axes, 0)
            p_mat, g_mat, x_l, x_u = qp.exact(layout, rows_g)
            c = np.concatenate([c_u, np.full(n_c, -cfg.slack_lin_sigma)])
            hl = np.concatenate([h_l, np.asarray(rows_lo, dtype=float)])
            hu = np.concatenate([h_u, np.full(n_c, _INF)])
            solver = None
        try:
            if cfg.qp_mode == "update":
                if solver is None:
                    solver = qp.new_solver(cfg)
                    solver.setup(layout.p_fixed, c, None, None, g0m, hl, hu, layout.x_l_fixed, x_u)
                    self._solvers[key] = solver
                else:
                    solver.update(c=c, G=None if g_arg is None else g0m, h_l=hl, h_u=hu, x_u=x_u if slots else None)
            else:
                solver = qp.new_solver(cfg)
                solver.setup(qp.as_solver_matrix(p_mat), c, None, None, qp.as_solver_matrix(g_mat), hl, hu, x_l, x_u)
            st = solver.solve()
        except (ValueError, RuntimeError) as exc:  # PIQP's own errors (bad data, numerical trouble)
            self._solvers.pop(key, None)
            return "failed", np.zeros(n_u), np.zeros(0), 0, f"error: {exc}", (time.perf_counter() - t0) * 1e3
        iters = int(solver.result.info.iter)
        name = str(getattr(st, "name", st))
        ok = st == piqp.PIQP_SOLVED
        x = np.array(solver.result.x) if ok else None
        if not ok or x is None or not np.all(np.isfinite(x)):
            self._active.pop(key, None)
            return "failed", np.zeros(n_u), np.zeros(0), iters, name, (time.perf_counter() - t0) * 1e3
        if cfg.hot_start and cfg.qp_mode == "update":
            r = solver.result
            self._active[key] = (np.concatenate([np.asarray(r.z_l) > _DUAL_ACTIVE, np.asarray(r.z_bl) > _DUAL_ACTIVE]),
                                 np.concatenate([np.asarray(r.z_u) > _DUAL_ACTIVE, np.asarray(r.z_bu) > _DUAL_ACTIVE]))
        solve_ms = (time.perf_counter() - t0) * 1e3
        a_u = qp.accel_u
        u = np.minimum(np.maximum(x[:n_u], -a_u), a_u)  # np.clip's values, without its overhead
        slack = np.minimum(x[n_u : n_u + n_c], 0.0)
        return "solved", u, slack, iters, name, solve_ms


    def rebrake(self, step: MpcStep, pos_enu_m: np.ndarray, vel_enu_mps: np.ndarray) -> MpcStep:
        """``step`` (a safety brake, the planner's last) re-made to brake from ``pos_enu_m``
        [m], ``vel_enu_mps`` [m/s] (fleet ENU): where the vehicle is (the tick passes the
        plan's velocity, core.tick), when the brake was planned from the plan's state. With a
        jerk bound it ramps from the input applied before ``step``, as the brake it replaces did."""
        pm = self._pm
        kn = self.config.horizon_k
        x0 = np.concatenate([np.asarray(pos_enu_m, float).reshape(3), np.asarray(vel_enu_mps, float).reshape(3)])
        free = self._qp_free if step.jerk_released else None
        u = free.brake_inputs(x0[3:]) if free is not None else self._qp_brake.brake_inputs(x0[3:], self._u_before)
        extra: dict[str, Any] = {}
        if self.config.autopilot is not None:
            # the plan restarts at the vehicle; the autopilot's shaper and the airframe go on
            last = self.closed_loop_z0
            x0 = self._closed_loop_x0(x0[:3], x0[3:], None if last is None else last[6:])
            pp = self._pm_plan
            extra = {"plan_pos_enu_m": (pp.a0 @ x0[:6] + pp.lam @ u).reshape(kn, 3),
                     "plan_vel_enu_mps": (pp.b0 @ x0[:6] + pp.lam_v @ u).reshape(kn, 3)}
        res = dataclasses.replace(step, accel_enu_mps2=u.reshape(kn, 3),
                                  pred_pos_enu_m=(pm.a0 @ x0 + pm.lam @ u).reshape(kn, 3),
                                  pred_vel_enu_mps=(pm.b0 @ x0 + pm.lam_v @ u).reshape(kn, 3), **extra)
        self._last = res
        self._u_last = res.accel_enu_mps2[0].copy()
        return res

    def _closed_loop_x0(self, p0: np.ndarray, v0: np.ndarray, state: np.ndarray | None) -> np.ndarray:
        """z0 (21,) of the closed loop: the plan from (p0, v0), the autopilot's state (15,)
        (None: at rest on the plan's start), kept as ``closed_loop_z0`` (:meth:`rebrake`)."""
        if state is None:
            st = np.concatenate([p0, v0, p0, v0, np.zeros(3)])
        else:
            st = np.asarray(state, float).reshape(15)
            if not np.all(np.isfinite(st)):
                raise ConfigError(f"vehicle {self.vehicle_id}: non-finite autopilot state")
        self.closed_loop_z0 = np.concatenate([p0, v0, st])
        return self.closed_loop_z0

    def _brake_inputs(self, v0: np.ndarray) -> np.ndarray:
        """Brake to rest from velocity ``v0`` as hard as the vehicle's own bounds allow
        (``brake_limits``; within the jerk bound from the input applied last), then hold [m/s²]."""
        return self._qp_brake.brake_inputs(v0, self._u_last)

    def _fallback_inputs(self, v0: np.ndarray) -> np.ndarray:
        """Previous plan shifted by one step (last input: brake), else a braking plan [m/s²]."""
        if self._last is None:
            return self._brake_inputs(v0)
        kn, h = self.config.horizon_k, self.config.h_s
        acc = np.empty((kn, 3))
        acc[: kn - 1] = self._last.accel_enu_mps2[1:]
        acc[kn - 1] = self._brake_inputs(v0 + h * acc[: kn - 1].sum(axis=0)).reshape(kn, 3)[0]
        return acc.reshape(-1)


_PRED_CACHE: dict[tuple[float, int, Any, bool], PredictionMatrices] = {}


def _cached_prediction(cfg: DmpcConfig, plan: bool = False) -> PredictionMatrices:
    """A0, Λ, ... of the vehicle (with ``cfg.autopilot``: its closed loop; ``plan``: the
    plan's double integrator) built once per (h, K, model) (read-only, shared in a process)."""
    model = None if plan else cfg.autopilot
    key = (float(cfg.h_s), int(cfg.horizon_k), model, bool(cfg.autopilot_accel_ff) if model is not None else False)
    pm = _PRED_CACHE.get(key)
    if pm is None:
        pm = (build_prediction(cfg.h_s, cfg.horizon_k) if model is None else
              build_closed_loop_prediction(cfg.h_s, cfg.horizon_k, model, cfg.autopilot_accel_ff))
        _PRED_CACHE[key] = pm
    return pm


@dataclass(frozen=True)
class _Layout:
    """Row layout of the QP for one set of boxed axes: [position rows of those axes | velocity
    polygon | v_z | collision slots]; columns [U | ε slots]."""

    box_axes: tuple[bool, bool, bool]
    m_base: int
    g_base: np.ndarray  # (m_base, 3K)
    p_fixed: Any
    g_fixed: np.ndarray  # (m_base + slots, 3K + slots), Fortran order
    x_l_fixed: np.ndarray
    x_u_fixed: np.ndarray
    g_pattern: np.ndarray  # structural non-zeros of G (sparse solver): base rows + full slot rows
    p_inv: np.ndarray  # P⁻¹ (dense): the active-set solve's (core.active_set)
    rows: np.ndarray  # C = [G; I] with the layout's own (inert) slot rows: the active-set solve's


class _QpTemplate:
    """The constant parts of the QP for one configuration (built once, shared read-only)."""

    def __init__(self, cfg: DmpcConfig) -> None:
        pm = _cached_prediction(cfg)
        kn = cfg.horizon_k
        n_u = 3 * kn
        self.cfg = cfg
        self.n_u = n_u
        qd = np.zeros(n_u)
        qd[3 * (kn - cfg.kappa) :] = cfg.q_weight  # Q̃ = diag(0, ..., Q), eq. (29)
        q_t = np.diag(qd)
        s_t = cfg.s_weight * np.eye(n_u)
        # J = UᵀΛᵀQ̃ΛU + UᵀR̃U + (ΓU − U_ii)ᵀS̃(ΓU − U_ii) + linear terms, eqs. (29)–(33);
        # PIQP minimises ½xᵀPx + cᵀx, hence the factors 2.
        self.p_u = 2.0 * (pm.lam.T @ q_t @ pm.lam + cfg.r_weight * np.eye(n_u) + pm.gamma.T @ s_t @ pm.gamma)
        self.lam_q = 2.0 * pm.lam.T @ q_t
        self.gs_first = 2.0 * (pm.gamma.T @ s_t)[:, :3]  # U_ii = [u_last; 0; ...], eq. (32)
        half = cfg.vel_polygon_sides // 2
        ang = np.pi * np.arange(half) / half
        self.poly_n = np.stack([np.cos(ang), np.sin(ang)], axis=1)
        vx, vy, vz = pm.lam_v[0::3], pm.lam_v[1::3], pm.lam_v[2::3]
        self.apothem_mps = cfg.vel_max_xy_mps * math.cos(math.pi / cfg.vel_polygon_sides)
        self.dv_k = cfg.accel_max_mps2 * cfg.h_s * np.arange(1, kn + 1)  # speed shed braking at a [m/s]
        self.accel_u = np.tile(cfg.accel_axes_mps2(), kn)  #: |u| bound of every input (3K,) [m/s²]
        self.dv_kz = float(self.accel_u[2]) * cfg.h_s * np.arange(1, kn + 1)  # the same, vertically [m/s]
        self.relax_give_m = 0.05 * np.arange(1, kn + 1) / kn  # a relaxed box row beyond the brake [m] (bounds)
        self.goal_tile = np.tile(np.eye(3), (kn, 1))  # (3K, 3): D_goal = goal_tile @ goal
        self.g_vel = np.vstack([nx * vx + ny * vy for nx, ny in self.poly_n] + [vz])
        # jerk rows: u_k − u_{k−1} per axis (u_{−1}, the input applied last, goes in the bounds).
        # ArduCopter limits the change of the horizontal acceleration as a vector (shape_accel_xy:
        # |Δa_xy| ≤ PSC_JERK_XY·dt), so x and y get 1/√2 of it each; z gets PSC_JERK_Z.
        self.jerk_step = (None if cfg.jerk_max_mps3 is None else
                          cfg.jerk_max_mps3 * cfg.h_s * np.array([math.sqrt(0.5), math.sqrt(0.5), 1.0]))  # [m/s²] per step
        self.g_jerk = np.eye(n_u) - np.eye(n_u, k=-3) if self.jerk_step is not None else np.zeros((0, n_u))
        self._jerk_tile = None if self.jerk_step is None else np.tile(self.jerk_step, kn)  # (3K,) [m/s²]
        self._layouts: dict[tuple[tuple[bool, bool, bool], int], _Layout] = {}

    @classmethod
    def get(cls, cfg: DmpcConfig) -> "_QpTemplate":
        t = _TEMPLATE_CACHE.get(cfg)
        if t is None:
            t = cls(cfg)
            _TEMPLATE_CACHE[cfg] = t
        return t

    def layout(self, box_axes: tuple[bool, bool, bool], slots: int) -> _Layout:
        """The (cached) layout with position-box rows for ``box_axes`` (x, y, z) and ``slots``
        collision rows."""
        lay = self._layouts.get((box_axes, slots))
        if lay is not None:
            return lay
        cfg, n_u = self.cfg, self.n_u
        pm = _cached_prediction(cfg)
        # positions, eq. (46); vertically z + lead · v_z (DmpcConfig.floor_lead_s)
        lead = cfg.floor_lead_s
        rows = [pm.lam[ax::3] + (lead * pm.lam_v[2::3] if ax == 2 and lead else 0.0) for ax in range(3) if box_axes[ax]]
        g_base = np.vstack(rows + [self.g_vel, self.g_jerk])
        m_base = g_base.shape[0]
        n = n_u + slots
        p_fixed = np.zeros((n, n))
        p_fixed[:n_u, :n_u] = self.p_u
        p_fixed[n_u:, n_u:] = 2.0 * cfg.slack_quad_tau * np.eye(slots)  # H_ε, eq. (50)
        g_fixed = np.zeros((m_base + slots, n), order="F")
        g_fixed[:m_base, :n_u] = g_base
        g_fixed[m_base:, n_u:] = -np.eye(slots)  # g·d − ε ≥ ..., eq. (49)
        x_l = np.concatenate([-self.accel_u, np.full(slots, -_INF)])
        x_u = np.concatenate([self.accel_u, np.zeros(slots)])
        pattern = g_fixed != 0
        pattern[m_base:, :n_u] = True
        lay = _Layout(box_axes, m_base, g_base, self.as_solver_matrix(p_fixed), g_fixed, x_l, x_u, pattern,
                      np.linalg.inv(p_fixed), np.vstack([g_fixed, np.eye(n)]))
        self._layouts[(box_axes, slots)] = lay
        return lay

    def as_solver_matrix(self, m: np.ndarray, pattern: np.ndarray | None = None) -> Any:
        """Dense: Fortran-ordered array; sparse: CSC (PIQP's input formats).

        For the sparse solver ``pattern`` (bool, same shape) fixes the structural non-zeros:
        PIQP's sparse ``update()`` requires the same pattern every time (else it reports "G
        nonzeros mismatch" and can crash), so collision rows are stored densely, zeros included."""
        if self.cfg.solver == "sparse":
            import scipy.sparse as sp

            if pattern is None:
                return sp.csc_matrix(m)
            rows, cols = np.nonzero(pattern)
            return sp.coo_matrix((m[rows, cols], (rows, cols)), shape=m.shape).tocsc()
        return np.asfortranarray(m)

    def new_solver(self, cfg: DmpcConfig) -> Any:
        import piqp

        s = piqp.SparseSolver() if cfg.solver == "sparse" else piqp.DenseSolver()
        s.settings.verbose = False
        s.settings.max_iter = cfg.max_iter
        s.settings.compute_timings = False
        s.settings.num_threads = 1  # one planner per process; threads only contend at this size
        return s

    def exact(self, layout: _Layout, rows_g: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """P, G, x_l, x_u sized for exactly ``len(rows_g)`` collision rows (``qp_mode="rebuild"``)."""
        cfg, n_u, n_c = self.cfg, self.n_u, len(rows_g)
        n = n_u + n_c
        p = np.zeros((n, n))
        p[:n_u, :n_u] = self.p_u
        p[n_u:, n_u:] = 2.0 * cfg.slack_quad_tau * np.eye(n_c)
        g = np.zeros((layout.m_base + n_c, n))
        g[: layout.m_base, :n_u] = layout.g_base
        for s, row in enumerate(rows_g):
            g[layout.m_base + s, :n_u] = row
            g[layout.m_base + s, n_u + s] = -1.0
        x_l = np.concatenate([-self.accel_u, np.full(n_c, -_INF)])
        x_u = np.concatenate([self.accel_u, np.zeros(n_c)])
        return p, g, x_l, x_u

    def linear_cost(self, pm: PredictionMatrices, x0: np.ndarray, goal: np.ndarray, u_last: np.ndarray) -> np.ndarray:
        """c of ½UᵀPU + cᵀU: 2ΛᵀQ̃(A0x0 − D_goal) − 2ΓᵀS̃U_ii, eqs. (29), (32)."""
        err = pm.a0 @ x0 - self.goal_tile @ goal
        return self.lam_q @ err - self.gs_first @ u_last

    def brake_inputs(self, v0: np.ndarray, u_prev: np.ndarray | None = None) -> np.ndarray:
        """Brake to rest from velocity ``v0`` [m/s] as hard as the bounds allow, then hold: per
        axis the input that stops within a step, clipped to ±a; with a jerk bound j, each input
        within ``j·h`` of the one before, starting from ``u_prev`` [m/s²] (the input applied
        last), and easing off early enough that ramping the deceleration u back to 0 (which
        takes off about u²/2j + u·h/2 more) ends at rest: |u| ≤ j·(√(h²/4 + 2|v|/j) − h/2),
        the discrete form of AC_PosControl's sqrt_controller shape. (3K,) [m/s², ENU]."""
        # per axis in Python floats: 15 steps of 3-vector numpy calls cost ~0.3 ms a step, the
        # scalar loop a tenth of that (IEEE-identical operations in the same order)
        if self.jerk_step is not None:
            return self._brake_run(v0, u_prev, cut=False).reshape(-1)
        cfg = self.cfg
        h, kn = cfg.h_s, cfg.horizon_k
        a_ax = [float(x) for x in self.accel_u[:3]]
        v_ax = [float(x) for x in np.asarray(v0, float).reshape(3)]
        acc = np.empty((kn, 3))
        for ax in range(3):
            a, v = a_ax[ax], v_ax[ax]
            col = [0.0] * kn
            for k in range(kn):
                u = min(max(-v / h, -a), a)
                col[k] = u
                v = v + h * u
            acc[:, ax] = col
        return acc.reshape(-1)

    def bounds(self, pm: PredictionMatrices, x0: np.ndarray, u_prev: np.ndarray | None = None,
               relax_box: bool = False) -> tuple[np.ndarray, np.ndarray, tuple[bool, bool, bool]]:
        """h_l, h_u of the base rows for initial state x0 (and ``u_prev`` [m/s²], the input
        applied last, for the jerk rows), and which axes get position-box rows.

        A box axis is included only when the box is within reach during the horizon (speed
        bounded by the velocity limits, or the current speed if higher). On an axis the vehicle
        is already outside of (live overshoot) the box is relaxed, step by step, to where
        braking at once puts it, so that the QP stays feasible and the plan goes no farther
        out. ``relax_box``: relax every box axis so, wherever braking at once crosses the box
        (the retry of a QP the box made infeasible: a vehicle that can no longer stop before
        it). Rows that cannot bind cost solve time (measured: 45 box rows double it)."""
        cfg = self.cfg
        p0, v0 = x0[:3], x0[3:6]
        t_h = cfg.horizon_s
        lo_w = cfg.workspace_min_enu_m
        hi_w = cfg.workspace_max_enu_m
        reach_lo = [max(cfg.vel_max_xy_mps, abs(v0[0])), max(cfg.vel_max_xy_mps, abs(v0[1])), max(cfg.vel_max_down_mps, -v0[2])]
        reach_hi = [reach_lo[0], reach_lo[1], max(cfg.vel_max_up_mps, v0[2])]
        # the vertical rows bound z + lead·v_z (DmpcConfig.floor_lead_s): what is bounded, now
        lead = cfg.floor_lead_s
        q0 = (p0[0], p0[1], p0[2] + lead * v0[2])
        t_ax = (t_h, t_h, t_h + lead)
        axes = []
        outside = False
        for ax in range(3):
            inside = lo_w[ax] - _BOX_TOL_M <= q0[ax] <= hi_w[ax] + _BOX_TOL_M
            near = q0[ax] - reach_lo[ax] * t_ax[ax] - 0.5 <= lo_w[ax] or q0[ax] + reach_hi[ax] * t_ax[ax] + 0.5 >= hi_w[ax]
            outside = outside or not inside
            axes.append(bool(near or not inside))
        box_axes = (axes[0], axes[1], axes[2])
        free_p = pm.a0 @ x0
        free_vz = (pm.b0 @ x0)[2::3] if lead and box_axes[2] else None  # (K,) [m/s]
        # an axis the vehicle is already outside of (a copter that overshot the floor while it
        # dodged downwards) keeps its rows, relaxed at each step to where braking at once puts
        # it (the brake the velocity rows below leave feasible): the plan may not go farther out
        # than that. Left out, as before, nothing held a vehicle 0.2 m below the 2 m floor: its
        # plans dodged on down to the ground (offline, 40 vehicles circle -> grid, every other
        # one stopped at 2 s for 3 s: a healthy one came down at 1.5 m/s to z = 0.03 m)
        relax = relax_box and any(box_axes)
        p_b = None
        if outside or relax:
            u_b = self.brake_inputs(v0, u_prev)
            p_b = free_p + pm.lam @ u_b  # a new array: the vertical sum goes in place
            if free_vz is not None:  # the brake's z + lead·v_z
                p_b[2::3] += lead * (free_vz + pm.lam_v[2::3] @ u_b)
        parts_l: list[np.ndarray] = []
        parts_u: list[np.ndarray] = []
        # beyond the brake by at most 5 mm at the first knot, 5 cm at the last (an interior for
        # the solver; a fixed 5 cm let a vehicle pressed outwards creep out 5 cm a step: one
        # descending onto the led floor sank 1.2 cm a step below it, as far as its plans went)
        give = self.relax_give_m
        for ax in range(3):
            if box_axes[ax]:
                lo_k, hi_k = lo_w[ax], hi_w[ax]
                if p_b is not None and (relax or q0[ax] < lo_k - _BOX_TOL_M):
                    lo_k = np.minimum(lo_k, p_b[ax::3] - give)
                if p_b is not None and (relax or q0[ax] > hi_k + _BOX_TOL_M):
                    hi_k = np.maximum(hi_k, p_b[ax::3] + give)
                free_q = free_p[ax::3] if ax < 2 or free_vz is None else free_p[2::3] + lead * free_vz
                parts_l.append(lo_k - free_q)
                parts_u.append(hi_k - free_q)
        # velocity rows: when the vehicle is already beyond a bound (a fleet just slowed, an
        # overshoot), or heading out of it while its acceleration can only ramp down at the jerk
        # bound, each face and the vertical bounds are relaxed to what braking leaves of them
        # (:meth:`brake_inputs`, the same braking the fallback flies), so that braking is always
        # feasible. (Relaxing every face by a·t, as before fdb8731, asked a face at 45° to v0
        # to lose more than braking can take from it: v0 = 5 m/s against a 2.5 m/s bound was
        # PIQP_PRIMAL_INFEASIBLE, and the fallback shifted a plan that was still accelerating.)
        # Without a jerk bound the horizontal brake is taken along −v0 at a (so the planner keeps
        # the freedom to steer that per-axis braking would take away); with one, the brake that
        # ramps at the bound.
        if cfg.autopilot is not None:
            # the rows bound the vehicle's velocities: its free response varies along the
            # horizon, and so does what the brake (of the plan) leaves of each bound
            free_v = (pm.b0 @ x0).reshape(cfg.horizon_k, 3)
            proj_k = self.poly_n @ free_v[:, :2].T  # (P/2, K)
            u_b = self.brake_inputs(v0, u_prev)
            v_b = free_v + (pm.lam_v @ u_b).reshape(cfg.horizon_k, 3)
            lim = np.maximum(self.apothem_mps, np.abs(self.poly_n @ v_b[:, :2].T) + 1e-6)
            parts_l.append((-lim - proj_k).ravel())
            parts_u.append((lim - proj_k).ravel())
            up = np.maximum(cfg.vel_max_up_mps, v_b[:, 2] + 1e-6)
            down = np.maximum(cfg.vel_max_down_mps, -v_b[:, 2] + 1e-6)
            parts_l.append(-down - free_v[:, 2])
            parts_u.append(up - free_v[:, 2])
            return self._jerk_bounds(parts_l, parts_u, u_prev, box_axes)
        proj = self.poly_n @ v0[:2]  # (P/2,)
        if self.jerk_step is None:
            dv_k = self.dv_k
            speed = float(np.hypot(v0[0], v0[1]))
            u_xy = v0[:2] / max(speed, 1e-12)  # at rest: 0, and every face keeps the apothem
            along = np.maximum(speed - dv_k, 0.0)  # (K,) speed braking along −v0 at a
            v_b = np.zeros((cfg.horizon_k, 3))
            v_b[:, 2] = np.sign(v0[2]) * np.maximum(abs(v0[2]) - self.dv_kz, 0.0)
            lim = np.maximum(self.apothem_mps, np.abs(self.poly_n @ u_xy)[:, None] * along[None, :] + 1e-6)
        elif self._brake_within_bounds(v0, u_prev):
            # the brake's knots stay inside every face and the vertical bounds, so nothing is
            # relaxed: the rows the brake would give, without running it (~0.1 ms)
            lim = np.full((len(self.poly_n), cfg.horizon_k), self.apothem_mps)
            v_b = np.zeros((cfg.horizon_k, 3))  # (the vertical bounds below then keep their values)
        else:
            v_b = self._brake_knot_velocities(v0, u_prev)  # (K, 3) velocities at the knots
            lim = np.maximum(self.apothem_mps, np.abs(self.poly_n @ v_b[:, :2].T) + 1e-6)  # (P/2, K)
        parts_l.append((-lim - proj[:, None]).ravel())
        parts_u.append((lim - proj[:, None]).ravel())
        up = np.maximum(cfg.vel_max_up_mps, v_b[:, 2] + 1e-6)
        down = np.maximum(cfg.vel_max_down_mps, -v_b[:, 2] + 1e-6)
        parts_l.append(-down - v0[2])
        parts_u.append(up - v0[2])
        return self._jerk_bounds(parts_l, parts_u, u_prev, box_axes)

    def _brake_knot_velocities(self, v0: np.ndarray, u_prev: np.ndarray | None) -> np.ndarray:
        """The jerk-limited brake's velocities at the knots, ``v0 + h·cumsum(brake_inputs)``
        (K, 3) [m/s], as far as :meth:`bounds` reads them: from the knot on where the rest of
        the brake provably stays inside the polygon's apothem (x, y) or the vertical bounds (z),
        by 0.01 m/s (:meth:`_brake_within_bounds`' bound, from that knot's state), that part is
        0, which relaxes nothing, as its true values would not; the brake is not run there."""
        return self._brake_run(v0, u_prev, cut=True)

    def _brake_run(self, v0: np.ndarray, u_prev: np.ndarray | None, cut: bool) -> np.ndarray:
        """The jerk-limited brake of :meth:`brake_inputs`, knot by knot, x and y together (the
        polygon bounds them as a pair), z alone: its inputs (K, 3) [m/s²], or with ``cut`` its
        knot velocities as :meth:`_brake_knot_velocities` says (v0 + h·Σu, added as np.cumsum
        adds) [m/s]."""
        cfg = self.cfg
        h, kn = cfg.h_s, cfg.horizon_k
        js_ax = self.jerk_step.tolist()  # type: ignore[union-attr]
        j_ax = [js / h for js in js_ax]  # [m/s³]
        a_ax = self.accel_u[:3].tolist()
        up = [0.0, 0.0, 0.0] if u_prev is None else np.asarray(u_prev, float).reshape(3).tolist()
        v_init = np.asarray(v0, float).reshape(3).tolist()
        out = np.zeros((kn, 3))
        sqrt = math.sqrt
        hh = 0.25 * h * h
        hf = 0.5 * h
        ap = self.apothem_mps - 0.01
        vz_ok = min(cfg.vel_max_up_mps, cfg.vel_max_down_mps) - 0.01
        for group in ((0, 1), (2,)):
            v = [v_init[ax] for ax in group]
            u = [min(max(up[ax], -a_ax[ax]), a_ax[ax]) for ax in group]
            s_u = [0.0] * len(group)
            cols = [[0.0] * kn for _ in group]
            n_run = kn
            for k in range(kn):
                ex = []
                for g, ax in enumerate(group):
                    js, j, a, vg, ug = js_ax[ax], j_ax[ax], a_ax[ax], v[g], u[g]
                    # want = −sign(v)·min(a, ease, |v|/h); u moves towards it by at most js
                    av = vg if vg >= 0.0 else -vg
                    m = av / h
                    ease = j * (sqrt(hh + 2.0 * av / j) - hf)
                    if ease < m:
                        m = ease
                    if a < m:
                        m = a
                    d = (-m if vg > 0.0 else (m if vg < 0.0 else 0.0)) - ug
                    if d > js:
                        d = js
                    elif d < -js:
                        d = -js
                    ug = ug + d
                    vg = vg + h * ug
                    v[g], u[g] = vg, ug
                    if cut:
                        sg = ug if k == 0 else s_u[g] + ug
                        s_u[g] = sg
                        cols[g][k] = v_init[ax] + h * sg
                        au = min(abs(ug), a)
                        ex.append(abs(vg) + au * h * (au / js + 1.0))
                    else:
                        cols[g][k] = ug
                if cut and ((math.hypot(ex[0], ex[1]) <= ap) if len(group) == 2 else (ex[0] <= vz_ok)):
                    n_run = k + 1
                    break
            for g, ax in enumerate(group):
                out[:n_run, ax] = cols[g][:n_run]
        return out

    def _brake_within_bounds(self, v0: np.ndarray, u_prev: np.ndarray | None) -> bool:
        """True when the jerk-limited brake from ``v0`` [m/s] (``u_prev`` [m/s²] applied last)
        provably keeps every knot's velocity inside the polygon's apothem and the vertical
        bounds, by 0.01 m/s: then :meth:`bounds` relaxes nothing. Per axis the brake's speed
        never exceeds |v0| + |u0|·h·(|u0|/(j·h) + 1), u0 the input applied last (clipped to ±a):
        the input ramps to the braking side in at most ⌈|u0|/(j·h)⌉ steps, each adding at most
        |u0|·h, and then brakes towards rest (also past a zero crossing it ramps back)."""
        cfg = self.cfg
        js = self.jerk_step
        assert js is not None
        h = cfg.h_s
        a_ax = self.accel_u
        ex = []
        for ax in range(3):
            u0 = 0.0 if u_prev is None else min(abs(float(u_prev[ax])), float(a_ax[ax]))
            ex.append(abs(float(v0[ax])) + u0 * h * (u0 / float(js[ax]) + 1.0))
        return (math.hypot(ex[0], ex[1]) + 0.01 <= self.apothem_mps
                and ex[2] + 0.01 <= min(cfg.vel_max_up_mps, cfg.vel_max_down_mps))

    def _jerk_bounds(self, parts_l: list[np.ndarray], parts_u: list[np.ndarray], u_prev: np.ndarray | None,
                     box_axes: tuple[bool, bool, bool]) -> tuple[np.ndarray, np.ndarray, tuple[bool, bool, bool]]:
        if self.jerk_step is not None:
            hi = self._jerk_tile.copy()  # type: ignore[union-attr]
            lo = -hi
            # an input applied last beyond ±a (a fleet just slowed: a × s²) counts as at ±a, so
            # that the rows stay feasible with the box
            a_ax = self.accel_u[:3]
            up0 = np.zeros(3) if u_prev is None else np.minimum(np.maximum(np.asarray(u_prev, float), -a_ax), a_ax)
            lo[:3] += up0
            hi[:3] += up0
            parts_l.append(lo)
            parts_u.append(hi)
        return np.concatenate(parts_l), np.concatenate(parts_u), box_axes


_TEMPLATE_CACHE: dict[DmpcConfig, _QpTemplate] = {}
