"""The embedded simulator's copters as an offline vehicle model (no MAVLink, no sockets, no clock).

:class:`ArduCopterModel` flies N :class:`~sitl.builtin.vehicle.Vehicle` objects, the very
ArduCopter-compatible vehicles the embedded simulator serves over MAVLink, in process, for
:func:`core.offline.simulate` (``gcs plan --vehicle-model arducopter``). Between two control
ticks it does what the live agent and the autopilot do:

* every ``1 / setpoint_hz`` [s] it sends each vehicle its current plan sampled ``lead_s`` ahead
  as a GUIDED position+velocity target (plus the plan's acceleration with ``accel_ff``), as the
  agent's setpoint loop does through MAVSDK;
* the vehicles' position controllers (jerk- and acceleration-shaped, with lag) and physics run
  at their own rate (``dt_s``);
* the tick then gets each vehicle's position estimate and velocity, as the agent gets MAVSDK
  telemetry (here without its 0.1 s of delay).

Before the first tick every vehicle arms on the ground under its start slot, takes off to the
slot's height and holds there (``reset``). Positions are fleet ENU [m]; the vehicles' own frame
is NED about one shared origin.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from core.autopilot import Recording, Reference
from core.config import LIVE
from core.errors import ConfigError
from core.offline import ModelFlight
from core.tick import Plan
from sitl.builtin.params import ParamStore
from sitl.builtin.vehicle import GUIDED, Vehicle, VehicleConfig

#: the formation-gcs ArduCopter defaults the live backends load (sitl/params/copter-gcs.parm)
GCS_PARAMS = Path(__file__).resolve().parent.parent / "params" / "copter-gcs.parm"
#: type_mask of SET_POSITION_TARGET_LOCAL_NED as MAVSDK sends it: position+velocity, and with
#: the acceleration too (the simulator only looks at which fields are set)
_MASK_PV, _MASK_PVA = 0x0DC0, 0x0C00


def _ned(v_enu: np.ndarray) -> tuple[float, float, float]:
    return float(v_enu[1]), float(v_enu[0]), -float(v_enu[2])


class ArduCopterModel:
    """N embedded-simulator copters flown from control-tick plans (module docstring)."""

    name = "arducopter"

    def __init__(self, *, setpoint_hz: float = LIVE.setpoint_hz, lead_s: float = 0.0, accel_ff: bool = False,
                 dt_s: float = 0.01, params_file: Path | None = GCS_PARAMS,
                 params: Mapping[str, float] | None = None, settle_timeout_s: float | None = None) -> None:
        if not (math.isfinite(setpoint_hz) and setpoint_hz > 0):
            raise ConfigError(f"setpoint_hz must be > 0, got {setpoint_hz}")
        if not (math.isfinite(lead_s) and lead_s >= 0):
            raise ConfigError(f"lead_s must be >= 0 s, got {lead_s}")
        if not (0 < dt_s <= 0.05):
            raise ConfigError(f"dt_s must be in (0, 0.05] s, got {dt_s}")
        self.setpoint_period_s = 1.0 / setpoint_hz
        self.lead_s = float(lead_s)
        self.accel_ff = bool(accel_ff)
        self.dt_s = float(dt_s)
        self.params_file = params_file
        self.params = dict(params or {})
        #: how long the take-off into the start may take [s]; None: 30 s plus twice the climb to
        #: the highest slot at WPNAV_SPEED_UP
        self.settle_timeout_s = settle_timeout_s
        self.vehicles: list[Vehicle] = []
        self._next_sp_s = 0.0
        self._n_sub = 1

    # -- setup ---------------------------------------------------------------------------------

    def _new_vehicle(self, i: int) -> Vehicle:
        ps = ParamStore()
        if self.params_file is not None:
            ps.load_defaults_file(self.params_file)
        for name, value in self.params.items():
            if ps.set(name, value) is None:
                raise ConfigError(f"the embedded simulator has no parameter {name}")
        return Vehicle(VehicleConfig(-35.363262, 149.165237, 584.0, ready_s=0.0, gps_fix_s=0.0, seed=i + 1,
                                     dt_s=self.dt_s), ps)

    def reset(self, start_enu_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Arm every vehicle under its slot of ``start_enu_m`` (N, 3) [m, ENU], take off to the
        slot's height and hold until all have settled; return the measured positions [m] and
        velocities [m/s] (N, 3). Raises ConfigError when they do not settle."""
        start = np.asarray(start_enu_m, float).reshape(-1, 3)
        self.vehicles = [self._new_vehicle(i) for i in range(len(start))]
        for v, p in zip(self.vehicles, start):
            v.pn, v.pe, v.pd = float(p[1]), float(p[0]), 0.0
            v.step()  # boot (ready_s = 0: position estimate at once)
            if not (v.set_mode(GUIDED)[0] and v.arm()[0] and v.takeoff(max(float(p[2]), 1.0))[0]):
                raise ConfigError(f"the embedded vehicle under {p.tolist()} did not take off")
        timeout_s = self.settle_timeout_s
        if timeout_s is None:
            climb_mps = max(self.vehicles[0].params.get("WPNAV_SPEED_UP") / 100.0, 0.1) if self.vehicles else 2.5
            timeout_s = 30.0 + 2.0 * float(np.max(start[:, 2], initial=0.0)) / climb_mps
        steps = int(math.ceil(timeout_s / self.dt_s))
        for k in range(steps):
            for v in self.vehicles:
                v.step()
            if k % 10 == 0:
                pos, vel = self.measured()
                if np.all(np.linalg.norm(pos - start, axis=1) < 0.05) and np.all(np.linalg.norm(vel, axis=1) < 0.05):
                    break
        else:
            raise ConfigError(f"the embedded vehicles did not settle at their start within {timeout_s:g} s")
        for v, p in zip(self.vehicles, start):  # hold the slot itself, not the takeoff target
            v.set_guided_target(_MASK_PV, _ned(p), (0.0, 0.0, 0.0), None, None, None)
        self._next_sp_s = 0.0
        return self.measured()

    # -- flight --------------------------------------------------------------------------------

    def measured(self) -> tuple[np.ndarray, np.ndarray]:
        """Position estimates [m] and velocities [m/s], fleet ENU (N, 3)."""
        pos = np.array([(v.est_pos_ned_m[1], v.est_pos_ned_m[0], -v.est_pos_ned_m[2]) for v in self.vehicles])
        vel = np.array([(v.ve, v.vn, -v.vd) for v in self.vehicles])
        return pos, vel

    def truth(self) -> np.ndarray:
        """True positions [m], fleet ENU (N, 3)."""
        return np.array([(v.pe, v.pn, -v.pd) for v in self.vehicles])

    def fly(self, t_s: float, h_s: float, plans: Sequence[Plan], frozen: Sequence[bool] | None = None) -> ModelFlight:
        """Fly mission time [t_s, t_s + h_s) following ``plans`` (one per vehicle): setpoints
        every setpoint period, the vehicles stepped every ``dt_s``; a ``frozen`` vehicle gets
        none (its computer is stopped: its GUIDED target runs on until GUID_TIMEOUT). Returns
        the true positions at every physics step and the measured state at ``t_s + h_s``."""
        if len(plans) != len(self.vehicles):
            raise ConfigError(f"{len(plans)} plans for {len(self.vehicles)} vehicles")
        n_sub = max(1, int(round(h_s / self.dt_s)))
        times = t_s + self.dt_s * np.arange(n_sub)
        truth = np.empty((n_sub, len(self.vehicles), 3))
        mask = _MASK_PVA if self.accel_ff else _MASK_PV
        for j, tau in enumerate(times):
            if tau >= self._next_sp_s - 1e-9:
                for i, (v, plan) in enumerate(zip(self.vehicles, plans)):
                    if frozen is not None and frozen[i]:
                        continue
                    p, vel, a = plan.sample_pva(float(tau) + self.lead_s)
                    v.set_guided_target(mask, _ned(p), _ned(vel), _ned(a) if self.accel_ff else None, None, None)
                self._next_sp_s = max(self._next_sp_s + self.setpoint_period_s, float(tau) + 1e-9)
            truth[j] = self.truth()
            for v in self.vehicles:
                v.step()
        pos, vel = self.measured()
        return ModelFlight(times_s=times, pos_enu_m=truth, end_pos_enu_m=pos, end_vel_enu_mps=vel)


def record_maneuvers(refs: Sequence[Reference], *, accel_ff: bool = False, telemetry_hz: float = 10.0,
                     settle_s: float = 2.0, alt_m: float = 10.0, dt_s: float = 0.01,
                     params_file: Path | None = GCS_PARAMS, params: Mapping[str, float] | None = None,
                     seed: int = 1) -> list[Recording]:
    """Fly one embedded copter through ``refs`` in process (no MAVLink, no clock) and record its
    measured response, as ``gcs sitl identify`` does over MAVLink: take off to ``alt_m``, and
    before each maneuver hold its start for ``settle_s``; setpoints at the references' own
    times, the position estimate and velocity sampled at ``telemetry_hz``. Positions are ENU
    [m] from each maneuver's start point."""
    ps = ParamStore()
    if params_file is not None:
        ps.load_defaults_file(params_file)
    for name, value in (params or {}).items():
        if ps.set(name, value) is None:
            raise ConfigError(f"the embedded simulator has no parameter {name}")
    v = Vehicle(VehicleConfig(-35.363262, 149.165237, 584.0, ready_s=0.0, gps_fix_s=0.0, seed=seed, dt_s=dt_s), ps)
    v.step()
    if not (v.set_mode(GUIDED)[0] and v.arm()[0] and v.takeoff(alt_m)[0]):
        raise ConfigError("the embedded vehicle did not take off")
    for _ in range(int(round((alt_m / 2.5 + 10.0) / dt_s))):
        v.step()
    mask = _MASK_PVA if accel_ff else _MASK_PV
    start = np.array([v.est_pos_ned_m[1], v.est_pos_ned_m[0], alt_m])
    out: list[Recording] = []
    tel_every = max(1, int(round(1.0 / (telemetry_hz * dt_s))))
    for ref in refs:
        for _ in range(int(round(settle_s / dt_s))):
            if _ % 10 == 0:
                v.set_guided_target(_MASK_PV, _ned(start), (0.0, 0.0, 0.0), None, None, None)
            v.step()
        ts, ps_, vs = [], [], []
        n_steps = int(round(ref.duration_s / dt_s)) + 1
        next_sp = 0
        for k in range(n_steps):
            t = k * dt_s
            while next_sp < ref.t_s.size and t >= ref.t_s[next_sp] - 1e-9:
                a = _ned(ref.accel_enu_mps2[next_sp]) if accel_ff else None
                v.set_guided_target(mask, _ned(start + ref.pos_enu_m[next_sp]), _ned(ref.vel_enu_mps[next_sp]), a,
                                    None, None)
                next_sp += 1
            if k % tel_every == 0:
                n, e, d = v.est_pos_ned_m
                ts.append(t)
                ps_.append((e - start[0], n - start[1], -d - start[2]))
                vs.append((v.ve, v.vn, -v.vd))
            v.step()
        out.append(Recording(ref, np.array(ts), np.array(ps_), np.array(vs)))
        start = start + ref.pos_enu_m[-1]
    return out
