"""A closed-loop model of ArduCopter's GUIDED position control, and its identification. Pure.

The DMPC predicts a double integrator that flies its own plan exactly. ArduCopter does not: its
position controller (AC_PosControl) *shapes* each position+velocity target into a desired
trajectory with its own acceleration and jerk limits, tracks that with position and velocity
loops, and the airframe's attitude lags the acceleration it is asked for. This module models
that chain per axis group (horizontal x–y, vertical z), with ArduCopter's own structure:

* **guided target**: the last setpoint, run on with its own velocity (and acceleration, when
  the setpoints carry it) between setpoints, as ``ModeGuided`` does;
* **shaping** (``shape_pos_vel_accel``): desired acceleration
  ``a_d = sqrt_ctl(k_sv · (v_t + sqrt_ctl(k_sp · (p_t − p_d)) − v_d)) + a_t``, its norm at most
  ``accel_max_mps2`` and its change at most ``k_sv · accel_max_mps2`` [m/s³] (ArduCopter's
  kpa = PSC_JERK/WPNAV_ACCEL, kpv = kpa/2), integrated into the desired ``p_d, v_d``;
* **tracking**: ``a_cmd = a_d + k_v · (v_d + k_p · (p_d − p) − v)`` (PSC_POS*_P, PSC_VEL*_P);
* **airframe**: the acceleration follows ``a_cmd`` with a first-order lag ``lag_s``;
* **delay**: the vehicle responds ``delay_s`` later than the setpoints are sent (their way
  through MAVSDK and the link to the autopilot's loop). A fit cannot tell that from a
  telemetry delay; flown against the vehicles' own trajectories (embedded and real SITL), the
  telemetry the agents extrapolate to their tick is current, so a live fleet sends its
  setpoints ``delay_s`` ahead instead.

:func:`fit_model` identifies the seven numbers of each group from recorded responses to the
test references of :func:`maneuvers` (steps, ramps, minimum-jerk moves like the planner's, a
sweep), starting from ArduCopter's parameters (:func:`prior_model`) and held towards them where
the responses do not tell (``prior_weight_m``: the tracking loops' gains, which a vehicle that
follows its shaped trajectory closely hardly shows, but which a planner that leans on the model
does). :func:`simulate` predicts a
response. Frames: positions and velocities are fleet ENU [m, m/s], relative to the point each
maneuver starts from; times are seconds since the maneuver started.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from core.errors import ConfigError, InputError

#: the seven numbers of one axis group, in the order the fit uses them
GROUP_FIELDS = ("shape_vel_gain_per_s", "shape_pos_gain_per_s", "pos_gain_per_s", "vel_gain_per_s",
                "lag_s", "accel_max_mps2", "delay_s")
#: bounds of the fit, per field (low, high)
_BOUNDS = {"shape_vel_gain_per_s": (0.2, 20.0), "shape_pos_gain_per_s": (0.1, 10.0), "pos_gain_per_s": (0.05, 10.0),
           "vel_gain_per_s": (0.1, 20.0), "lag_s": (0.005, 1.0), "accel_max_mps2": (0.2, 20.0), "delay_s": (0.0, 0.5)}
#: how strongly a fit is held to its prior [m]: a number e times (or 1/e of) its prior value
#: costs as much as this much more position error at every recorded sample (the delay is free)
PRIOR_WEIGHT_M = 0.003
#: a fitted model should predict its held-out maneuvers to this RMS [m] (issue 10's bound on the
#: live prediction error) and at least this many times better than the planner's assumption
HELD_OUT_RMS_M = 0.15
HELD_OUT_GAIN = 2.0


@dataclass(frozen=True)
class AxisGroupModel:
    """One axis group's closed loop (module docstring); gains [1/s], times [s], accel [m/s²]."""

    shape_vel_gain_per_s: float  #: kpa: the shaper's acceleration per m/s of velocity error
    shape_pos_gain_per_s: float  #: kpv: the shaper's velocity per m of position error
    pos_gain_per_s: float  #: PSC_POS*_P
    vel_gain_per_s: float  #: PSC_VEL*_P
    lag_s: float  #: attitude/thrust lag of the delivered acceleration
    accel_max_mps2: float  #: the shaper's acceleration bound (WPNAV_ACCEL, WPNAV_ACCEL_Z)
    delay_s: float = 0.0  #: how much later the vehicle responds than its setpoints are sent [s]

    def __post_init__(self) -> None:
        for name in GROUP_FIELDS:
            v = getattr(self, name)
            lo, _hi = _BOUNDS[name]
            if not (math.isfinite(v) and v >= (0.0 if name == "delay_s" else lo * 0.5)):
                raise ConfigError(f"autopilot model: {name} must be a finite number >= {lo * 0.5:g}, got {v}")

    def vector(self) -> np.ndarray:
        return np.array([getattr(self, f) for f in GROUP_FIELDS])

    @classmethod
    def from_vector(cls, x: Sequence[float]) -> "AxisGroupModel":
        return cls(**{f: float(v) for f, v in zip(GROUP_FIELDS, x)})

    @property
    def jerk_max_mps3(self) -> float:
        """The shaper's jerk bound [m/s³] (ArduCopter: kpa = PSC_JERK / WPNAV_ACCEL)."""
        return self.shape_vel_gain_per_s * self.accel_max_mps2


@dataclass(frozen=True)
class AutopilotModel:
    """ArduCopter's closed loop under GUIDED position+velocity setpoints (module docstring)."""

    horizontal: AxisGroupModel
    vertical: AxisGroupModel
    #: where the numbers come from ("prior: ..." or "fit: <backend>, <n> maneuvers")
    source: str = "prior"

    def to_dict(self) -> dict[str, Any]:
        return {"horizontal": dataclasses.asdict(self.horizontal), "vertical": dataclasses.asdict(self.vertical),
                "source": self.source}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "AutopilotModel":
        groups = []
        for name in ("horizontal", "vertical"):
            g = d.get(name) if isinstance(d, Mapping) else None
            if not isinstance(g, Mapping):
                raise InputError(f"autopilot model: '{name}' must be an object with the fields {', '.join(GROUP_FIELDS)}")
            vals = {}
            for f in GROUP_FIELDS:
                try:
                    vals[f] = float(g[f])
                except KeyError:
                    raise InputError(f"autopilot model: '{name}' has no field '{f}'") from None
                except (TypeError, ValueError):
                    raise InputError(f"autopilot model: '{name}.{f}' must be a number, got {g[f]!r}") from None
            groups.append(AxisGroupModel(**vals))
        return cls(groups[0], groups[1], str(d.get("source", "")))


def prior_model(params: Mapping[str, float] | None = None) -> AutopilotModel:
    """The model ArduCopter's parameters imply (its defaults for names not in ``params``; cm
    units as ArduCopter stores them), with a guessed lag and delay: the fit's starting point."""
    p = {"PSC_JERK_XY": 5.0, "PSC_JERK_Z": 5.0, "WPNAV_ACCEL": 250.0, "WPNAV_ACCEL_Z": 100.0,
         "PSC_POSXY_P": 1.0, "PSC_VELXY_P": 2.0, "PSC_POSZ_P": 1.0, "PSC_VELZ_P": 5.0}
    p.update({k: float(v) for k, v in (params or {}).items() if k in p})
    a_xy, a_z = max(p["WPNAV_ACCEL"], 10.0) / 100.0, max(p["WPNAV_ACCEL_Z"], 10.0) / 100.0
    kpa_xy, kpa_z = p["PSC_JERK_XY"] / a_xy, p["PSC_JERK_Z"] / a_z
    return AutopilotModel(
        AxisGroupModel(kpa_xy, 0.5 * kpa_xy, p["PSC_POSXY_P"], p["PSC_VELXY_P"], 0.1, a_xy, 0.05),
        AxisGroupModel(kpa_z, 0.5 * kpa_z, p["PSC_POSZ_P"], p["PSC_VELZ_P"], 0.05, a_z, 0.05),
        "prior: ArduCopter parameters")


# -- test references -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Reference:
    """Setpoints of one maneuver: at ``t_s`` (M,) [s since its start], position (M, 3) [m, ENU,
    from the start point], velocity (M, 3) [m/s] and acceleration (M, 3) [m/s²]."""

    name: str
    t_s: np.ndarray
    pos_enu_m: np.ndarray
    vel_enu_mps: np.ndarray
    accel_enu_mps2: np.ndarray

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1]) if self.t_s.size else 0.0

    def index_at(self, t_s: np.ndarray) -> np.ndarray:
        """The index of the setpoint in force at each ``t_s`` [s since the start]: the last one
        sent (the first before it)."""
        return np.clip(np.searchsorted(self.t_s, t_s, side="right") - 1, 0, self.t_s.size - 1)


def _from_function(name: str, duration_s: float, setpoint_hz: float, fn) -> Reference:  # noqa: ANN001
    t = np.arange(0.0, duration_s + 1e-9, 1.0 / setpoint_hz)
    p, v, a = (np.array(x, float) for x in zip(*(fn(float(ti)) for ti in t)))
    return Reference(name, t, p.reshape(-1, 3), v.reshape(-1, 3), a.reshape(-1, 3))


def _step(offset: Sequence[float], at_s: float = 0.5):  # noqa: ANN202
    off = np.asarray(offset, float)
    return lambda t: (off if t >= at_s else np.zeros(3), np.zeros(3), np.zeros(3))


def _ramp(vel: Sequence[float], start_s: float, for_s: float):  # noqa: ANN202
    v = np.asarray(vel, float)

    def fn(t: float):  # noqa: ANN202
        tau = min(max(t - start_s, 0.0), for_s)
        moving = start_s <= t < start_s + for_s
        return v * tau, (v if moving else np.zeros(3)), np.zeros(3)
    return fn


def _min_jerk(offset: Sequence[float], start_s: float, for_s: float):  # noqa: ANN202
    """The quintic rest-to-rest move (peak speed 1.875·d/T, peak acceleration 5.77·d/T²)."""
    d = np.asarray(offset, float)

    def fn(t: float):  # noqa: ANN202
        s = min(max((t - start_s) / for_s, 0.0), 1.0)
        pos = d * (10 * s**3 - 15 * s**4 + 6 * s**5)
        vel = d * (30 * s**2 - 60 * s**3 + 30 * s**4) / for_s
        acc = d * (60 * s - 180 * s**2 + 120 * s**3) / for_s**2
        return pos, vel, acc
    return fn


def _sweep(amp: Sequence[float], start_s: float, for_s: float, f0_hz: float, f1_hz: float):  # noqa: ANN202
    """A linear chirp from f0 to f1 [Hz], faded in and out over its first and last second."""
    amp_v = np.asarray(amp, float)
    k = (f1_hz - f0_hz) / for_s

    def fn(t: float):  # noqa: ANN202
        tau = t - start_s
        if tau <= 0 or tau >= for_s:
            return np.zeros(3), np.zeros(3), np.zeros(3)
        ph = 2 * math.pi * (f0_hz * tau + 0.5 * k * tau * tau)
        w = 2 * math.pi * (f0_hz + k * tau)
        dw = 2 * math.pi * k
        # envelope e(τ) = sin²(π·min(τ, T−τ, 1)/2) keeps the chirp's ends at rest
        edge = min(tau, for_s - tau, 1.0)
        sgn = 1.0 if tau < for_s - tau else -1.0
        e = math.sin(0.5 * math.pi * edge) ** 2
        de = (0.5 * math.pi * math.sin(math.pi * edge)) * sgn if edge < 1.0 else 0.0
        dde = (0.5 * math.pi**2 * math.cos(math.pi * edge)) if edge < 1.0 else 0.0
        s, c = math.sin(ph), math.cos(ph)
        pos = e * s
        vel = de * s + e * w * c
        acc = dde * s + 2 * de * w * c + e * (dw * c - w * w * s)
        return amp_v * pos, amp_v * vel, amp_v * acc
    return fn


def maneuvers(which: str = "train", setpoint_hz: float = 10.0) -> list[Reference]:
    """The test references: ``"train"`` (fitted) or ``"test"`` (held out: other axes, sizes and
    speeds). Each starts and ends at rest and lasts 4–9 s. The moves are as smooth as the
    planner's plans (jerk ≤ 4.5 m/s³, acceleration ≤ 2.5 m/s²): a rougher move sent with its
    acceleration outruns ArduCopter's jerk-limited shaping, which then overshoots by metres."""
    if which == "train":
        spec = [
            ("step x 2 m", 5.0, _step((2.0, 0.0, 0.0))),
            ("step z 1 m", 4.0, _step((0.0, 0.0, 1.0))),
            ("ramp x 2 m/s", 6.0, _ramp((2.0, 0.0, 0.0), 0.5, 3.0)),
            ("min-jerk x-y 6 m in 4.3 s", 6.0, _min_jerk((5.0, 3.3, 0.0), 0.5, 4.3)),
            ("min-jerk z 3 m in 3.5 s", 5.0, _min_jerk((0.0, 0.0, 3.0), 0.5, 3.5)),
            ("sweep y 1 m 0.1-0.25 Hz", 9.0, _sweep((0.0, 1.0, 0.0), 0.5, 8.0, 0.1, 0.25)),
            ("sweep z 0.5 m 0.1-0.35 Hz", 7.0, _sweep((0.0, 0.0, 0.5), 0.5, 6.0, 0.1, 0.35)),
        ]
    elif which == "test":
        spec = [
            ("step y -3 m", 6.0, _step((0.0, -3.0, 0.0))),
            ("ramp z -1 m/s", 5.0, _ramp((0.0, 0.0, -1.0), 0.5, 2.5)),
            ("min-jerk -x+y+z 5 m in 4.1 s", 6.0, _min_jerk((-3.5, 3.5, 1.0), 0.5, 4.1)),
            ("min-jerk y 10 m in 5.2 s", 7.0, _min_jerk((0.0, 10.0, 0.0), 0.5, 5.2)),
        ]
    else:
        raise InputError(f"maneuvers: which must be 'train' or 'test', got {which!r}")
    return [_from_function(name, dur, setpoint_hz, fn) for name, dur, fn in spec]


# -- simulation ----------------------------------------------------------------------------------


class _SqrtCtl:
    """ArduPilot's sqrt_controller on the norm of ``err`` (..., A): linear near zero, √(2·lim·e)
    beyond lim/p², never past the error in one step; its gain ``p``, limit ``lim`` and step
    ``dt`` fixed, so the constants are worked out once for a simulation's every step."""

    __slots__ = ("p", "lin", "half_lin", "two_lim", "dt")

    def __init__(self, p: np.ndarray, lim: np.ndarray, dt: float) -> None:
        self.p, self.dt = p, dt
        self.lin = lim / (p * p)
        self.half_lin = 0.5 * self.lin
        self.two_lim = 2.0 * lim

    def __call__(self, err: np.ndarray) -> np.ndarray:
        n = _norm(err)
        rate = np.where(n > self.lin, np.sqrt(self.two_lim * np.maximum(n - self.half_lin, 0.0)), n * self.p)
        np.minimum(rate, n / self.dt, out=rate)
        return np.where(n > 1e-12, err * (rate / np.maximum(n, 1e-12)), 0.0)


def _norm(x: np.ndarray) -> np.ndarray:
    """``np.linalg.norm(x, axis=-1, keepdims=True)`` for real ``x``, the same sums without its
    per-call overhead (a quarter of a fit's time: the identification simulates ~130,000 steps)."""
    return np.sqrt(np.add.reduce(x * x, axis=-1, keepdims=True))


def _limit(v: np.ndarray, lim: np.ndarray) -> np.ndarray:
    """``v`` (..., A) scaled down to the norm ``lim`` where it is longer."""
    n = _norm(v)
    return v * np.minimum(1.0, lim / np.maximum(n, 1e-12))


def _simulate_group(theta: np.ndarray, refs: Sequence[Reference], axes: slice, start_pos: np.ndarray,
                    start_vel: np.ndarray, dt_s: float, n_steps: int, accel_ff: bool) -> np.ndarray:
    """Positions (P, M, n_steps + 1, A) of every maneuver (M) under every parameter row of
    ``theta`` (P, 7), one axis group (``axes`` of x, y, z), from ``start_pos/vel`` (M, 3)."""
    p_n, m_n = theta.shape[0], len(refs)
    kpa, kpv, kp, kv, lag, amax = (theta[:, i].reshape(p_n, 1, 1) for i in range(6))
    jerk = kpa * amax
    a_n = axes.stop - axes.start
    sp_period = float(refs[0].t_s[1] - refs[0].t_s[0]) if refs[0].t_s.size > 1 else 0.1
    max_sp = max(r.t_s.size for r in refs)

    def padded(attr: str, hold: bool) -> np.ndarray:
        out = np.zeros((m_n, max_sp, a_n))
        for m, r in enumerate(refs):
            x = getattr(r, attr)[:, axes]
            out[m, : x.shape[0]] = x
            if hold:
                out[m, x.shape[0]:] = x[-1]
        return out

    sp_p, sp_v, sp_a = padded("pos_enu_m", True), padded("vel_enu_mps", False), padded("accel_enu_mps2", False)
    if not accel_ff:
        sp_a = np.zeros_like(sp_a)
    shape = (p_n, m_n, a_n)
    p = np.broadcast_to(start_pos[None, :, axes], shape).copy()
    v = np.broadcast_to(start_vel[None, :, axes], shape).copy()
    a = np.zeros(shape)
    dp, dv, da = p.copy(), np.zeros(shape), np.zeros(shape)
    tp, tv, ta = np.zeros(shape), np.zeros(shape), np.zeros(shape)
    out = np.empty((p_n, m_n, n_steps + 1, a_n))
    out[:, :, 0] = p
    k_lag = np.minimum(1.0, dt_s / lag)
    # the sqrt controllers' and limits' constants, once (the loop is per-call overhead: ~50 tiny
    # array operations a step, and a fit simulates ~50,000 steps)
    pos_ctl = _SqrtCtl(kpv, 0.5 * amax, dt_s)
    vel_ctl = _SqrtCtl(kpa, jerk, dt_s)
    jerk_dt = jerk * dt_s
    moving_accel = bool(np.any(sp_a))
    next_sp = 0
    for k in range(n_steps):
        t = k * dt_s
        while next_sp < max_sp and t >= next_sp * sp_period - 1e-9:
            tp[:] = sp_p[None, :, next_sp]
            tv[:] = sp_v[None, :, next_sp]
            ta[:] = sp_a[None, :, next_sp]
            next_sp += 1
        # the guided target runs on with its velocity (and acceleration) between setpoints
        if moving_accel:
            tp += tv * dt_s + 0.5 * ta * dt_s * dt_s
            tv += ta * dt_s
        else:
            tp += tv * dt_s
        # shaping (shape_pos_vel_accel): desired acceleration, bounded, jerk-limited
        vt = tv + pos_ctl(tp - dp)
        want = _limit(vel_ctl(vt - dv), amax)
        if moving_accel:
            want += ta
        want -= da
        da += _limit(want, jerk_dt)
        dp += dv * dt_s + 0.5 * da * dt_s * dt_s
        dv += da * dt_s
        # tracking, then the airframe's lag
        a_cmd = da + kv * (dv + kp * (dp - p) - v)
        a += (a_cmd - a) * k_lag
        v += a * dt_s
        p += v * dt_s
        out[:, :, k + 1] = p
    return out


def simulate(model: AutopilotModel, ref: Reference, *, start_pos_enu_m: Sequence[float] = (0.0, 0.0, 0.0),
             start_vel_enu_mps: Sequence[float] = (0.0, 0.0, 0.0), t_s: np.ndarray | None = None,
             dt_s: float = 0.01, accel_ff: bool = False) -> np.ndarray:
    """Predicted measured positions (T, 3) [m, ENU] at ``t_s`` (default: the setpoint times) of a
    vehicle at rest at the reference's start that is sent ``ref``'s setpoints (with their
    accelerations when ``accel_ff``), ``delay_s`` late."""
    times = ref.t_s if t_s is None else np.asarray(t_s, float)
    n_steps = int(math.ceil((float(np.max(times, initial=0.0)) + 0.01) / dt_s)) + 1
    sp = np.asarray(start_pos_enu_m, float).reshape(1, 3)
    sv = np.asarray(start_vel_enu_mps, float).reshape(1, 3)
    out = np.empty((times.size, 3))
    grid = dt_s * np.arange(n_steps + 1)
    for group, axes in ((model.horizontal, slice(0, 2)), (model.vertical, slice(2, 3))):
        pos = _simulate_group(group.vector()[None], [ref], axes, sp, sv, dt_s, n_steps, accel_ff)[0, 0]
        for j in range(pos.shape[1]):
            out[:, axes.start + j] = np.interp(times - group.delay_s, grid, pos[:, j])
    return out


# -- identification -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Recording:
    """A vehicle's measured response to one reference: at ``t_s`` (N,) [s since the maneuver
    started], position (N, 3) [m, ENU, from the start point] and velocity (N, 3) [m/s]."""

    ref: Reference
    t_s: np.ndarray
    pos_enu_m: np.ndarray
    vel_enu_mps: np.ndarray

    def __post_init__(self) -> None:
        if self.t_s.size < 5:
            raise InputError(f"recording of {self.ref.name!r}: {self.t_s.size} samples, too few to fit")


@dataclass(frozen=True)
class ManeuverFit:
    """How well the model and the planner's own assumption predict one recorded maneuver [m]."""

    name: str
    held_out: bool
    samples: int
    #: RMS / max of |model − flown| (3-D, at equal times)
    model_rms_m: float
    model_max_m: float
    #: RMS / max of |guided target − flown|: the planner's assumption that the vehicle is where
    #: its setpoint is
    plan_rms_m: float
    plan_max_m: float


@dataclass(frozen=True)
class FitResult:
    model: AutopilotModel
    prior: AutopilotModel
    maneuvers: tuple[ManeuverFit, ...]
    accel_ff: bool
    evaluations: int = 0
    notes: tuple[str, ...] = field(default_factory=tuple)
    #: how strongly the fit was held to the prior [m] (_fit_group)
    prior_weight_m: float = 0.0

    def summary(self, held_out: bool) -> tuple[float, float, float, float]:
        """(model RMS, model max, plan RMS, plan max) [m] over the train or held-out maneuvers."""
        rows = [m for m in self.maneuvers if m.held_out == held_out]
        if not rows:
            return (math.nan,) * 4  # type: ignore[return-value]
        w = np.array([m.samples for m in rows], float)
        rms = lambda xs: float(np.sqrt(np.sum(w * np.square(xs)) / w.sum()))  # noqa: E731
        return (rms([m.model_rms_m for m in rows]), max(m.model_max_m for m in rows),
                rms([m.plan_rms_m for m in rows]), max(m.plan_max_m for m in rows))

    def held_out_problems(self) -> tuple[str, ...]:
        """Why the model should not be planned with, judged on the held-out maneuvers (none
        held out: nothing to judge): RMS above :data:`HELD_OUT_RMS_M`, or not
        :data:`HELD_OUT_GAIN` times better than the planner's own assumption."""
        rms, _mx, plan_rms, _pmx = self.summary(True)
        if not math.isfinite(rms):
            return ()
        out = []
        if rms > HELD_OUT_RMS_M:
            out.append(f"it predicts the held-out maneuvers to {rms:.3f} m RMS, above {HELD_OUT_RMS_M:g} m")
        if rms * HELD_OUT_GAIN > plan_rms:
            out.append(f"it is not {HELD_OUT_GAIN:g} times better on them than the planner's own assumption "
                       f"({rms:.3f} against {plan_rms:.3f} m RMS)")
        return tuple(out)

    def to_dict(self) -> dict[str, Any]:
        return {"model": self.model.to_dict(), "prior": self.prior.to_dict(), "accel_ff": self.accel_ff,
                "held_out_problems": list(self.held_out_problems()),
                "evaluations": self.evaluations, "notes": list(self.notes), "prior_weight_m": self.prior_weight_m,
                "maneuvers": [dataclasses.asdict(m) for m in self.maneuvers]}


def _target_track(ref: Reference, t_s: np.ndarray, accel_ff: bool) -> np.ndarray:
    """Where the guided target is at ``t_s`` (the last setpoint run on with its velocity)."""
    idx = ref.index_at(t_s)
    tau = (t_s - ref.t_s[idx])[:, None]
    pos = ref.pos_enu_m[idx] + ref.vel_enu_mps[idx] * tau
    if accel_ff:
        pos = pos + 0.5 * ref.accel_enu_mps2[idx] * tau * tau
    return pos


def _residuals(theta: np.ndarray, recs: Sequence[Recording], axes: slice, dt_s: float, accel_ff: bool) -> np.ndarray:
    """Position errors model − flown of every recorded sample, per parameter row (P, S)."""
    t_max = max(float(r.t_s[-1]) for r in recs)
    n_steps = int(math.ceil(t_max / dt_s)) + 2
    sp = np.array([r.pos_enu_m[0] for r in recs])
    sv = np.array([r.vel_enu_mps[0] for r in recs])
    pos = _simulate_group(theta, [r.ref for r in recs], axes, sp, sv, dt_s, n_steps, accel_ff)
    grid = dt_s * np.arange(n_steps + 1)
    out = []
    for pi in range(theta.shape[0]):
        parts = []
        for m, r in enumerate(recs):
            tq = r.t_s - theta[pi, 6]
            for j in range(axes.stop - axes.start):
                parts.append(np.interp(tq, grid, pos[pi, m, :, j]) - r.pos_enu_m[:, axes.start + j])
        out.append(np.concatenate(parts))
    return np.array(out)


def _fit_group(prior: AxisGroupModel, recs: Sequence[Recording], axes: slice, dt_s: float,
               accel_ff: bool, prior_weight_m: float = PRIOR_WEIGHT_M) -> tuple[AxisGroupModel, int]:
    """Least squares of the recorded positions from ``prior``, each gain, the lag and the
    acceleration bound held towards its prior value in log space by ``prior_weight_m`` [m]
    (:data:`PRIOR_WEIGHT_M`; 0: plain least squares; the delay is free). The prior's gains and
    bound come from the vehicle's parameters (:func:`prior_model`), its lag is a typical one.
    The position and velocity loops' gains trade off against each other on responses that
    track their shaped trajectory closely: unheld, the embedded
    copter's vertical PSC_POSZ_P / PSC_VELZ_P (1 / 5) fitted to 0.51 / 3.34, a model of a
    sluggish vehicle that a planner leaning on it drove to 2.76 m/s up against 2.5."""
    from scipy.optimize import least_squares

    lo = np.array([_BOUNDS[f][0] for f in GROUP_FIELDS])
    hi = np.array([_BOUNDS[f][1] for f in GROUP_FIELDS])
    x0 = np.clip(prior.vector(), lo + 1e-6, hi - 1e-6)
    # fit in log space for the positive numbers (gains span decades); the delay linearly
    scale = np.array([True] * 6 + [False])
    enc = lambda x: np.where(scale, np.log(np.maximum(x, 1e-12)), x)  # noqa: E731
    dec = lambda z: np.where(scale, np.exp(z), z)  # noqa: E731
    z_prior = enc(x0)
    n_res = sum(int(r.t_s.size) for r in recs) * (axes.stop - axes.start)
    # (w·Δz)² = n_res·(prior_weight_m·Δz)²: every sample that much further off
    w = np.where(scale, float(prior_weight_m) * math.sqrt(n_res), 0.0)  # fit_model checked it is >= 0
    held = bool(np.any(w > 0.0))
    evals = [0]
    h = np.where(scale, 1e-3, 2e-3)
    last: list = [None, None]  # the point [z] last simulated, and its residuals with its neighbours'

    def simulate_at(z: np.ndarray) -> np.ndarray:
        # the point and every column of its finite-difference Jacobian in one batched simulation:
        # the simulation's cost is its per-step overhead, the same for 8 rows as for one, and the
        # solver asks for the Jacobian at every point it accepts, right after its residuals
        if last[0] is None or not np.array_equal(last[0], z):
            zs = np.vstack([z] + [z + h * e for e in np.eye(z.size)])
            evals[0] += 1
            last[0], last[1] = z.copy(), _residuals(dec(zs), recs, axes, dt_s, accel_ff)
        return last[1]

    def fun(z: np.ndarray) -> np.ndarray:
        r = simulate_at(z)[0]
        return np.concatenate([r, w * (z - z_prior)]) if held else r

    def jac(z: np.ndarray) -> np.ndarray:
        r = simulate_at(z)
        j = ((r[1:] - r[0]) / h[:, None]).T
        return np.vstack([j, np.diag(w)]) if held else j

    res = least_squares(fun, z_prior, jac=jac, bounds=(enc(lo), enc(hi)), x_scale=1.0, max_nfev=60,
                        xtol=1e-4, ftol=1e-6)
    return AxisGroupModel.from_vector(dec(res.x)), evals[0]


def _uses(rec: Recording, axes: slice) -> bool:
    """Whether a maneuver moves any axis of the group (the others only hold)."""
    span = np.ptp(rec.ref.pos_enu_m[:, axes], axis=0) if rec.ref.pos_enu_m.size else np.zeros(1)
    return bool(np.max(span, initial=0.0) > 0.05)


def evaluate(model: AutopilotModel, recs: Sequence[Recording], held_out: Sequence[bool],
             accel_ff: bool, dt_s: float = 0.01) -> tuple[ManeuverFit, ...]:
    """Per maneuver: the model's and the planner's assumption's errors against the flown pose."""
    out = []
    for rec, ho in zip(recs, held_out):
        pred = np.empty_like(rec.pos_enu_m)
        for group, axes in ((model.horizontal, slice(0, 2)), (model.vertical, slice(2, 3))):
            theta = group.vector()[None]
            pred[:, axes] = _residuals(theta, [rec], axes, dt_s, accel_ff)[0].reshape(axes.stop - axes.start, -1).T \
                + rec.pos_enu_m[:, axes]
        e = np.linalg.norm(pred - rec.pos_enu_m, axis=1)
        e_plan = np.linalg.norm(_target_track(rec.ref, rec.t_s, accel_ff) - rec.pos_enu_m, axis=1)
        out.append(ManeuverFit(rec.ref.name, bool(ho), int(rec.t_s.size), float(np.sqrt(np.mean(e**2))),
                               float(e.max()), float(np.sqrt(np.mean(e_plan**2))), float(e_plan.max())))
    return tuple(out)


def fit_model(train: Sequence[Recording], held_out: Sequence[Recording] = (), *, prior: AutopilotModel | None = None,
              accel_ff: bool = False, dt_s: float = 0.01, source: str = "fit",
              prior_weight_m: float = PRIOR_WEIGHT_M) -> FitResult:
    """Identify the model from ``train`` recordings (least squares on the measured positions,
    each axis group from the maneuvers that move it, held towards ``prior`` by
    ``prior_weight_m`` [m], :func:`_fit_group`) and score it on ``train`` and ``held_out``."""
    if not (math.isfinite(prior_weight_m) and prior_weight_m >= 0.0):
        raise ConfigError(f"the prior's weight must be a finite number >= 0 m, got {prior_weight_m}")
    if not train:
        raise InputError("fit_model: no recordings to fit")
    prior = prior or prior_model()
    groups = {}
    evals = 0
    notes = []
    for name, g, axes in (("horizontal", prior.horizontal, slice(0, 2)), ("vertical", prior.vertical, slice(2, 3))):
        recs = [r for r in train if _uses(r, axes)]
        if not recs:
            groups[name] = g
            notes.append(f"no maneuver moves the {name} axes: the prior is kept")
            continue
        groups[name], n_ev = _fit_group(g, recs, axes, dt_s, accel_ff, prior_weight_m)
        evals += n_ev
    model = AutopilotModel(groups["horizontal"], groups["vertical"],
                           f"{source}: {len(train)} maneuvers{', acceleration sent' if accel_ff else ''}")
    scores = evaluate(model, list(train) + list(held_out), [False] * len(train) + [True] * len(held_out), accel_ff, dt_s)
    return FitResult(model, prior, scores, accel_ff, evals, tuple(notes), prior_weight_m)


# -- a target that stops -------------------------------------------------------------------------


@dataclass(frozen=True)
class StopResponse:
    """How one axis group flies when its GUIDED target, run on at a constant speed, stops dead
    (GUID_TIMEOUT zeroes its velocity): the shaper brakes the desired trajectory at its
    acceleration bound, past the stopped target, and brings it back. ``pos_m`` (S, T) [m] and
    ``vel_mps`` (S, T) [m/s]: along the run, from the point where the target stopped, for each
    speed ``speeds_mps`` (S,) at ``taus_s`` (T,) [s] after it stopped (the vehicle on the target
    until then). Beyond the last tau it has settled."""

    speeds_mps: np.ndarray
    taus_s: np.ndarray
    pos_m: np.ndarray
    vel_mps: np.ndarray

    def sample(self, speed_mps: np.ndarray, tau_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bilinear look-up at speeds (N,) ≥ 0 [m/s] (clamped to the table) and times (N, T)
        [s] ≥ 0: offsets along the run [m] and speeds along it [m/s], both (N, T)."""
        s = np.clip(np.asarray(speed_mps, float), self.speeds_mps[0], self.speeds_mps[-1])
        tau = np.clip(np.asarray(tau_s, float), self.taus_s[0], self.taus_s[-1])
        ds, dt = float(self.speeds_mps[1] - self.speeds_mps[0]), float(self.taus_s[1] - self.taus_s[0])
        fs = (s - self.speeds_mps[0]) / ds
        i = np.minimum(fs.astype(int), len(self.speeds_mps) - 2)
        ws = (fs - i)[:, None]
        ft = (tau - self.taus_s[0]) / dt
        j = np.minimum(ft.astype(int), len(self.taus_s) - 2)
        wt = ft - j
        ii = i[:, None]

        def look(tab: np.ndarray) -> np.ndarray:
            lo = tab[ii, j] * (1.0 - wt) + tab[ii, j + 1] * wt
            hi = tab[ii + 1, j] * (1.0 - wt) + tab[ii + 1, j + 1] * wt
            return lo * (1.0 - ws) + hi * ws

        return look(self.pos_m), look(self.vel_mps)


def stop_response(group: AxisGroupModel, *, speed_max_mps: float = 10.0, speed_step_mps: float = 0.25,
                  tau_max_s: float = 9.0, tau_step_s: float = 0.05, dt_s: float = 0.01) -> StopResponse:
    """:class:`StopResponse` of ``group`` (the module's chain, one axis, no delay: the stop is
    the autopilot's own), for speeds 0..``speed_max_mps`` and times 0..``tau_max_s``."""
    if not (speed_step_mps > 0 and speed_max_mps > speed_step_mps and tau_step_s > 0 and tau_max_s > tau_step_s
            and 0 < dt_s <= tau_step_s):
        raise ConfigError("stop_response: speeds and times must be positive ranges, dt_s within (0, tau_step_s]")
    every = int(round(tau_step_s / dt_s))
    if abs(every * dt_s - tau_step_s) > 1e-9:
        raise ConfigError(f"stop_response: dt_s {dt_s} must divide tau_step_s {tau_step_s}")
    speeds = np.arange(0.0, speed_max_mps + 0.5 * speed_step_mps, speed_step_mps)
    taus = np.arange(0.0, tau_max_s + 0.5 * tau_step_s, tau_step_s)
    kpa, kpv, kp, kv, lag, amax = (float(x) for x in group.vector()[:6])
    jerk = kpa * amax

    def sqrt_ctl(err: np.ndarray, gain: float, lim: float) -> np.ndarray:  # _SqrtCtl on one axis
        mag = np.abs(err)
        lin = lim / (gain * gain)
        rate = np.where(mag > lin, np.sqrt(2.0 * lim * np.maximum(mag - 0.5 * lin, 0.0)), mag * gain)
        return np.sign(err) * np.minimum(rate, mag / dt_s)

    n = len(speeds)
    p, v, a = np.zeros(n), speeds.copy(), np.zeros(n)
    dp, dv, da = np.zeros(n), speeds.copy(), np.zeros(n)
    k_lag = min(1.0, dt_s / lag)
    pos, vel = np.empty((n, len(taus))), np.empty((n, len(taus)))
    pos[:, 0], vel[:, 0] = 0.0, speeds
    for k in range(1, (len(taus) - 1) * every + 1):
        want = np.clip(sqrt_ctl(sqrt_ctl(-dp, kpv, 0.5 * amax) - dv, kpa, jerk), -amax, amax)
        da += np.clip(want - da, -jerk * dt_s, jerk * dt_s)
        dp += dv * dt_s + 0.5 * da * dt_s * dt_s
        dv += da * dt_s
        a += (da + kv * (dv + kp * (dp - p) - v) - a) * k_lag
        v += a * dt_s
        p += v * dt_s
        if k % every == 0:
            pos[:, k // every], vel[:, k // every] = p, v
    return StopResponse(speeds, taus, pos, vel)


_PRIOR = prior_model()


@functools.lru_cache(maxsize=8)
def stop_tables(model: AutopilotModel | None = None) -> tuple[StopResponse, StopResponse]:
    """:func:`stop_response` of both axis groups of ``model`` (None: :func:`prior_model`),
    computed once per model and process (0.1 s): horizontal, vertical."""
    m = model or _PRIOR
    # settled within the table's 9 s up to these speeds (8 m/s: 14.7 m past, back at 0.1 m)
    return stop_response(m.horizontal, speed_max_mps=8.0), stop_response(m.vertical, speed_max_mps=3.5)


def stop_offsets_enu_m(model: AutopilotModel | None, vel_enu_mps: np.ndarray,
                       after_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where vehicles whose GUIDED targets stopped dead at velocities ``vel_enu_mps`` (N, 3)
    [m/s, ENU] are, ``after_s`` (T,) [s] ≥ 0 after it, from the stopped target (the horizontal
    group along its horizontal velocity, the vertical one on its own; :func:`stop_tables`):
    offsets (N, T, 3) [m] and velocities (N, T, 3) [m/s] (zero at ``after_s`` = 0, where the
    target stops: its velocity then is the caller's)."""
    xy_tab, z_tab = stop_tables(model)
    v = np.asarray(vel_enu_mps, float).reshape(-1, 3)
    after = np.broadcast_to(np.maximum(np.asarray(after_s, float), 0.0)[None], (len(v), np.size(after_s)))
    moving = after > 0
    off, vel = np.zeros(after.shape + (3,)), np.zeros(after.shape + (3,))
    s_xy = np.hypot(v[:, 0], v[:, 1])
    o, w = xy_tab.sample(s_xy, after)
    d = np.where(s_xy[:, None] > 1e-9, v[:, :2] / np.maximum(s_xy, 1e-9)[:, None], 0.0)
    off[..., :2] = o[..., None] * d[:, None, :]
    vel[..., :2] = np.where(moving, w, 0.0)[..., None] * d[:, None, :]
    o, w = z_tab.sample(np.abs(v[:, 2]), after)
    sgn = np.sign(v[:, 2])[:, None]
    off[..., 2] = sgn * o
    vel[..., 2] = sgn * np.where(moving, w, 0.0)
    return off, vel
