"""Multicopter physics and an ArduCopter-like flight controller, free of I/O.

Frames: the local frame is NED in metres about the vehicle's EKF origin, which is its home
(set when the position estimate becomes ready, on the ground at the ``--home`` location).
Velocities are m/s, accelerations m/s², angles radians unless a name says ``_deg``/``_cd``.

The controller imitates ArduCopter's AC_PosControl as GUIDED uses it: the commanded
position/velocity/acceleration is first *shaped* into a jerk-limited desired trajectory
(``shape_pos_vel_accel``: position error → velocity by a sqrt controller, velocity error →
acceleration by a sqrt controller, acceleration slewed by the jerk limit), and the vehicle then
tracks that desired trajectory with the PSC_POSXY_P / PSC_VELXY_PID / PSC_POSZ_P / PSC_VELZ_P
loops. A consequence shared with ArduCopter: velocity in a position+velocity target is
feed-forward, so a fixed position with a non-zero velocity settles |v|/Kp past the position.

The math uses plain floats (3-vectors as separate variables): for 3-vectors that is several
times faster than numpy in CPython, and this loop runs at 100 Hz per vehicle.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

from sitl.builtin.params import ParamStore

GRAVITY_MSS = 9.80665
#: ArduPilot's LOCATION_SCALING_FACTOR: metres per degree of latitude (flat-earth offsets).
M_PER_DEG = 111318.84502145034

# ArduCopter custom mode numbers (HEARTBEAT.custom_mode).
STABILIZE, ACRO, ALT_HOLD, AUTO, GUIDED, LOITER, RTL, CIRCLE = 0, 1, 2, 3, 4, 5, 6, 7
LAND, DRIFT, SPORT, POSHOLD, BRAKE, SMART_RTL = 9, 11, 13, 16, 17, 21
MODE_NAMES = {STABILIZE: "STABILIZE", ACRO: "ACRO", ALT_HOLD: "ALT_HOLD", AUTO: "AUTO",
              GUIDED: "GUIDED", LOITER: "LOITER", RTL: "RTL", CIRCLE: "CIRCLE", LAND: "LAND",
              DRIFT: "DRIFT", SPORT: "SPORT", POSHOLD: "POSHOLD", BRAKE: "BRAKE",
              SMART_RTL: "SMART_RTL"}
#: Modes this simulator flies. Others are refused like an unknown mode.
SUPPORTED_MODES = frozenset({STABILIZE, ALT_HOLD, AUTO, GUIDED, LOITER, RTL, LAND, BRAKE,
                             POSHOLD})
#: Modes ArduCopter needs a position estimate for (mode change refused without one).
POSITION_MODES = frozenset({AUTO, GUIDED, LOITER, RTL, BRAKE, POSHOLD, CIRCLE, SMART_RTL})
#: Modes ArduCopter refuses to arm in ("Arm: BRAKE mode not armable").
NOT_ARMABLE_MODES = frozenset({AUTO, RTL, LAND, BRAKE, CIRCLE, SMART_RTL})

# Guided sub-modes, as ModeGuided::SubMode.
SUB_TAKEOFF, SUB_POS, SUB_POSVELACCEL, SUB_VELACCEL, SUB_ACCEL = range(5)

# Severities (MAV_SEVERITY_*).
SEV_CRITICAL, SEV_WARNING, SEV_NOTICE, SEV_INFO = 2, 4, 5, 6

LAND_DETECT_S = 1.0        # ArduCopter LAND_DETECTOR_TRIGGER_SEC
SPOOL_UP_S = 2.5          # spool-up + throttle slew to lift-off (real SITL: 0.5 m at 3.7 s)
BRAKE_DECEL_MSS = 7.5      # BRAKE_MODE_DECEL_RATE 750 cm/s²
HORIZ_LAG_S = 0.12         # attitude response: thrust tilt follows the lean target
VERT_LAG_S = 0.05          # throttle response
DRAG_PER_S = 0.06          # linear air drag on airspeed, 1/s (fits SITL's stop times)


def sqrt_controller(error: float, p: float, second_ord_lim: float, dt: float) -> float:
    """ArduPilot's sqrt_controller: linear near zero, sqrt(2·a·e) beyond ``lim/p²``."""
    if second_ord_lim <= 0.0:
        rate = error * p
    elif p == 0.0:
        rate = math.copysign(math.sqrt(2.0 * second_ord_lim * abs(error)), error)
    else:
        linear_dist = second_ord_lim / (p * p)
        if error > linear_dist:
            rate = math.sqrt(2.0 * second_ord_lim * (error - linear_dist / 2.0))
        elif error < -linear_dist:
            rate = -math.sqrt(2.0 * second_ord_lim * (-error - linear_dist / 2.0))
        else:
            rate = error * p
    if dt > 0.0:  # do not overshoot the error in one step
        lim = abs(error) / dt
        rate = max(-lim, min(lim, rate))
    return rate


def _sqrt_controller_2d(ex: float, ey: float, p: float, lim: float,
                        dt: float) -> tuple[float, float]:
    n = math.hypot(ex, ey)
    if n <= 1e-9:
        return 0.0, 0.0
    r = sqrt_controller(n, p, lim, dt)
    return ex * r / n, ey * r / n


def _limit_2d(x: float, y: float, lim: float) -> tuple[float, float]:
    n = math.hypot(x, y)
    if n > lim > 0.0:
        return x * lim / n, y * lim / n
    return x, y


def wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


#: The simulator's boot when it is started as a process (``--ready-s``) [s, simulated]: the
#: sequence real SITL goes through in ~42 s (vehicle.py's boot timeline), in 2 s
BOOT_S = 2.0


@dataclass(frozen=True)
class VehicleConfig:
    """Static simulation settings of one vehicle.

    ``ready_s``: simulated seconds from the first connection until the position estimate is
    ready (pre-arm checks pass, home set). ``gps_fix_s``: when GPS reports a 3D fix.
    ``wind_mps`` blows *from* ``wind_from_deg`` (like SIM_WIND_DIR); ``wind_turb_mps`` is the
    standard deviation of a slow gust process. ``gps_noise_m``: standard deviation of the
    position estimate's error (a Gauss-Markov process, correlation 2 s), seeded by ``seed``.
    """

    home_lat_deg: float
    home_lon_deg: float
    home_alt_m: float
    home_hdg_deg: float = 0.0
    ready_s: float = 5.0
    gps_fix_s: float = 1.9
    wind_mps: float = 0.0
    wind_from_deg: float = 180.0
    wind_turb_mps: float = 0.0
    gps_noise_m: float = 0.0
    seed: int = 0
    dt_s: float = 0.01

    def __post_init__(self) -> None:
        if not -90.0 <= self.home_lat_deg <= 90.0 or not -180.0 <= self.home_lon_deg <= 180.0:
            raise ValueError(f"home {self.home_lat_deg},{self.home_lon_deg} is not a lat,lon")
        for name in ("ready_s", "gps_fix_s", "wind_mps", "wind_turb_mps", "gps_noise_m"):
            if getattr(self, name) < 0.0 or not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be a finite number >= 0")
        if not 0.0 < self.dt_s <= 0.05:
            raise ValueError("dt_s must be in (0, 0.05] s")


class Vehicle:
    """One simulated ArduCopter: state, flight modes, GUIDED targets and physics.

    Call :meth:`step` every ``config.dt_s`` of simulated time. Commands return
    ``(ok, text_or_None)``; STATUSTEXTs the autopilot would print accumulate in
    :attr:`statustexts` as ``(severity, text)`` for the link to send.
    """

    def __init__(self, config: VehicleConfig, params: ParamStore) -> None:
        self.cfg = config
        self.params = params
        self.rng = random.Random(config.seed)
        self.t_s = 0.0                       # simulated time since boot [s]
        self.statustexts: list[tuple[int, str]] = []
        # Truth state, NED about home [m, m/s, m/s²].
        self.pn = self.pe = self.pd = 0.0
        self.vn = self.ve = self.vd = 0.0
        self.an = self.ae = self.ad = 0.0    # thrust acceleration actually produced (no gravity)
        self.yaw = math.radians(config.home_hdg_deg)
        self.yaw_rate = 0.0
        self.roll = self.pitch = 0.0
        # Estimate error (GPS noise), m.
        self.en = self.ee = self.ed = 0.0
        self._noise_next_t = 0.0
        # Wind (gust part varies slowly).
        self._gn = self._ge = 0.0
        # Status.
        self.mode = STABILIZE
        self.armed = False
        self.land_complete = True
        self.gps_fix = False
        self.ekf_ready = False
        self.home_set = False
        self.home_ned = (0.0, 0.0, 0.0)     # home relative to the EKF origin [m; NED]
        self.home_version = 0               # bumped whenever home is (re)set
        self._land_detect_t = 0.0
        self._boot_stage = 0
        self._prearm_report_t = 30.0     # PREARM_DISPLAY_PERIOD: first report 30 s after boot
        self._landed_since = 0.0
        self._armed_at = 0.0
        # Battery.
        self.batt_used_mah = 0.0
        self.batt_current_a = 0.0
        self.batt_voltage_v = 12.6
        # Controller desired trajectory (shaped), NED.
        self._reset_desired()
        self._vi_n = self._vi_e = 0.0       # velocity-loop integrator [m/s²]
        self._ven_prev = self._vee_prev = 0.0
        self.acc_tgt_n = self.acc_tgt_e = self.acc_tgt_d = 0.0
        # Guided command.
        self.sub = SUB_POS
        self.tp_n = self.tp_e = self.tp_d = 0.0    # target position
        self.tv_n = self.tv_e = self.tv_d = 0.0    # target velocity (feed-forward)
        self.ta_n = self.ta_e = self.ta_d = 0.0    # target acceleration
        self.target_mask = 0x0DF8
        self.guided_update_t = 0.0
        self.yaw_target: float | None = None
        self.yaw_rate_target: float | None = None
        self.speed_override_mps: float | None = None     # DO_CHANGE_SPEED (mode-local)
        self.speed_up_override_mps: float | None = None
        self.speed_dn_override_mps: float | None = None
        self.takeoff_alt_m = 0.0
        self._takeoff_t = 0.0
        # RTL / LAND state.
        self._rtl_stage = ""
        self._rtl_stage_t = 0.0

    # ------------------------------------------------------------------ helpers
    def _p(self, name: str) -> float:
        return self.params.get(name)

    def text(self, severity: int, text: str) -> None:
        self.statustexts.append((severity, text[:50]))

    def _reset_desired(self) -> None:
        self.dp_n, self.dp_e, self.dp_d = self.pn, self.pe, self.pd
        self.dv_n, self.dv_e, self.dv_d = self.vn, self.ve, self.vd
        self.da_n = self.da_e = self.da_d = 0.0

    @property
    def initialised(self) -> bool:
        """ArduCopter's ap.initialised: boot finished ("ArduPilot Ready", 0.08 ready_s)."""
        return self._boot_stage >= 1

    @property
    def pos_ned_m(self) -> tuple[float, float, float]:
        """True position [m; NED about the EKF origin = --home]."""
        return self.pn, self.pe, self.pd

    @property
    def vel_ned_mps(self) -> tuple[float, float, float]:
        """True velocity [m/s; NED]."""
        return self.vn, self.ve, self.vd

    @property
    def est_pos_ned_m(self) -> tuple[float, float, float]:
        """The position estimate (truth + GPS-noise error) [m; NED about home]."""
        return self.pn + self.en, self.pe + self.ee, self.pd + self.ed

    def location(self, n: float, e: float, d: float) -> tuple[float, float, float]:
        """NED offset from home → (lat_deg, lon_deg, alt_m AMSL), ArduPilot's flat-earth offset."""
        dlat = n / M_PER_DEG
        lat = self.cfg.home_lat_deg + dlat
        scale = max(math.cos(math.radians(self.cfg.home_lat_deg + dlat / 2.0)), 0.01)
        return lat, self.cfg.home_lon_deg + e / (M_PER_DEG * scale), self.cfg.home_alt_m - d

    def ned_of(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        """(lat, lon) → (north_m, east_m) from home, ArduPilot's get_distance_NE."""
        scale = max(math.cos(math.radians((lat_deg + self.cfg.home_lat_deg) / 2.0)), 0.01)
        return ((lat_deg - self.cfg.home_lat_deg) * M_PER_DEG,
                (lon_deg - self.cfg.home_lon_deg) * M_PER_DEG * scale)

    @property
    def landed_state(self) -> int:
        """MAV_LANDED_STATE: 1 on ground, 2 in air, 3 taking off, 4 landing."""
        if self.land_complete:
            return 1
        if self.mode == LAND or (self.mode == RTL and self._rtl_stage == "land"):
            return 4
        if self.mode == GUIDED and self.sub == SUB_TAKEOFF:
            return 3
        return 2

    def prearm_failure(self, arming: bool = False) -> str | None:
        """The first failing pre-arm check for the current mode, worded as ArduCopter does.

        Timeline in fractions of ``ready_s`` R, measured on real SITL (R ≈ 42 s): "System not
        initialised" until 0.08 R, accels/gyros settle by 0.38 R, GPS fix 0.38 R, EKF origin and
        home 0.46 R, non-GPS modes (STABILIZE) armable at 0.55 R (SITL ~23 s), GPS modes
        (GUIDED, ...) at R ("EKF3 IMU0 is using GPS", SITL ~41 s: "Need Position Estimate"
        before). ``arming``: prefix "Arm:" as during an arm attempt
        (AP_Arming::check_failed), else "PreArm:" as in the periodic report.
        """
        r = self.cfg.ready_s
        t = self.t_s
        why = None
        if t < 0.08 * r:
            why = "System not initialised"
        elif t < 0.14 * r:
            why = "EKF attitude is bad"
        elif t < 0.28 * r:
            why = "Accels inconsistent"
        elif t < 0.38 * r:
            why = "Gyros inconsistent"
        elif self.mode in POSITION_MODES and not self.gps_fix:
            why = "GPS 1: Bad fix"
        elif not self.home_set:
            why = "AHRS: waiting for home"
        elif self.mode in POSITION_MODES and not self.ekf_ready:
            why = "Need Position Estimate"
        elif t < 0.55 * r:
            why = "AHRS: EKF3 not ready"
        if why is None:
            return None
        return ("Arm: " if arming else "PreArm: ") + why

    # ------------------------------------------------------------------ commands
    def set_mode(self, mode: int) -> tuple[bool, str | None]:
        """Change flight mode as ArduCopter's set_mode would; False with a reason if refused."""
        if mode not in SUPPORTED_MODES:
            return False, f"Mode change failed: mode {mode} not supported"
        name = MODE_NAMES[mode]
        # Copter::set_mode: disarmed, any mode is allowed (arming checks catch the rest).
        if self.armed and mode in POSITION_MODES and not self.ekf_ready:
            return False, f"Mode change to {name} failed: requires position"
        if mode == AUTO and self.armed and self.land_complete:
            return False, "Auto: Missing Takeoff Cmd"
        if mode == self.mode:
            return True, None
        self.mode = mode
        self._enter_mode()
        return True, None

    def _enter_mode(self) -> None:
        n, e, d = self.est_pos_ned_m
        self.speed_override_mps = None
        self.speed_up_override_mps = self.speed_dn_override_mps = None
        self.yaw_target = None
        self.yaw_rate_target = None
        if not self.land_complete:
            self._reset_desired_to_estimate()
        if self.mode == GUIDED:
            # ModeGuided::init: hold the current position (stopping point).
            self._hold_stopping_point()
        elif self.mode in (BRAKE, LOITER, POSHOLD, AUTO, ALT_HOLD, LAND):
            self.tp_n, self.tp_e, self.tp_d = self._stopping_point()
        elif self.mode == RTL:
            self._rtl_stage = "climb"
            self._rtl_stage_t = self.t_s
            self.tp_n, self.tp_e = self._stopping_point()[:2]
            self.tp_d = min(d, self.home_ned[2] - self._p("RTL_ALT") / 100.0)

    def _reset_desired_to_estimate(self) -> None:
        n, e, d = self.est_pos_ned_m
        self.dp_n, self.dp_e, self.dp_d = n, e, d
        self.dv_n, self.dv_e, self.dv_d = self.vn, self.ve, self.vd
        self.da_n = self.da_e = self.da_d = 0.0

    def _stopping_point(self) -> tuple[float, float, float]:
        """Where the vehicle stops if it brakes now (horizontal WPNAV_ACCEL, vertical ACCEL_Z)."""
        n, e, d = self.est_pos_ned_m
        acc = max(self._p("WPNAV_ACCEL") / 100.0, 0.5)
        sp = math.hypot(self.vn, self.ve)
        stop = sp * sp / (2.0 * acc)
        if sp > 1e-3:
            n += self.vn / sp * stop
            e += self.ve / sp * stop
        accz = max(self._p("WPNAV_ACCEL_Z") / 100.0, 0.5)
        d += self.vd * abs(self.vd) / (2.0 * accz)
        return n, e, min(d, 0.0)

    def arm(self, force: bool = False) -> tuple[bool, str | None]:
        """MAV_CMD_COMPONENT_ARM_DISARM p1=1 (force: p2=2989 skips checks, as in ArduPilot)."""
        if self.armed:
            return True, None
        if not force:
            reason = self.prearm_failure(arming=True)   # pre-arm checks, then arm checks
            if reason:
                return False, reason
            if self.mode in NOT_ARMABLE_MODES:
                return False, f"Arm: {MODE_NAMES[self.mode]} mode not armable"
        self.armed = True
        self.land_complete = True
        if self.ekf_ready:
            # ArduCopter moves home to where it arms (the EKF origin stays put).
            self.home_ned = self.est_pos_ned_m
            self.home_version += 1
        self._armed_at = self.t_s
        self._landed_since = self.t_s
        self._vi_n = self._vi_e = 0.0
        self._reset_desired()
        self.text(SEV_INFO, "Arming motors")
        return True, None

    def disarm(self, force: bool = False, reason: str = "") -> tuple[bool, str | None]:
        """Disarm; refused while flying unless forced (p2=21196), as ArduCopter."""
        if not self.armed:
            return True, None
        if not self.land_complete and not force:
            return False, None   # AP_Arming_Copter::disarm: silently refused while flying
        self.armed = False
        self.land_complete = True
        if reason:
            self.text(SEV_INFO, reason)
        self.text(SEV_INFO, "Disarming motors")
        return True, None

    def takeoff(self, alt_m: float) -> tuple[bool, str | None]:
        """MAV_CMD_NAV_TAKEOFF in GUIDED: climb to ``alt_m`` above home."""
        if self.mode != GUIDED:
            return False, None
        if not self.armed:
            return False, None
        if not self.land_complete:
            return False, None   # ArduCopter refuses a takeoff while flying
        if not self.ekf_ready:
            return False, None   # armed on the predicted position only: position_ok() false
        home_d = self.home_ned[2]
        cur_alt = home_d - self.est_pos_ned_m[2]
        alt_m = max(alt_m, self._p("PILOT_TKOFF_ALT") / 100.0)
        if alt_m <= cur_alt:
            return False, None
        n, e, _ = self.est_pos_ned_m
        self.sub = SUB_TAKEOFF
        self.tp_n, self.tp_e, self.tp_d = n, e, home_d - alt_m
        self.tv_n = self.tv_e = self.tv_d = 0.0
        self.ta_n = self.ta_e = self.ta_d = 0.0
        self.takeoff_alt_m = alt_m
        self._takeoff_t = self.t_s
        self.yaw_target = None
        self.yaw_rate_target = None
        return True, None

    def set_guided_target(self, mask: int, pos: tuple[float, float, float] | None,
                          vel: tuple[float, float, float] | None,
                          acc: tuple[float, float, float] | None,
                          yaw: float | None, yaw_rate: float | None) -> None:
        """Apply a decoded SET_POSITION_TARGET_* (already in local NED), as ModeGuided does.

        ``None`` means "ignored" in the type_mask. Combinations follow
        GCS_MAVLINK_Copter::handle_message_set_position_target_local_ned: position+velocity
        (acceleration optional) → pos-vel-accel; velocity only → vel-accel (times out);
        acceleration only → accel (times out); position only → position; anything else
        stops the vehicle (ModeGuided::init).
        """
        if self.mode != GUIDED:
            return
        self.guided_update_t = self.t_s
        self.target_mask = mask
        a = acc or (0.0, 0.0, 0.0)
        if pos is not None and vel is not None:
            self.sub = SUB_POSVELACCEL
            (self.tp_n, self.tp_e, self.tp_d), (self.tv_n, self.tv_e, self.tv_d) = pos, vel
        elif pos is None and vel is not None:
            self.sub = SUB_VELACCEL
            self.tv_n, self.tv_e, self.tv_d = vel
        elif pos is None and vel is None and acc is not None:
            self.sub = SUB_ACCEL
            self.tv_n, self.tv_e, self.tv_d = self.vn, self.ve, self.vd
        elif pos is not None and vel is None and acc is None:
            self.sub = SUB_POS
            self.tp_n, self.tp_e, self.tp_d = pos
            self.tv_n = self.tv_e = self.tv_d = 0.0
        else:
            self.stop_guided()
            return
        if self.sub != SUB_POS:
            self.ta_n, self.ta_e, self.ta_d = a
        else:
            self.ta_n = self.ta_e = self.ta_d = 0.0
        self.yaw_target = yaw
        self.yaw_rate_target = yaw_rate if yaw is None else None

    def stop_guided(self) -> None:
        """ModeGuided::init(true): stop at the stopping point and hold."""
        if self.mode == GUIDED:
            self._hold_stopping_point()

    def _hold_stopping_point(self) -> None:
        """GUIDED position sub-mode targeting the stopping point, zero velocity and acceleration."""
        self.sub = SUB_POS
        self.tp_n, self.tp_e, self.tp_d = self._stopping_point()
        self.tv_n = self.tv_e = self.tv_d = 0.0
        self.ta_n = self.ta_e = self.ta_d = 0.0
        self.target_mask = 0x0DF8
        self.guided_update_t = self.t_s

    def set_yaw(self, angle_deg: float, rate_dps: float, direction: int, relative: bool) -> bool:
        """MAV_CMD_CONDITION_YAW in GUIDED."""
        if self.mode != GUIDED or self.land_complete:
            return False
        if relative:
            sign = -1.0 if direction < 0 else 1.0
            self.yaw_target = wrap_pi(self.yaw + sign * math.radians(angle_deg))
        else:
            self.yaw_target = wrap_pi(math.radians(angle_deg))
        self.yaw_rate_target = None
        return True

    # ------------------------------------------------------------------ simulation
    def step(self) -> None:
        """Advance the simulation by one ``dt_s`` of simulated time."""
        dt = self.cfg.dt_s
        self.t_s += dt
        t = self.t_s
        self._update_estimator(t)
        if self.armed and not self.land_complete:
            self._fly(dt)
        else:
            self._on_ground(dt)
        self._physics(dt)
        self._land_detector(dt)
        self._battery(dt)

    def _update_estimator(self, t: float) -> None:
        self._estimator_events(t)
        self._turbulence()

    def _estimator_events(self, t: float) -> None:
        """Boot timeline, pre-arm reports and the GPS-noise process at simulated time ``t``.

        Does nothing before :meth:`next_estimator_event_s` (a vectorised stepper calls it only
        then).
        """
        r = self.cfg.ready_s
        if self._boot_stage == 0 and t >= 0.08 * r:
            self._boot_stage = 1
            self.text(SEV_INFO, "ArduPilot Ready")
            if self.mode != STABILIZE and not self.armed:
                # Real SITL: a mode set before initialisation is lost, init sets STABILIZE.
                self.mode = STABILIZE
                self._enter_mode()
        if self._boot_stage == 1 and t >= 0.14 * r:
            self._boot_stage = 2
            self.text(SEV_INFO, "EKF3 IMU0 initialised")
            self.text(SEV_INFO, "AHRS: EKF3 active")
        if self._boot_stage == 2 and t >= 0.26 * r:
            self._boot_stage = 3
            self.text(SEV_INFO, "GPS 1: detected u-blox")
        if not self.gps_fix and t >= self.cfg.gps_fix_s:
            self.gps_fix = True
        if not self.home_set and t >= 0.46 * self.cfg.ready_s and self.gps_fix:
            # EKF origin (= --home) and home are set; the position is not yet trusted.
            self.home_set = True
            self.home_ned = self.est_pos_ned_m if self.armed else (0.0, 0.0, 0.0)
            self.home_version += 1
            self.text(SEV_INFO, "EKF3 IMU0 origin set")
            self.text(SEV_INFO, f"Field Elevation Set: {self.cfg.home_alt_m:.0f}m")
        if not self.ekf_ready and t >= self.cfg.ready_s and self.home_set:
            self.ekf_ready = True
            self.text(SEV_INFO, "EKF3 IMU0 is using GPS")
        if (not self.armed and t >= self._prearm_report_t
                and (why := self.prearm_failure()) is not None):
            # AP_Arming::update: report failing pre-arm checks every 30 s while disarmed.
            self.text(SEV_CRITICAL, why)
            self._prearm_report_t = t + 30.0
        sigma = self.cfg.gps_noise_m
        if sigma > 0.0 and t >= self._noise_next_t:
            # Gauss-Markov error updated at 10 Hz: correlation time 2 s, stationary std sigma.
            h, tau = 0.1, 2.0
            k = math.exp(-h / tau)
            s = sigma * math.sqrt(1.0 - k * k)
            g = self.rng.gauss
            self.en = k * self.en + s * g(0.0, 1.0)
            self.ee = k * self.ee + s * g(0.0, 1.0)
            self.ed = k * self.ed + 0.5 * s * g(0.0, 1.0)   # height is baro-fused: tighter
            self._noise_next_t = t + h

    def _turbulence(self) -> None:
        """One step of the gust process (two draws per step when ``wind_turb_mps`` > 0)."""
        turb = self.cfg.wind_turb_mps
        if turb > 0.0:
            k = math.exp(-self.cfg.dt_s / 5.0)
            s = turb * math.sqrt(1.0 - k * k)
            self._gn = k * self._gn + s * self.rng.gauss(0.0, 1.0)
            self._ge = k * self._ge + s * self.rng.gauss(0.0, 1.0)

    def next_estimator_event_s(self) -> float:
        """Earliest simulated time [s] at which :meth:`_estimator_events` may change anything.

        Conservative: the event may turn out to do nothing (then ask again). Once the vehicle is
        fully ready (EKF using GPS, past 0.55 R) no pre-arm check can fail, so the 30 s report
        never fires again.
        """
        r = self.cfg.ready_s
        when = math.inf
        if self._boot_stage < 3:
            when = (0.08, 0.14, 0.26)[self._boot_stage] * r
        if not self.gps_fix:
            when = min(when, self.cfg.gps_fix_s)
        elif not self.home_set:          # home needs the fix, the EKF needs home
            when = min(when, 0.46 * r)
        elif not self.ekf_ready:
            when = min(when, r)
        if not (self.ekf_ready and self.gps_fix and self.home_set and self.t_s >= 0.55 * r):
            when = min(when, self._prearm_report_t)
        if self.cfg.gps_noise_m > 0.0:
            when = min(when, self._noise_next_t)
        return when

    def _on_ground(self, dt: float) -> None:
        """Disarmed or landed: motors at most ground idle; ArduCopter's ground handling."""
        self.acc_tgt_n = self.acc_tgt_e = 0.0
        self.acc_tgt_d = 0.0
        self._vi_n = self._vi_e = 0.0
        self._reset_desired_to_estimate()
        if not self.armed:
            return
        t = self.t_s
        if self.mode == GUIDED and self.sub == SUB_TAKEOFF and t - self._takeoff_t >= SPOOL_UP_S:
            # Land detector clears land_complete once the motors are at takeoff throttle.
            self.land_complete = False
            self._reset_desired_to_estimate()
            return
        if self.mode in (LAND, RTL):
            self.disarm(reason="")
            return
        delay = self._p("DISARM_DELAY")
        if delay > 0 and t - self._landed_since >= delay:
            self.disarm(reason="")

    def _fly(self, dt: float) -> None:
        p = self._p
        mode = self.mode
        n, e, d = self.est_pos_ned_m
        acc_xy = max(p("WPNAV_ACCEL") / 100.0, 0.1)
        acc_z = max(p("WPNAV_ACCEL_Z") / 100.0, 0.1)
        jerk_xy = max(p("PSC_JERK_XY"), 0.1)
        jerk_z = max(p("PSC_JERK_Z"), 0.1)
        speed_xy = self.speed_override_mps or max(p("WPNAV_SPEED") / 100.0, 0.1)
        speed_up = self.speed_up_override_mps or max(p("WPNAV_SPEED_UP") / 100.0, 0.1)
        speed_dn = self.speed_dn_override_mps or max(p("WPNAV_SPEED_DN") / 100.0, 0.1)
        # Horizontal command: (kind, pos, vel, acc); vertical likewise.
        hz_pos = True
        vz_pos = True
        pn_c, pe_c, pd_c = self.tp_n, self.tp_e, self.tp_d
        vn_c = ve_c = vd_c = 0.0
        an_c = ae_c = ad_c = 0.0
        manual_thrust = None
        if mode == GUIDED:
            sub = self.sub
            timed_out = self.t_s - self.guided_update_t > p("GUID_TIMEOUT")
            if sub == SUB_TAKEOFF:
                if abs(d - self.tp_d) < 0.1 or d < self.tp_d:
                    # Takeoff complete: hold here (ModeGuided switches to position control).
                    self.sub = SUB_POS
            elif sub in (SUB_POSVELACCEL, SUB_VELACCEL, SUB_ACCEL):
                if timed_out:
                    # GUID_TIMEOUT: velocity and acceleration zeroed; position kept.
                    self.tv_n = self.tv_e = self.tv_d = 0.0
                    self.ta_n = self.ta_e = self.ta_d = 0.0
                    if self.yaw_rate_target is not None:
                        self.yaw_rate_target = None
                if sub == SUB_POSVELACCEL:
                    # The guided target itself moves with its velocity (update_pos_vel_accel).
                    self.tp_n += self.tv_n * dt + 0.5 * self.ta_n * dt * dt
                    self.tp_e += self.tv_e * dt + 0.5 * self.ta_e * dt * dt
                    self.tp_d += self.tv_d * dt + 0.5 * self.ta_d * dt * dt
                    self.tv_n += self.ta_n * dt
                    self.tv_e += self.ta_e * dt
                    self.tv_d += self.ta_d * dt
                    pn_c, pe_c, pd_c = self.tp_n, self.tp_e, self.tp_d
                    vn_c, ve_c, vd_c = self.tv_n, self.tv_e, self.tv_d
                    an_c, ae_c, ad_c = self.ta_n, self.ta_e, self.ta_d
                else:
                    if sub == SUB_ACCEL:
                        self.tv_n += self.ta_n * dt
                        self.tv_e += self.ta_e * dt
                        self.tv_d += self.ta_d * dt
                        if timed_out:
                            self.tv_n = self.tv_e = self.tv_d = 0.0
                    hz_pos = vz_pos = False
                    vn_c, ve_c, vd_c = self.tv_n, self.tv_e, self.tv_d
                    an_c, ae_c, ad_c = self.ta_n, self.ta_e, self.ta_d
                    self.tp_n, self.tp_e, self.tp_d = self.dp_n, self.dp_e, self.dp_d
            pd_c = min(pd_c, 0.0)
        elif mode == BRAKE:
            hz_pos = False
            acc_xy = BRAKE_DECEL_MSS
            jerk_xy = max(jerk_xy, 2.0 * BRAKE_DECEL_MSS)
            if math.hypot(self.vn, self.ve) < 0.2:
                hz_pos = True
                if self._rtl_stage != "brake-hold":
                    self._rtl_stage = "brake-hold"
                    self.tp_n, self.tp_e = n, e
            else:
                self._rtl_stage = ""
        elif mode in (LOITER, ALT_HOLD, POSHOLD):
            # RC throttle is low in SITL by default: climb-rate input = -PILOT_SPEED_DN.
            vz_pos = False
            dn = p("PILOT_SPEED_DN") or p("PILOT_SPEED_UP")
            vd_c = dn / 100.0
            speed_dn = max(speed_dn, vd_c)
            if mode == ALT_HOLD:
                hz_pos = False
        elif mode == LAND or (mode == RTL and self._rtl_stage == "land"):
            vz_pos = False
            high = p("LAND_SPEED_HIGH") or p("WPNAV_SPEED_DN")
            above_home_m = self.home_ned[2] - d
            vd_c = (high if above_home_m > p("LAND_ALT_LOW") / 100.0 else p("LAND_SPEED")) / 100.0
            speed_dn = max(speed_dn, vd_c)
        elif mode == RTL:
            rtl_speed = p("RTL_SPEED")
            if rtl_speed > 0:
                speed_xy = rtl_speed / 100.0
            st = self._rtl_stage
            if st == "climb":
                if d <= self.tp_d + 0.3:
                    self._rtl_stage = "return"
                    self.tp_n, self.tp_e = self.home_ned[0], self.home_ned[1]
            elif st == "return":
                arrived = math.hypot(n - self.tp_n, e - self.tp_e) < 1.0
                if arrived and math.hypot(self.vn, self.ve) < 0.3:
                    self._rtl_stage = "loiter"
                    self._rtl_stage_t = self.t_s
            elif st == "loiter":
                if self.t_s - self._rtl_stage_t >= p("RTL_LOIT_TIME") / 1000.0:
                    self._rtl_stage = "land"
            pn_c, pe_c, pd_c = self.tp_n, self.tp_e, self.tp_d
        elif mode == AUTO:
            pass  # no mission: hold where AUTO was entered
        else:  # STABILIZE (and anything manual): throttle low, level attitude → it falls
            manual_thrust = 0.0

        if manual_thrust is not None:
            self.acc_tgt_n = self.acc_tgt_e = 0.0
            self.acc_tgt_d = GRAVITY_MSS   # thrust accel command 0 → net +g down
            self._reset_desired_to_estimate()
            self._auto_yaw = None
            self._yaw_control(dt)
            return

        # ---- shape the command into the desired trajectory (AC_PosControl input_*).
        kpa_xy = jerk_xy / acc_xy
        if hz_pos:
            # shape_pos_vel_accel_xy: KPv = jerk/(2·accel), approach decel = accel/2.
            kpv_xy = 0.5 * jerk_xy / acc_xy
            cvn, cve = _sqrt_controller_2d(pn_c - self.dp_n, pe_c - self.dp_e, kpv_xy,
                                           0.5 * acc_xy, dt)
            cvn, cve = _limit_2d(cvn, cve, speed_xy)
            vtn, vte = vn_c + cvn, ve_c + cve
        else:
            vtn, vte = _limit_2d(vn_c, ve_c, max(speed_xy, math.hypot(vn_c, ve_c)))
        can, cae = _sqrt_controller_2d(vtn - self.dv_n, vte - self.dv_e, kpa_xy, jerk_xy, dt)
        can, cae = _limit_2d(can, cae, acc_xy)
        atn, ate = can + an_c, cae + ae_c
        dan, dae = _limit_2d(atn - self.da_n, ate - self.da_e, jerk_xy * dt)
        self.da_n += dan
        self.da_e += dae

        kpa_z = jerk_z / acc_z
        if vz_pos:
            kpv_z = 0.5 * jerk_z / acc_z
            cvd = sqrt_controller(pd_c - self.dp_d, kpv_z, 0.5 * acc_z, dt)
            cvd = max(-speed_up, min(speed_dn, cvd))
            vtd = vd_c + cvd
        else:
            vtd = max(-speed_up, min(speed_dn, vd_c))
        cad = sqrt_controller(vtd - self.dv_d, kpa_z, jerk_z, dt)
        cad = max(-acc_z, min(acc_z, cad))
        atd = cad + ad_c
        self.da_d += max(-jerk_z * dt, min(jerk_z * dt, atd - self.da_d))

        self.dp_n += self.dv_n * dt + 0.5 * self.da_n * dt * dt
        self.dp_e += self.dv_e * dt + 0.5 * self.da_e * dt * dt
        self.dp_d += self.dv_d * dt + 0.5 * self.da_d * dt * dt
        self.dv_n += self.da_n * dt
        self.dv_e += self.da_e * dt
        self.dv_d += self.da_d * dt
        if not hz_pos:
            # Velocity-controlled axes carry no position error (AC_PosControl resets it).
            self.dp_n, self.dp_e = n, e
        if not vz_pos:
            self.dp_d = d

        # ---- track the desired trajectory (update_xy_controller / update_z_controller).
        kp_pos = p("PSC_POSXY_P")
        vtn = self.dv_n + kp_pos * (self.dp_n - n)
        vte = self.dv_e + kp_pos * (self.dp_e - e)
        ven, vee = vtn - self.vn, vte - self.ve
        kp_v, ki_v, kd_v = p("PSC_VELXY_P"), p("PSC_VELXY_I"), p("PSC_VELXY_D")
        imax = p("PSC_VELXY_IMAX") / 100.0
        self._vi_n = max(-imax, min(imax, self._vi_n + ki_v * ven * dt))
        self._vi_e = max(-imax, min(imax, self._vi_e + ki_v * vee * dt))
        dn_ = (ven - self._ven_prev) / dt
        de_ = (vee - self._vee_prev) / dt
        self._ven_prev, self._vee_prev = ven, vee
        # D term low-passed hard (PSC_VELXY_FLTD 5 Hz) by scaling it down: it only damps.
        atn = self.da_n + kp_v * ven + self._vi_n + 0.02 * kd_v * dn_
        ate = self.da_e + kp_v * vee + self._vi_e + 0.02 * kd_v * de_
        angle_max = math.radians(max(p("ANGLE_MAX"), 1000) / 100.0)
        atn, ate = _limit_2d(atn, ate, GRAVITY_MSS * math.tan(angle_max))
        vtd = self.dv_d + p("PSC_POSZ_P") * (self.dp_d - d)
        atd = self.da_d + p("PSC_VELZ_P") * (vtd - self.vd)
        self.acc_tgt_n, self.acc_tgt_e = atn, ate
        self.acc_tgt_d = max(-GRAVITY_MSS, min(0.8 * GRAVITY_MSS, atd))
        self._auto_yaw = None
        if (mode == GUIDED and self.sub != SUB_TAKEOFF and self.yaw_target is None
                and self.yaw_rate_target is None and p("WP_YAW_BEHAVIOR") != 0):
            # AC_PosControl::calculate_yaw_and_rate_yaw: face the desired velocity when
            # faster than 5 % of the horizontal speed limit, else hold.
            if math.hypot(self.dv_n, self.dv_e) > 0.05 * speed_xy:
                self._auto_yaw = math.atan2(self.dv_e, self.dv_n)
        self._yaw_control(dt)

    _auto_yaw: float | None = None

    def _yaw_control(self, dt: float) -> None:
        slew = math.radians(max(self._p("ATC_SLEW_YAW"), 500.0) / 100.0)
        if self.yaw_rate_target is not None:
            rate = max(-slew, min(slew, self.yaw_rate_target))
        elif self.yaw_target is not None or self._auto_yaw is not None:
            target = self.yaw_target if self.yaw_target is not None else self._auto_yaw
            err = wrap_pi(target - self.yaw)
            rate = max(-slew, min(slew, 2.0 * err))
            if abs(err) < 1e-4:
                rate = 0.0
        else:
            rate = 0.0
        self.yaw_rate += (rate - self.yaw_rate) * min(1.0, dt / 0.1)
        self.yaw = wrap_pi(self.yaw + self.yaw_rate * dt)

    def _physics(self, dt: float) -> None:
        """Integrate the rigid body: thrust tilt lags the target, drag on airspeed, ground."""
        flying = self.armed and not self.land_complete
        if flying:
            k_h = min(1.0, dt / HORIZ_LAG_S)
            k_v = min(1.0, dt / VERT_LAG_S)
            self.an += (self.acc_tgt_n - self.an) * k_h
            self.ae += (self.acc_tgt_e - self.ae) * k_h
            self.ad += (self.acc_tgt_d - self.ad) * k_v
            wn, we = self._wind_ne()
            # ``an/ae/ad`` is the net acceleration the attitude and throttle loops deliver
            # (gravity compensated); air drag on the airspeed is the disturbance that the
            # velocity integrator learns, as on a real copter.
            acc_n = self.an - DRAG_PER_S * (self.vn - wn)
            acc_e = self.ae - DRAG_PER_S * (self.ve - we)
            acc_d = self.ad - DRAG_PER_S * self.vd
            self.vn += acc_n * dt
            self.ve += acc_e * dt
            self.vd += acc_d * dt
            self.pn += self.vn * dt
            self.pe += self.ve * dt
            self.pd += self.vd * dt
            # Lean angles that make this horizontal acceleration (accel_to_lean_angles).
            cy, sy = math.cos(self.yaw), math.sin(self.yaw)
            fwd = self.an * cy + self.ae * sy
            rgt = -self.an * sy + self.ae * cy
            thrust_z = GRAVITY_MSS - self.ad
            self.pitch = -math.atan2(fwd, max(thrust_z, 0.5))
            self.roll = math.atan2(rgt * math.cos(self.pitch), max(thrust_z, 0.5))
        else:
            self.an = self.ae = self.ad = 0.0
            self.roll = self.pitch = 0.0
            self.yaw_rate = 0.0
        if self.pd >= 0.0:
            # Ground: no sinking, friction stops horizontal motion.
            self.pd = 0.0
            if self.vd > 0.0:
                self.vd = 0.0
            if not flying or self.acc_tgt_d >= 0.0:
                self.vn *= 0.8
                self.ve *= 0.8
                if abs(self.vn) < 1e-3:
                    self.vn = 0.0
                if abs(self.ve) < 1e-3:
                    self.ve = 0.0

    def _wind_ne(self) -> tuple[float, float]:
        """Wind velocity [m/s; NE] (SIM_WIND_DIR: the direction the wind blows *from*)."""
        w = self.cfg.wind_mps
        if w <= 0.0 and self.cfg.wind_turb_mps <= 0.0:
            return 0.0, 0.0
        a = math.radians(self.cfg.wind_from_deg)
        return -w * math.cos(a) + self._gn, -w * math.sin(a) + self._ge

    def _land_detector(self, dt: float) -> None:
        if not self.armed:
            self.land_complete = True
            return
        if self.land_complete:
            return
        # Touching the ground and not asking to climb, for LAND_DETECT_S.
        on_ground = self.pd >= -0.02 and self.vd >= -0.05
        if on_ground and self.dv_d >= -0.05:
            self._land_detect_t += dt
            if self._land_detect_t >= LAND_DETECT_S:
                self._touchdown()
        else:
            self._land_detect_t = 0.0

    def _touchdown(self) -> None:
        """The land detector has seen the ground for LAND_DETECT_S: landed (LAND/RTL disarm)."""
        self.land_complete = True
        self._landed_since = self.t_s
        self._land_detect_t = 0.0
        self.vn = self.ve = self.vd = 0.0
        if self.mode == GUIDED:
            self.sub = SUB_POS
        if self.mode in (LAND, RTL):
            self.disarm(reason="")

    def _battery(self, dt: float) -> None:
        """A 3S pack (SIM_BATT_VOLTAGE 12.6 V): idle, ground-idle and flight currents."""
        if not self.armed:
            cur = 0.3
        elif self.land_complete:
            cur = 2.0
        else:
            cur = 12.0 + 1.5 * math.sqrt(self.an * self.an + self.ae * self.ae + self.ad * self.ad)
        self.batt_current_a = cur
        self.batt_used_mah += cur * dt / 3.6
        cap = max(self._p("BATT_CAPACITY"), 1.0)
        remaining = max(0.0, 1.0 - self.batt_used_mah / cap)
        self.batt_voltage_v = 10.5 + 2.1 * remaining - 0.015 * cur

    @property
    def battery_remaining_pct(self) -> int:
        cap = max(self._p("BATT_CAPACITY"), 1.0)
        return int(round(max(0.0, 1.0 - self.batt_used_mah / cap) * 100.0))
