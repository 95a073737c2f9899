"""One typed configuration: every default that the tool plans, flies and judges with is defined
here, once. The CLI, the live run, the offline planner and the analysis read these dataclasses;
the live run logs its effective :class:`RunConfig` in the MCAP metadata (``config``) and the
analysis reads it back from there (:meth:`RunConfig.from_dict`).

Units are in every name ([m], [s], [m/s], [m/s²]); frame ENU (x east, y north, z up) about the
fleet origin. Pure: no I/O.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from core.errors import ConfigError


@dataclass(frozen=True)
class SafetyConfig:
    """The separation every verdict uses (paper eqs. (34)–(35)).

    Two vehicles are separated when ``||M⁻¹(p_i − p_j)||_n ≥ r_min_m`` with M = diag(1, 1, c)
    (the planner's ellipsoid: r_min horizontally, c·r_min vertically) **and** their Euclidean
    distance is ≥ r_min_m. A run is collision-free only when both hold at every instant.
    """

    r_min_m: float = 1.5  #: minimum separation l_min [m]
    scale_z_c: float = 2.0  #: c of M = diag(1, 1, c): the vertical clearance is c·r_min
    norm_n: int = 2  #: n of the n-norm of eq. (34)

    def __post_init__(self) -> None:
        if not (self.r_min_m > 0 and math.isfinite(self.r_min_m)):
            raise ConfigError(f"r_min_m must be a positive number of metres, got {self.r_min_m}")
        if not (self.scale_z_c > 0 and math.isfinite(self.scale_z_c)):
            raise ConfigError(f"scale_z_c (c) must be > 0, got {self.scale_z_c}")
        if self.norm_n < 1:
            raise ConfigError(f"norm_n must be >= 1, got {self.norm_n}")

    @property
    def scale_m(self) -> np.ndarray:
        """Diagonal of M, eq. (35)."""
        return np.array([1.0, 1.0, self.scale_z_c])


@dataclass(frozen=True)
class LimitsConfig:
    """What the planner lets a vehicle do (full-size SITL copters; ArduCopter's own limits are
    WPNAV_SPEED 10 m/s, PILOT/WPNAV up 2.5 m/s, down 1.5 m/s)."""

    accel_max_mps2: float = 2.5  #: |a| per axis [m/s²]
    vel_max_xy_mps: float = 5.0  #: horizontal speed [m/s]
    vel_max_up_mps: float = 2.5  #: climb rate [m/s]
    vel_max_down_mps: float = 1.5  #: descent rate [m/s]
    #: change of acceleration [m/s³] the planner allows, None: any (the paper's planner).
    #: ArduCopter's default PSC_JERK_XY = PSC_JERK_Z = 5: a plan within it is tracked 2-3x
    #: closer (docs/architecture.md, "Tracking the plan"); `gcs transform --jerk-limit 0` plans
    #: without it
    jerk_max_mps3: float | None = 5.0


@dataclass(frozen=True)
class TimingConfig:
    """The control tick: every ``h_s`` each vehicle plans ``horizon_k`` steps ahead."""

    h_s: float = 0.2  #: DMPC step [s] (paper: 0.2 s)
    horizon_k: int = 15  #: prediction horizon K [steps] (3 s)
    #: a neighbour's prediction older than this is stale [s] (2.5 periods). 1.0 s left too little
    #: time to react to an agent that froze mid-climb: its copter stopped within its silent
    #: segment while a neighbour, still trusting its plan, climbed past 1.11 m away (ellipsoid)
    stale_after_s: float = 0.5


@dataclass(frozen=True)
class DegradeConfig:
    """How the tick degrades when the computer, the link or a neighbour falls behind (the rule is
    stated in :mod:`core.tick` and docs/architecture.md). [m] in the scaled (ellipsoid) metric."""

    tube_window_s: float = 2.0  #: a vehicle's tube: its largest tracking error over this window [s]
    tube_max_m: float = 5.0  #: ... at most this [m] (beyond it the tick re-plans from the measurement)
    #: a silent (stale) neighbour is either still flying its last plan (its agent alive, its
    #: link down) or flying its last setpoint (its agent frozen): ArduCopter holds the last GUIDED
    #: position+velocity target (MAVSDK re-sends it) and settles |v_ff| / PSC_POSXY_P past it
    #: (P = 1 s⁻¹; facts: 2.5 m past for 2.24 m/s), the target itself ``setpoint_lead_s`` ahead.
    #: So it stays on the segment from its last published position p0 along its velocity v0 for
    #: this long [s]: one DMPC step h of setpoints after p0 was published, the setpoint lead, and
    #: 1/P, plus 0.2 s of lag ...
    silent_settle_s: float = 1.6
    #: ... approaching its end with this time constant [s] (1/P) ...
    silent_time_constant_s: float = 1.0
    #: ... give or take this [m] (overshoot) ...
    silent_reach_min_m: float = 0.5
    #: ... and a lost vehicle, pinned by the orchestrator, is that segment as a chain of points
    #: at most this far apart [m]
    silent_spacing_m: float = 1.0
    #: A neighbour whose whole computer froze (agent and MAVSDK: no setpoint is re-sent) flies
    #: on: ArduCopter's position+velocity target moves with its velocity until GUID_TIMEOUT
    #: (LiveConfig.guid_timeout_s, 1 s; ArduCopter's default is 3 s), then stops. The lost
    #: vehicle's pins, the co-freeze rows and the stall test take its straight run on for this
    #: long [s] (a lost vehicle's pin adds 1/P past it): a step h since p0
    #: was published, the setpoint lead, GUID_TIMEOUT, 0.2 s of lag (a frozen agent's copter flew
    #: on 24 m at 4.7 m/s with GUID_TIMEOUT 3 s, and a neighbour passed 1.28 m from it in the
    #: ellipsoid metric, when only the settling case was avoided; 20 vehicles of a stopped agent
    #: process flew on 3 s at up to 5 m/s, and one came to 0.99–1.09 m of a neighbour hemmed in
    #: by four of their runs)
    frozen_run_s: float = 1.6
    #: ... Flown by the shaper of its autopilot (core.autopilot.stop_response), its target stops
    #: this long [s] after the prediction's time: its last setpoint went out between 0.1 s
    #: before that tick and 0.2 s after it, and ran on GUID_TIMEOUT, so 0.9–1.2 s (core.tick.
    #: frozen_prediction); the copter then brakes past the stopped target by about
    #: v²/(2·WPNAV_ACCEL) and flies back to it (an embedded copter frozen at 4.4 m/s: 5.0 m past,
    #: then back at rest there; the settling run above parked it 7.5 m beyond) ...
    frozen_stop_s: float = 1.05
    #: ... give or take this [s] (when in its tick it froze): the tube grows by the speed times it
    frozen_stop_spread_s: float = 0.15
    #: ... and the target then is this far [s] along the plan (LiveConfig.setpoint_lead_s), or
    #: the setpoint the prediction carries
    frozen_lead_s: float = 0.2
    #: With acceleration feed-forward, the last setpoint also carries the plan's acceleration
    #: a0: a frozen computer's target runs on as p0 + v0·t + ½·a0·t² (it may turn back, or
    #: speed up past the speed bound) until GUID_TIMEOUT zeroes both, and a re-sent one settles
    #: a0·this [s²] further (1/(K_a·K_v) of AC_PosControl's shaper: 1/(2 s⁻¹ · 1 s⁻¹)). A 10 s
    #: freeze of a vehicle braking at 2.5 m/s² from 5.9 m/s, whose neighbours avoided only the
    #: constant-velocity run, came to 0.66 m in the ellipsoid metric.
    silent_accel_s2: float = 0.5
    #: A neighbour heard from later than expected (one of its steps, plus what it announced it
    #: may stay quiet, plus this grace for jitter [s]) ...
    quiet_grace_s: float = 0.1
    #: ... may already fly something else than the prediction it last sent: its link or its
    #: agent stalled, and it flies its last setpoint (constant velocity) or newer plans, while
    #: the plan held here accelerates. The two part by at most ½·a·q², q the time since it was
    #: heard (it may have stopped when it sent), a [m/s²] the plan's acceleration bound as a
    #: vector in the scaled metric (2.5 m/s² per axis, c = 2: 2.5·√(2 + 1/4) = 3.75), so the
    #: planner keeps it that much farther off, beyond the tube budget, and off its frozen run,
    #: until the stale rule takes over
    quiet_accel_mps2: float = 3.75

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"DegradeConfig.{f.name} must be finite and >= 0, got {v}")
        if self.tube_window_s <= 0:
            raise ConfigError("DegradeConfig.tube_window_s must be > 0 s")


@dataclass(frozen=True)
class ArrivalConfig:
    """When a vehicle has arrived at its goal (offline and live alike)."""

    tol_m: float = 0.3  #: within this distance of the goal [m] ...
    speed_mps: float = 0.3  #: ... and slower than this [m/s]
    hold_s: float = 3.0  #: a run ends when all have held arrival this long [s]
    final_tol_m: float = 0.5  #: target for the final formation error [m] (a run verdict)


@dataclass(frozen=True)
class PortsConfig:
    """Network ports. Vehicle ``i`` of a run at SITL instance ``I0`` has MAVLink SERIAL0 on
    ``mavlink_base + stride·(I0 + i)`` (ArduPilot SITL's ``-I`` scheme) and its agent's prediction
    endpoint on UDP ``exchange_udp_base + I0 + i``."""

    mavlink_base: int = 5760  #: SERIAL0 of instance 0 (TCP)
    instance_stride: int = 10  #: every SITL instance shifts its ports by this
    exchange_udp_base: int = 15600  #: prediction exchange, vehicle 0 of instance 0 (UDP)

    def serial0(self, instance: int) -> int:
        """MAVLink TCP port (SERIAL0) of SITL instance ``instance``."""
        return self.mavlink_base + self.instance_stride * int(instance)


@dataclass(frozen=True)
class LiveConfig:
    """Live-run settings beyond the planner (mission-clock seconds unless ``_wall_s``)."""

    #: extra planning margin live: r_plan = r_min + this, capped by the goal formation's tightest
    #: pair (see core.tick.live_collision_margin_m for what was measured)
    collision_margin_m: float = 1.0
    #: setpoints carry the plan's acceleration as feed-forward (GUIDED pos-vel-accel target):
    #: ArduCopter then follows the plan closer, but a vehicle whose computer freezes keeps
    #: accelerating until GUID_TIMEOUT (docs/architecture.md, "Tracking the plan"); off by default
    setpoint_accel_ff: bool = False
    #: setpoints sample the plan this far ahead [s]: the autopilot's lag behind a plan it cannot
    #: follow; with a jerk-limited plan (--jerk-limit) none, since there it doubles the error
    setpoint_lead_s: float = 0.2
    setpoint_hz: float = 10.0  #: setpoint stream rate [Hz, mission time], ≥ 10
    replan_reset_m: float = 1.5  #: plan from the measurement when it is this far from the plan ...
    replan_reset_mps: float = 1.5  #: ... or its velocity this far from the plan's [m/s]
    #: ... both times the fleet's speed scale (core.governor), but never below these [m, m/s]:
    #: a vehicle lagging its plan by 1.3 m chases it at ~1.3 m/s past the setpoint's velocity,
    #: while its neighbours, slowed to 20 %, plan with 1 m/s and 0.1 m/s² (72 vehicles
    #: --force: starved agents' vehicles flew up to 2.4 times the slowed bound, and one of them
    #: into a neighbour: 1.23 m in the ellipsoid metric)
    replan_reset_floor_m: float = 0.3
    replan_reset_floor_mps: float = 0.3
    telemetry_timeout_s: float = 0.6  #: own telemetry older than this: skip the step [s]
    telemetry_timeout_wall_s: float = 0.1  #: ... and older than this [s wall]
    #: silent this long (no telemetry, or no word from its agent): vehicle lost [s wall]. Shorter
    #: silences are stalls: neighbours avoid where it could have got to, and it rejoins
    link_lost_wall_s: float = 6.0
    takeoff_timeout_s: float = 60.0  #: takeoff to the slot altitude [s]
    healthy_timeout_wall_s: float = 120.0  #: vehicle healthy (EKF, home) [s wall]
    form_tol_m: float = 0.6  #: start formation reached when every vehicle is this close [m]
    #: GUID_TIMEOUT each agent sets on its vehicle [s] (sitl/params/copter-gcs.parm too): a
    #: frozen computer's vehicle stops its target this long after its last setpoint
    #: (DegradeConfig.frozen_run_s = h + lead + this + 0.2 s)
    guid_timeout_s: float = 1.0
    #: the live planner's floor [m, fleet ENU z]: never planned lower, and never above 0.5 m below
    #: the lowest goal (core.tick.live_dmpc_config). At z = 0 a vehicle descending at 0.9 m/s on
    #: a shifted plan (fallback) came down to the ground and sat there for the rest of the run
    floor_m: float = 2.0
    #: the live floor bounds z + this · v_z [s] (DmpcConfig.floor_lead_s; not with an autopilot
    #: model, whose plan brakes as the autopilot does): ArduCopter brakes a descent at
    #: WPNAV_ACCEL_Z (1 m/s²), from WPNAV_SPEED_DN (1.5 m/s) in v²/2a = 1.1 m, of which the chord
    #: v_max/2a is 0.75 s, and lags its plan vertically by about 0.45 s more (real SITL: still
    #: down at 1.5 m/s while its setpoint's velocity was 0.9 m/s). Real SITL, 13 vehicles
    #: grid -> O at 4 m, no stall, lowest copter: 0.82 m without a lead, 0.89 m at 0.75 s, 2.09 m
    #: at 1.2 s
    floor_lead_s: float = 1.2
    #: the live planner's vertical acceleration bound (DmpcConfig.accel_max_z_mps2; not with an
    #: autopilot model, which has its own) [m/s²]: ArduCopter's WPNAV_ACCEL_Z, where its shaper
    #: caps a GUIDED target. Planned at 2.5 m/s², the copter lagged its plan and then overshot
    #: it (offline, 13 embedded copters grid -> O at 4 m: one to 0.34 m above the ground)
    accel_max_z_mps2: float = 1.0
    #: ArduCopter's LAND (its defaults; sitl/builtin/params.py): WPNAV_SPEED_DN (LAND_SPEED_HIGH
    #: 0) down to LAND_ALT_LOW above home, LAND_SPEED below [m/s, m]
    land_speed_high_mps: float = 1.5
    land_alt_low_m: float = 10.0
    land_speed_mps: float = 0.5
    #: before LAND the DMPC flies every vehicle straight down to this height above its home
    #: (at least 1 m above the planner's floor) [m]: ArduCopter's LAND comes down unsupervised,
    #: at LAND_SPEED below LAND_ALT_LOW (from 10 m 20 s; from this height 6 s); 0: no descent
    descend_to_m: float = 3.0
    #: waiting for a landing: at least this long [s, mission], else 1.5 x the descent + 10 s (the
    #: land detector and disarm, slower LAND_SPEED parameters)
    land_wait_min_s: float = 60.0

    def land_time_s(self, height_m: float) -> float:
        """How long ArduCopter's LAND takes to come down ``height_m`` [m above home] [s,
        mission], at the LAND speeds above (no touch-down detection; an unknown height, NaN, as on
        the ground)."""
        h = max(0.0, float(height_m)) if math.isfinite(height_m) else 0.0
        high = max(0.0, h - self.land_alt_low_m)
        return high / self.land_speed_high_mps + (h - high) / self.land_speed_mps

    def land_wait_s(self, height_m: float) -> float:
        """How long to wait for a vehicle ``height_m`` [m] above home to land and disarm [s,
        mission]: 1.5 x its descent + 10 s, at least ``land_wait_min_s`` (from 90 m: 73 s of
        descent, a 120 s wait; from 50 m, the paper's A: 80 s; a fixed 60 s gave up on paper-A at
        k_tight 3, 60-90 m up, while it came down)."""
        return max(self.land_wait_min_s, 1.5 * self.land_time_s(height_m) + 10.0)


#: The defaults, as instances (read these; do not repeat their numbers elsewhere).
SAFETY = SafetyConfig()
LIMITS = LimitsConfig()
TIMING = TimingConfig()
ARRIVAL = ArrivalConfig()
DEGRADE = DegradeConfig()
PORTS = PortsConfig()
LIVE = LiveConfig()


@dataclass(frozen=True)
class RunConfig:
    """The effective configuration of one run, as logged in the MCAP metadata ``config``.

    ``dmpc`` holds the planner's full :class:`core.dmpc.DmpcConfig` as a dict (kept as data here
    so that this module needs nothing above it); :meth:`safety` is what every separation verdict
    of the run uses.
    """

    safety: SafetyConfig = field(default_factory=SafetyConfig)
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    timing: TimingConfig = field(default_factory=TimingConfig)
    arrival: ArrivalConfig = field(default_factory=ArrivalConfig)
    degrade: DegradeConfig = field(default_factory=DegradeConfig)
    ports: PortsConfig = field(default_factory=PortsConfig)
    live: LiveConfig = field(default_factory=LiveConfig)
    dmpc: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (the MCAP metadata form)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> "RunConfig":
        """Inverse of :meth:`to_dict`; missing sections or fields take their defaults, unknown
        fields are ignored (a log written by another version still reads)."""
        d = d or {}
        parts: dict[str, Any] = {}
        for f in fields(cls):
            if f.name == "dmpc":
                parts["dmpc"] = dict(d.get("dmpc") or {})
                continue
            sub_cls = f.default_factory  # the section's dataclass
            sub = d.get(f.name) or {}
            known = {sf.name for sf in fields(sub_cls)}
            parts[f.name] = sub_cls(**{k: v for k, v in sub.items() if k in known})
        return cls(**parts)
