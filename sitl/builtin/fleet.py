"""Many simulated copters stepped together: :class:`Vehicle` logic, state in numpy arrays.

One multi-vehicle simulator process steps every vehicle it carries at the same instants. The
scalar :class:`~sitl.builtin.vehicle.Vehicle` costs ~80 µs per 10 ms step in flight in CPython
(0.8 % of a core per vehicle at 100 Hz); here the common cases are stepped for all vehicles at
once with numpy, so the cost per step is nearly independent of the number of vehicles:

* on the ground, disarmed;
* flying in GUIDED (every sub-mode: takeoff, position, position+velocity, velocity,
  acceleration; yaw targets, yaw rate, auto-yaw) and in LAND;
* the rigid body, the land detector, the battery, for everyone.

Everything else goes through the scalar code of :class:`Vehicle` itself, one vehicle at a
time: the boot timeline and pre-arm reports (only at the moments they can change anything,
:meth:`Vehicle.next_estimator_event_s`), GPS noise and gusts (per-vehicle random streams),
armed on the ground (spool-up, auto-disarm), touchdown, and flight in the other modes (RTL,
BRAKE, LOITER, ALT_HOLD, POSHOLD, AUTO, STABILIZE). Commands (arm, mode, targets) and telemetry
use the :class:`Vehicle` API unchanged: a :class:`FleetVehicle` is a :class:`Vehicle` whose
state attributes read and write its column of the fleet's arrays.

The vectorised step is a transcription of ``Vehicle._fly``/``_physics``/``_land_detector``/
``_battery`` with the same operation order; it agrees with the scalar reference to rounding
(numpy's transcendental functions may differ from ``math``'s in the last bit), which
tests/test_sim_fleet.py checks trajectory by trajectory.

Frames and units as in :mod:`sitl.builtin.vehicle`: NED metres about the EKF origin, m/s,
m/s², radians, simulated seconds.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from sitl.builtin import vehicle as vh
from sitl.builtin.params import Param, ParamStore
from sitl.builtin.vehicle import Vehicle, VehicleConfig

#: State held in the fleet's arrays, one row per name (one column per vehicle). Plain floats.
FLOAT_FIELDS = (
    "t_s", "pn", "pe", "pd", "vn", "ve", "vd", "an", "ae", "ad", "yaw", "yaw_rate", "roll",
    "pitch", "en", "ee", "ed", "_gn", "_ge", "_land_detect_t", "_landed_since",
    "batt_used_mah", "batt_current_a", "batt_voltage_v",
    "dp_n", "dp_e", "dp_d", "dv_n", "dv_e", "dv_d", "da_n", "da_e", "da_d",
    "_vi_n", "_vi_e", "_ven_prev", "_vee_prev", "acc_tgt_n", "acc_tgt_e", "acc_tgt_d",
    "tp_n", "tp_e", "tp_d", "tv_n", "tv_e", "tv_d", "ta_n", "ta_e", "ta_d",
    "guided_update_t", "_home_n", "_home_e", "_home_d",
)
#: ``float | None`` attributes, None stored as NaN.
OPTIONAL_FIELDS = ("yaw_target", "yaw_rate_target", "speed_override_mps",
                   "speed_up_override_mps", "speed_dn_override_mps")
INT_FIELDS = ("mode", "sub")
BOOL_FIELDS = ("armed", "land_complete")
FIELDS = FLOAT_FIELDS + OPTIONAL_FIELDS + INT_FIELDS + BOOL_FIELDS
ROW = {name: k for k, name in enumerate(FIELDS)}

#: Parameters the vectorised step reads (cached per vehicle, refreshed on PARAM_SET).
STEP_PARAMS = ("WPNAV_ACCEL", "WPNAV_ACCEL_Z", "PSC_JERK_XY", "PSC_JERK_Z", "WPNAV_SPEED",
               "WPNAV_SPEED_UP", "WPNAV_SPEED_DN", "GUID_TIMEOUT", "PSC_POSXY_P",
               "PSC_VELXY_P", "PSC_VELXY_I", "PSC_VELXY_D", "PSC_VELXY_IMAX", "ANGLE_MAX",
               "PSC_POSZ_P", "PSC_VELZ_P", "WP_YAW_BEHAVIOR", "ATC_SLEW_YAW",
               "LAND_SPEED_HIGH", "LAND_ALT_LOW", "LAND_SPEED", "BATT_CAPACITY")
#: Per-vehicle constants derived from them, computed as ``Vehicle._fly`` computes them.
DERIVED = ("acc_xy", "acc_z", "jerk_xy", "jerk_z", "speed_xy", "speed_up", "speed_dn",
           "guid_timeout", "kpa_xy", "kpv_xy", "half_acc_xy", "kpa_z", "kpv_z", "half_acc_z",
           "jerk_xy_dt", "jerk_z_dt", "kp_pos", "kp_v", "ki_v", "kd_v_002", "imax", "tilt_lim",
           "posz_p", "velz_p", "wp_yaw", "slew", "land_high", "land_alt_low", "land_speed",
           "batt_cap")
_D = {name: k for k, name in enumerate(DERIVED)}
_STEP_PARAM_SET = frozenset(STEP_PARAMS)
_G = vh.GRAVITY_MSS
_TWO_PI = 2.0 * math.pi


def _float_prop(k: int) -> property:
    def get(self: "FleetVehicle") -> float:
        return self._col.item(k)

    def put(self: "FleetVehicle", value: float) -> None:
        self._col[k] = value

    return property(get, put)


def _optional_prop(k: int) -> property:
    def get(self: "FleetVehicle") -> float | None:
        x = self._col.item(k)
        return None if x != x else x

    def put(self: "FleetVehicle", value: float | None) -> None:
        self._col[k] = math.nan if value is None else value

    return property(get, put)


def _int_prop(k: int) -> property:
    def get(self: "FleetVehicle") -> int:
        return int(self._col.item(k))

    def put(self: "FleetVehicle", value: int) -> None:
        self._col[k] = value

    return property(get, put)


def _bool_prop(k: int) -> property:
    def get(self: "FleetVehicle") -> bool:
        return self._col.item(k) != 0.0

    def put(self: "FleetVehicle", value: bool) -> None:
        self._col[k] = 1.0 if value else 0.0

    return property(get, put)


class FleetVehicle(Vehicle):
    """A :class:`Vehicle` whose state lives in column ``index`` of a :class:`FleetPhysics`.

    Everything :class:`Vehicle` offers works unchanged (commands, properties, even
    :meth:`step`); :meth:`FleetPhysics.step` advances all of them at once.
    """

    def __init__(self, fleet: "FleetPhysics", index: int, config: VehicleConfig,
                 params: ParamStore) -> None:
        self._fleet = fleet
        self.index = index
        self._col = fleet.S[:, index]
        super().__init__(config, params)
        params.listener = self._on_param

    def _on_param(self, p: Param) -> None:
        if p.name in _STEP_PARAM_SET:
            self._fleet.refresh_params(self.index)

    @property
    def home_ned(self) -> tuple[float, float, float]:
        """Home relative to the EKF origin [m; NED]."""
        c = self._col
        return c.item(ROW["_home_n"]), c.item(ROW["_home_e"]), c.item(ROW["_home_d"])

    @home_ned.setter
    def home_ned(self, value: tuple[float, float, float]) -> None:
        c = self._col
        c[ROW["_home_n"]], c[ROW["_home_e"]], c[ROW["_home_d"]] = value


for _name in FLOAT_FIELDS:
    if not _name.startswith("_home_"):
        setattr(FleetVehicle, _name, _float_prop(ROW[_name]))
for _name in OPTIONAL_FIELDS:
    setattr(FleetVehicle, _name, _optional_prop(ROW[_name]))
for _name in INT_FIELDS:
    setattr(FleetVehicle, _name, _int_prop(ROW[_name]))
for _name in BOOL_FIELDS:
    setattr(FleetVehicle, _name, _bool_prop(ROW[_name]))


def _count(mask: np.ndarray) -> int:
    """How many lanes a mask selects (much cheaper than ``mask.any()`` on small arrays)."""
    return int(np.count_nonzero(mask))


def _store(dst: np.ndarray, src: np.ndarray | float, mask: np.ndarray, full: bool) -> None:
    """``dst[..., mask] = src[..., mask]`` in place (``full``: every lane)."""
    if full:
        dst[...] = src
    else:
        np.copyto(dst, src, where=mask)


def _sqrt_controller(error: np.ndarray, c: np.ndarray, dt: float) -> np.ndarray:
    """``vehicle.sqrt_controller`` for arrays; ``c`` = rows (p, lim/p², lim/(2p²), 2·lim) per
    lane, p > 0 and lim > 0 (what GUIDED/LAND pass: every gain and limit there is a positive
    parameter clamped from below). Beyond the linear region ±sqrt(2·lim·(|e| − lim/(2p²)))."""
    p, ld, half_ld, two_lim = c
    ae = np.abs(error)
    root = np.sqrt(np.maximum(two_lim * (ae - half_ld), 0.0))
    rate = np.where(ae > ld, np.copysign(root, error), error * p)
    if dt > 0.0:   # do not overshoot the error in one step
        lim_e = ae / dt
        rate = np.maximum(-lim_e, np.minimum(lim_e, rate))
    return rate


def _norm(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """|(x, y)| (``math.hypot`` to rounding; numpy's hypot is several times slower)."""
    return np.sqrt(x * x + y * y)


def _limit_2d(x: np.ndarray, y: np.ndarray, lim: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``vehicle._limit_2d`` for lim > 0: scale (x, y) down to length ``lim`` (min(lim/|v|, 1)
    is lim/|v| exactly where |v| > lim, 1 elsewhere, also for |v| = 0)."""
    k = np.minimum(lim / _norm(x, y), 1.0)
    return x * k, y * k


def _wrap_pi(a: np.ndarray) -> np.ndarray:
    return np.remainder(a + math.pi, _TWO_PI) - math.pi


class _Views:
    """Named views of the fleet's arrays (attribute access, no copies)."""

    def __init__(self, **views: np.ndarray) -> None:
        self.__dict__.update(views)


class FleetPhysics:
    """The state of ``n`` vehicles and the step that advances the active ones together.

    A vehicle is *active* once its clock runs (:meth:`activate`, at its first SERIAL0 client);
    until then, and after :meth:`deactivate` (its simulator died), it is not stepped.
    All vehicles share ``dt_s``.
    """

    def __init__(self, configs: Sequence[VehicleConfig], params: Sequence[ParamStore]) -> None:
        if not configs or len(configs) != len(params):
            raise ValueError("need one VehicleConfig and one ParamStore per vehicle")
        dts = {c.dt_s for c in configs}
        if len(dts) != 1:
            raise ValueError(f"every vehicle of a fleet must share dt_s, got {sorted(dts)}")
        self.dt_s = dts.pop()
        n = len(configs)
        self.n = n
        self.S = np.zeros((len(FIELDS), n))
        self.D = np.zeros((len(DERIVED), n))
        self.active = np.zeros(n, dtype=bool)
        self.next_event_s = np.zeros(n)
        #: (index, exception) of vehicles whose scalar code raised; they are no longer stepped.
        self.failed: list[tuple[int, BaseException]] = []
        # Mean wind [m/s; N, E] (the gusts are the state _gn/_ge): -w·cos/sin(from).
        self.wind_base_n = np.array([-c.wind_mps * math.cos(math.radians(c.wind_from_deg)) for c in configs])
        self.wind_base_e = np.array([-c.wind_mps * math.sin(math.radians(c.wind_from_deg)) for c in configs])
        self._turbulent = [i for i, c in enumerate(configs) if c.wind_turb_mps > 0.0]
        self._ctl_pos = np.ones((4, 2 * n))
        self._ctl_vel = np.ones((4, 2 * n))
        S, D = self.S, self.D
        #: One view per state row (``rows.pn``) and per 2- or 3-row block (``blocks.pos``).
        self.rows = _Views(**{name: S[k] for name, k in ROW.items()})
        self.derived = _Views(**{name: D[k] for name, k in _D.items()})

        def block(first: str, k: int) -> np.ndarray:
            return S[ROW[first]:ROW[first] + k]

        self.blocks = _Views(
            pos=block("pn", 3), vel=block("vn", 3), acc=block("an", 3), est_err=block("en", 3),
            dp=block("dp_n", 3), dv=block("dv_n", 3), da=block("da_n", 3), vi=block("_vi_n", 2),
            ven_prev=block("_ven_prev", 2), acc_tgt=block("acc_tgt_n", 3), tp=block("tp_n", 3),
            tv=block("tv_n", 3), ta=block("ta_n", 3), speed_ov=block("speed_override_mps", 3),
            speed_def=D[_D["speed_xy"]:_D["speed_xy"] + 3])
        self._zeros3 = np.zeros((3, n))
        self._wind = np.zeros((3, n))
        self._lag_k = np.array([[min(1.0, self.dt_s / vh.HORIZ_LAG_S)], [min(1.0, self.dt_s / vh.HORIZ_LAG_S)],
                                [min(1.0, self.dt_s / vh.VERT_LAG_S)]])
        self.vehicles = [FleetVehicle(self, i, c, p) for i, (c, p) in enumerate(zip(configs, params))]
        for i, v in enumerate(self.vehicles):
            self.refresh_params(i)
            self.next_event_s[i] = v.next_estimator_event_s()

    # ------------------------------------------------------------------ bookkeeping
    def refresh_params(self, i: int) -> None:
        """Recompute vehicle ``i``'s cached parameter values (after a PARAM_SET)."""
        p = self.vehicles[i].params.get
        acc_xy = max(p("WPNAV_ACCEL") / 100.0, 0.1)
        acc_z = max(p("WPNAV_ACCEL_Z") / 100.0, 0.1)
        jerk_xy = max(p("PSC_JERK_XY"), 0.1)
        jerk_z = max(p("PSC_JERK_Z"), 0.1)
        dt = self.dt_s
        values = {
            "acc_xy": acc_xy, "acc_z": acc_z, "jerk_xy": jerk_xy, "jerk_z": jerk_z,
            "speed_xy": max(p("WPNAV_SPEED") / 100.0, 0.1),
            "speed_up": max(p("WPNAV_SPEED_UP") / 100.0, 0.1),
            "speed_dn": max(p("WPNAV_SPEED_DN") / 100.0, 0.1),
            "guid_timeout": p("GUID_TIMEOUT"),
            "kpa_xy": jerk_xy / acc_xy, "kpv_xy": 0.5 * jerk_xy / acc_xy, "half_acc_xy": 0.5 * acc_xy,
            "kpa_z": jerk_z / acc_z, "kpv_z": 0.5 * jerk_z / acc_z, "half_acc_z": 0.5 * acc_z,
            "jerk_xy_dt": jerk_xy * dt, "jerk_z_dt": jerk_z * dt,
            "kp_pos": p("PSC_POSXY_P"), "kp_v": p("PSC_VELXY_P"), "ki_v": p("PSC_VELXY_I"),
            "kd_v_002": 0.02 * p("PSC_VELXY_D"), "imax": p("PSC_VELXY_IMAX") / 100.0,
            "tilt_lim": _G * math.tan(math.radians(max(p("ANGLE_MAX"), 1000) / 100.0)),
            "posz_p": p("PSC_POSZ_P"), "velz_p": p("PSC_VELZ_P"), "wp_yaw": p("WP_YAW_BEHAVIOR"),
            "slew": math.radians(max(p("ATC_SLEW_YAW"), 500.0) / 100.0),
            "land_high": p("LAND_SPEED_HIGH") or p("WPNAV_SPEED_DN"),
            "land_alt_low": p("LAND_ALT_LOW") / 100.0, "land_speed": p("LAND_SPEED"),
            "batt_cap": max(p("BATT_CAPACITY"), 1.0),
        }
        for name, x in values.items():
            self.D[_D[name], i] = x
        # the sqrt controllers of the position and velocity stages, horizontal then vertical:
        # (p, lim/p², lim/(2p²), 2·lim) as sqrt_controller computes them
        for c, (p_xy, lim_xy, p_z, lim_z) in (
                (self._ctl_pos, (values["kpv_xy"], values["half_acc_xy"], values["kpv_z"], values["half_acc_z"])),
                (self._ctl_vel, (values["kpa_xy"], jerk_xy, values["kpa_z"], jerk_z))):
            for col, (pp, lim) in ((i, (p_xy, lim_xy)), (i + self.n, (p_z, lim_z))):
                ld = lim / (pp * pp)
                c[:, col] = (pp, ld, ld / 2.0, 2.0 * lim)

    def activate(self, i: int) -> None:
        """Start stepping vehicle ``i`` (its clock starts now: t_s stays where it is, 0)."""
        self.active[i] = True
        self.next_event_s[i] = self.vehicles[i].next_estimator_event_s()

    def deactivate(self, i: int) -> None:
        """Stop stepping vehicle ``i`` for good (its simulator died)."""
        self.active[i] = False

    def _fail(self, i: int, exc: BaseException) -> None:
        self.active[i] = False
        self.failed.append((i, exc))

    def touch(self, i: int) -> None:
        """Vehicle ``i`` changed outside the step (a command): re-plan its next estimator event."""
        self.next_event_s[i] = self.vehicles[i].next_estimator_event_s()

    # ------------------------------------------------------------------ the step
    def step(self) -> None:
        """Advance every active vehicle by ``dt_s`` (``Vehicle.step`` for all of them)."""
        act = self.active
        if not _count(act):
            return
        with np.errstate(all="ignore"):
            self._step(act)

    def _step(self, act: np.ndarray) -> None:
        v, dt, vehicles = self.rows, self.dt_s, self.vehicles
        t = v.t_s
        np.add(t, dt, out=t, where=act)
        # Estimator: the boot timeline, pre-arm reports and GPS noise, when they may fire.
        due = act & (t >= self.next_event_s)
        if _count(due):
            for i in np.flatnonzero(due).tolist():
                veh = vehicles[i]
                try:
                    veh._estimator_events(veh.t_s)
                    self.next_event_s[i] = veh.next_estimator_event_s()
                except Exception as exc:   # one vehicle's bug must not stop the others
                    self._fail(i, exc)
        for i in self._turbulent:
            if act[i]:
                vehicles[i]._turbulence()
        armed = v.armed != 0.0
        landed = v.land_complete != 0.0
        flying = act & armed & ~landed
        mode = v.mode
        vec_fly = flying & ((mode == vh.GUIDED) | (mode == vh.LAND))
        scalar_fly = flying & ~vec_fly
        if _count(scalar_fly):
            for i in np.flatnonzero(scalar_fly).tolist():
                try:
                    vehicles[i]._fly(dt)
                except Exception as exc:
                    self._fail(i, exc)
        ground_armed = act & armed & landed
        if _count(ground_armed):
            for i in np.flatnonzero(ground_armed).tolist():
                try:
                    vehicles[i]._on_ground(dt)
                except Exception as exc:
                    self._fail(i, exc)
        ground = act & ~armed
        n_ground = _count(ground)
        if n_ground:
            self._ground_disarmed(ground, n_ground == self.n)
        n_fly = _count(vec_fly)
        if n_fly:
            self._fly(vec_fly, n_fly == self.n)
        self._physics(act)
        self._land_detector(act)
        self._battery(act)

    def _ground_disarmed(self, m: np.ndarray, full: bool) -> None:
        """``Vehicle._on_ground`` of a disarmed vehicle: no thrust, desired = estimate."""
        b = self.blocks
        for blk in (b.acc_tgt, b.vi, b.da):
            _store(blk, 0.0, m, full)
        _store(b.dp, b.pos + b.est_err, m, full)
        _store(b.dv, b.vel, m, full)

    def _fly(self, m: np.ndarray, full: bool) -> None:
        """``Vehicle._fly`` for vehicles flying in GUIDED or LAND (lanes ``m``; ``full``: all)."""
        v, b, d_, dt, n_all = self.rows, self.blocks, self.derived, self.dt_s, self.n
        pos = b.pos + b.est_err                    # the estimate [m; NED], (3, n)
        n, e, d = pos
        ov = b.speed_ov
        if _count(ov == ov):                       # some DO_CHANGE_SPEED override is set
            spd = np.where((ov != ov) | (ov == 0.0), b.speed_def, ov)   # `override or default`
        else:
            spd = b.speed_def
        speed_xy, speed_up, speed_dn = spd[0], spd[1], spd[2]
        mode = v.mode
        guided = m & (mode == vh.GUIDED)
        land = m & (mode == vh.LAND)
        n_guided = _count(guided)
        sub = v.sub.copy()                         # the sub-mode at the start of the step
        tp, tv, ta = b.tp.copy(), b.tv.copy(), b.ta.copy()
        vc = ac = None                             # commanded velocity / acceleration (3, n)
        hz_pos = vz_pos = None                     # None: position control on every lane

        # ---- GUIDED: the command of each sub-mode.
        if n_guided:
            g_take = guided & (sub == vh.SUB_TAKEOFF)
            if _count(g_take):
                done = g_take & ((np.abs(d - tp[2]) < 0.1) | (d < tp[2]))
                np.copyto(v.sub, float(vh.SUB_POS), where=done)   # takeoff complete
            g_pva = guided & (sub == vh.SUB_POSVELACCEL)
            g_acc = guided & (sub == vh.SUB_ACCEL)
            g_va = guided & ((sub == vh.SUB_VELACCEL) | g_acc)
            g_move = g_pva | g_va
            n_move = _count(g_move)
            if n_move:
                timed_out = g_move & ((v.t_s - v.guided_update_t) > d_.guid_timeout)
                if _count(timed_out):
                    # GUID_TIMEOUT: velocity and acceleration zeroed; position kept.
                    tv[:, timed_out] = 0.0
                    ta[:, timed_out] = 0.0
                    np.copyto(v.yaw_rate_target, np.nan, where=timed_out)
                n_pva = _count(g_pva)
                if n_pva:
                    # The guided target moves with its velocity (update_pos_vel_accel).
                    new_tp = tp + (tv * dt + 0.5 * ta * dt * dt)
                    new_tv = tv + ta * dt
                    tp = new_tp if n_pva == n_all else np.where(g_pva, new_tp, tp)
                    tv = new_tv if n_pva == n_all else np.where(g_pva, new_tv, tv)
                if _count(g_acc):
                    tv = np.where(g_acc, np.where(timed_out, 0.0, tv + ta * dt), tv)
                if n_move == n_all:
                    vc, ac = tv, ta
                else:
                    vc, ac = np.where(g_move, tv, 0.0), np.where(g_move, ta, 0.0)
                if _count(g_va):
                    hz_pos = ~g_va
                    vz_pos = ~g_va
                    tp = np.where(g_va, b.dp, tp)
                _store(b.tp, tp, g_move, n_move == n_all)
                _store(b.tv, tv, g_move, n_move == n_all)
                _store(b.ta, ta, g_move, n_move == n_all)
            pd_c = np.minimum(tp[2], 0.0) if n_guided == n_all else np.where(guided, np.minimum(tp[2], 0.0), tp[2])
        else:
            pd_c = tp[2]
        if vc is None:
            vc, ac = self._zeros3, self._zeros3

        # ---- LAND: descend at LAND_SPEED_HIGH (or WPNAV_SPEED_DN), LAND_SPEED below LAND_ALT_LOW.
        if _count(land):
            vz_pos = ~land if vz_pos is None else vz_pos & ~land
            land_vd = np.where(v._home_d - d > d_.land_alt_low, d_.land_high, d_.land_speed) / 100.0
            vc = vc.copy()
            vc[2] = np.where(land, land_vd, vc[2])
            speed_dn = np.where(land, np.maximum(speed_dn, land_vd), speed_dn)

        # ---- shape the command into the desired trajectory (AC_PosControl input_*); the
        #      horizontal (norm) and vertical sqrt controllers of each stage in one call.
        dp, dv, da = b.dp, b.dv, b.da
        ex, ey, ez = tp[0] - dp[0], tp[1] - dp[1], pd_c - dp[2]
        nxy = _norm(ex, ey)
        r = _sqrt_controller(np.concatenate((nxy, ez)), self._ctl_pos, dt)
        k = r[:n_all] / nxy
        np.copyto(k, 0.0, where=nxy <= 1e-9)
        cvn, cve = _limit_2d(ex * k, ey * k, speed_xy)
        if hz_pos is None:
            vtn, vte = vc[0] + cvn, vc[1] + cve
        else:
            vln, vle = _limit_2d(vc[0], vc[1], np.maximum(speed_xy, _norm(vc[0], vc[1])))
            vtn = np.where(hz_pos, vc[0] + cvn, vln)
            vte = np.where(hz_pos, vc[1] + cve, vle)
        cvd = np.maximum(-speed_up, np.minimum(speed_dn, r[n_all:]))
        if vz_pos is None:
            vtd = vc[2] + cvd
        else:
            vtd = np.where(vz_pos, vc[2] + cvd, np.maximum(-speed_up, np.minimum(speed_dn, vc[2])))
        evn, eve = vtn - dv[0], vte - dv[1]
        nv = _norm(evn, eve)
        r = _sqrt_controller(np.concatenate((nv, vtd - dv[2])), self._ctl_vel, dt)
        k = r[:n_all] / nv
        np.copyto(k, 0.0, where=nv <= 1e-9)
        can, cae = _limit_2d(evn * k, eve * k, d_.acc_xy)
        dan, dae = _limit_2d(can + ac[0] - da[0], cae + ac[1] - da[1], d_.jerk_xy_dt)
        acc_z, jz = d_.acc_z, d_.jerk_z_dt
        cad = np.maximum(-acc_z, np.minimum(acc_z, r[n_all:]))
        dad = np.maximum(-jz, np.minimum(jz, cad + ac[2] - da[2]))
        new_da = np.empty_like(da)
        np.add(da[0], dan, out=new_da[0])
        np.add(da[1], dae, out=new_da[1])
        np.add(da[2], dad, out=new_da[2])
        new_dp = dp + (dv * dt + 0.5 * new_da * dt * dt)
        new_dv = dv + new_da * dt
        # Velocity-controlled axes carry no position error (AC_PosControl resets it).
        if hz_pos is not None:
            new_dp[:2] = np.where(hz_pos, new_dp[:2], pos[:2])
        if vz_pos is not None:
            new_dp[2] = np.where(vz_pos, new_dp[2], d)

        # ---- track the desired trajectory (update_xy_controller / update_z_controller).
        ven = new_dv[:2] + d_.kp_pos * (new_dp[:2] - pos[:2]) - b.vel[:2]
        imax = d_.imax
        vi = np.maximum(-imax, np.minimum(imax, b.vi + d_.ki_v * ven * dt))
        dn_ = (ven - b.ven_prev) / dt
        # D term low-passed hard (PSC_VELXY_FLTD 5 Hz) by scaling it down: it only damps.
        at = new_da[:2] + d_.kp_v * ven + vi + d_.kd_v_002 * dn_
        atn, ate = _limit_2d(at[0], at[1], d_.tilt_lim)
        atd = new_da[2] + d_.velz_p * (new_dv[2] + d_.posz_p * (new_dp[2] - d) - b.vel[2])
        _store(b.da, new_da, m, full)
        _store(b.dp, new_dp, m, full)
        _store(b.dv, new_dv, m, full)
        _store(b.vi, vi, m, full)
        _store(b.ven_prev, ven, m, full)
        _store(v.acc_tgt_n, atn, m, full)
        _store(v.acc_tgt_e, ate, m, full)
        _store(v.acc_tgt_d, np.maximum(-_G, np.minimum(0.8 * _G, atd)), m, full)

        # ---- yaw: face the desired velocity (WP_YAW_BEHAVIOR), or the yaw / yaw-rate target.
        yaw_target, yaw_rate_target = v.yaw_target, v.yaw_rate_target
        if n_guided:
            auto = (guided & (v.sub != vh.SUB_TAKEOFF) & (yaw_target != yaw_target)
                    & (yaw_rate_target != yaw_rate_target) & (d_.wp_yaw != 0.0)
                    & (_norm(new_dv[0], new_dv[1]) > 0.05 * speed_xy))
            target = np.where(yaw_target == yaw_target, yaw_target,
                              np.where(auto, np.arctan2(new_dv[1], new_dv[0]), np.nan))
        else:
            target = yaw_target
        self._yaw_control(m, full, target)

    def _yaw_control(self, m: np.ndarray, full: bool, target: np.ndarray) -> None:
        """``Vehicle._yaw_control`` for lanes ``m``; ``target`` NaN where there is none."""
        v, dt = self.rows, self.dt_s
        slew = self.derived.slew
        yaw, yaw_rate, yrt = v.yaw, v.yaw_rate, v.yaw_rate_target
        err = _wrap_pi(target - yaw)
        rate = np.maximum(-slew, np.minimum(slew, 2.0 * err))
        np.copyto(rate, 0.0, where=(np.abs(err) < 1e-4) | (target != target))
        if _count(yrt == yrt):
            rate = np.where(yrt == yrt, np.maximum(-slew, np.minimum(slew, yrt)), rate)
        new_rate = yaw_rate + (rate - yaw_rate) * min(1.0, dt / 0.1)
        new_yaw = _wrap_pi(yaw + new_rate * dt)
        _store(yaw_rate, new_rate, m, full)
        _store(yaw, new_yaw, m, full)

    def _physics(self, act: np.ndarray) -> None:
        """``Vehicle._physics``: thrust tilt lags the target, drag on airspeed, ground."""
        v, b, dt = self.rows, self.blocks, self.dt_s
        flying = act & (v.armed != 0.0) & (v.land_complete == 0.0)
        n_fly = _count(flying)
        if n_fly:
            full = n_fly == self.n
            acc = b.acc + (b.acc_tgt - b.acc) * self._lag_k
            wind = self._wind
            np.add(self.wind_base_n, v._gn, out=wind[0])
            np.add(self.wind_base_e, v._ge, out=wind[1])
            vel = b.vel + (acc - vh.DRAG_PER_S * (b.vel - wind)) * dt
            pos = b.pos + vel * dt
            yaw = v.yaw
            cy, sy = np.cos(yaw), np.sin(yaw)
            fwd = acc[0] * cy + acc[1] * sy
            rgt = -acc[0] * sy + acc[1] * cy
            thrust_z = np.maximum(_G - acc[2], 0.5)
            pitch = -np.arctan2(fwd, thrust_z)
            roll = np.arctan2(rgt * np.cos(pitch), thrust_z)
            _store(b.acc, acc, flying, full)
            _store(b.vel, vel, flying, full)
            _store(b.pos, pos, flying, full)
            _store(v.pitch, pitch, flying, full)
            _store(v.roll, roll, flying, full)
        rest = act & ~flying
        if _count(rest):
            _store(b.acc, 0.0, rest, False)
            for row in (v.roll, v.pitch, v.yaw_rate):
                _store(row, 0.0, rest, False)
        ground = act & (v.pd >= 0.0)
        if _count(ground):
            # Ground: no sinking, friction stops horizontal motion.
            np.copyto(v.pd, 0.0, where=ground)
            np.copyto(v.vd, 0.0, where=ground & (v.vd > 0.0))
            fr = ground & (~flying | (v.acc_tgt_d >= 0.0))
            if _count(fr):
                x = b.vel[:2] * 0.8
                np.copyto(b.vel[:2], np.where(np.abs(x) < 1e-3, 0.0, x), where=fr)

    def _land_detector(self, act: np.ndarray) -> None:
        v = self.rows
        armed = v.armed != 0.0
        np.copyto(v.land_complete, 1.0, where=act & ~armed)
        cand = act & armed & (v.land_complete == 0.0)
        if not _count(cand):
            return
        # Touching the ground and not asking to climb, for LAND_DETECT_S.
        on_ground = (v.pd >= -0.02) & (v.vd >= -0.05) & (v.dv_d >= -0.05)
        ldt = v._land_detect_t
        if not _count(on_ground & cand):    # all up in the air: the detectors reset
            np.copyto(ldt, 0.0, where=cand)
            return
        down = cand & on_ground
        np.add(ldt, self.dt_s, out=ldt, where=down)
        np.copyto(ldt, 0.0, where=cand & ~on_ground)
        touched = down & (ldt >= vh.LAND_DETECT_S)
        if _count(touched):
            for i in np.flatnonzero(touched).tolist():
                try:
                    self.vehicles[i]._touchdown()
                except Exception as exc:
                    self._fail(i, exc)

    def _battery(self, act: np.ndarray) -> None:
        """``Vehicle._battery``: a 3S pack, idle, ground-idle and flight currents."""
        v, dt = self.rows, self.dt_s
        an, ae, ad = v.an, v.ae, v.ad
        cur = 12.0 + 1.5 * np.sqrt(an * an + ae * ae + ad * ad)
        np.copyto(cur, 2.0, where=v.land_complete != 0.0)
        np.copyto(cur, 0.3, where=v.armed == 0.0)
        used = v.batt_used_mah + cur * dt / 3.6
        volt = 10.5 + 2.1 * np.maximum(0.0, 1.0 - used / self.derived.batt_cap) - 0.015 * cur
        full = _count(act) == self.n
        _store(v.batt_current_a, cur, act, full)
        _store(v.batt_used_mah, used, act, full)
        _store(v.batt_voltage_v, volt, act, full)
