"""The vectorised fleet stepper (sitl/builtin/fleet.py) against the scalar Vehicle it transcribes.

Each scenario drives one scalar :class:`Vehicle` and one lane of a :class:`FleetPhysics` with
the same commands at the same simulated instants; all scenarios share one fleet (different
modes in different lanes at once, lanes whose clocks start at different steps). Every step the
whole state must agree to rounding: numpy's transcendental functions may differ from ``math``'s
in the last bit, nothing more.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from sitl.builtin import vehicle as vh
from sitl.builtin.fleet import FIELDS, FleetPhysics, FleetVehicle
from sitl.builtin.params import ParamStore
from sitl.builtin.vehicle import Vehicle, VehicleConfig

Script = Callable[[Vehicle, int], None]   # (vehicle, local step index) → commands before the step


def _config(**kw: object) -> VehicleConfig:
    base = dict(home_lat_deg=47.0, home_lon_deg=8.0, home_alt_m=500.0, ready_s=3.0, gps_fix_s=1.14)
    base.update(kw)
    return VehicleConfig(**base)


def _takeoff_at(v: Vehicle, k: int, at: int, alt: float = 10.0) -> None:
    if k == at:
        assert v.set_mode(vh.GUIDED)[0] and v.arm()[0] and v.takeoff(alt)[0]


def position_then_param_change(v: Vehicle, k: int) -> None:
    _takeoff_at(v, k, 320)
    if k == 1800:
        v.set_guided_target(0xDF8, (60.0, 0.0, -10.0), None, None, None, None)
    if k == 2500:
        v.params.set("WPNAV_SPEED", 300)
        v.params.set("PSC_JERK_XY", 2.0)


def posvel_ramp_with_yaw(v: Vehicle, k: int) -> None:
    _takeoff_at(v, k, 320, 6.0)
    if 1500 <= k < 4500 and k % 5 == 0:        # MAVSDK re-sends at 20 Hz
        s = (k - 1500) * 0.01
        v.set_guided_target(0x9C0, (1.5 * s, 2.0 * s, -6.0), (1.5, 2.0, 0.0), None,
                            math.radians(30.0) if k < 3000 else None, None)


def velocity_accel_timeouts(v: Vehicle, k: int) -> None:
    _takeoff_at(v, k, 320)
    if k == 1600:
        v.set_guided_target(0xDC7, None, (3.0, -1.0, 0.5), None, None, 0.4)
    if k == 2600:
        v.set_guided_target(0xC3F, None, None, (1.0, 0.5, 0.0), None, None)
    if k == 3600:
        v.set_guided_target(0xFFF, None, None, None, None, None)     # nothing usable: stop
    if k == 3900:
        v.set_yaw(90.0, 0.0, 1, True)


def land(v: Vehicle, k: int) -> None:
    _takeoff_at(v, k, 320, 12.0)
    if k == 1800:
        v.set_guided_target(0xDF8, (5.0, 5.0, -12.0), None, None, None, None)
    if k == 2600:
        assert v.set_mode(vh.LAND)[0]


def rtl(v: Vehicle, k: int) -> None:
    _takeoff_at(v, k, 320, 12.0)
    if k == 1000:
        v.set_guided_target(0xDF8, (20.0, 10.0, -12.0), None, None, None, None)
    if k == 1400:
        assert v.set_mode(vh.RTL)[0]


def brake_loiter_stabilize(v: Vehicle, k: int) -> None:
    _takeoff_at(v, k, 320, 20.0)
    if k == 2000:
        v.set_guided_target(0xDC7, None, (4.0, 0.0, 0.0), None, None, None)
    if k == 2300:
        assert v.set_mode(vh.BRAKE)[0]
    if k == 2800:
        assert v.set_mode(vh.LOITER)[0]
    if k == 3300:
        assert v.set_mode(vh.GUIDED)[0]
    if k == 3800:
        assert v.set_mode(vh.STABILIZE)[0]        # falls


def wind_gusts_noise(v: Vehicle, k: int) -> None:
    _takeoff_at(v, k, 320, 8.0)
    if k == 2000:
        v.set_guided_target(0xDF8, (-10.0, 4.0, -8.0), None, None, None, None)


def idle_prearm_reports(v: Vehicle, k: int) -> None:
    if k == 100:
        v.set_mode(vh.GUIDED)                       # lost at "ArduPilot Ready"
    if k == 3000:
        v.set_mode(vh.GUIDED)
    if k == 3500:
        v.arm()                                     # refused: not ready


def setpoints_before_takeoff_disarm(v: Vehicle, k: int) -> None:
    if k == 320:
        assert v.set_mode(vh.GUIDED)[0] and v.arm()[0]
        v.takeoff(10.0)
    if 320 <= k < 360:
        v.set_guided_target(0x9C0, (5.0, 0.0, -10.0), (0.0, 0.0, 0.0), None, 0.0, None)


def speed_overrides(v: Vehicle, k: int) -> None:
    _takeoff_at(v, k, 320)
    if k == 1600:
        v.speed_override_mps = 2.0
        v.speed_up_override_mps = 1.0
        v.set_guided_target(0xDF8, (15.0, -15.0, -20.0), None, None, None, None)
    if k == 3000:
        v.speed_dn_override_mps = 0.7
        v.set_guided_target(0xDF8, (15.0, -15.0, -12.0), None, None, None, None)


SCENARIOS: dict[str, tuple[Script, dict, int]] = {
    # name: (script, VehicleConfig overrides, step at which the lane's clock starts)
    "position_then_param_change": (position_then_param_change, {}, 0),
    "posvel_ramp_with_yaw": (posvel_ramp_with_yaw, {"home_hdg_deg": 350.0}, 7),
    "velocity_accel_timeouts": (velocity_accel_timeouts, {}, 0),
    "land": (land, {}, 133),
    "rtl": (rtl, {}, 0),
    "brake_loiter_stabilize": (brake_loiter_stabilize, {}, 41),
    "wind_gusts_noise": (wind_gusts_noise, {"wind_mps": 4.0, "wind_from_deg": 250.0,
                                            "wind_turb_mps": 1.0, "gps_noise_m": 0.3, "seed": 7}, 0),
    "idle_prearm_reports": (idle_prearm_reports, {"ready_s": 50.0, "gps_fix_s": 19.0}, 3),
    "setpoints_before_takeoff_disarm": (setpoints_before_takeoff_disarm, {}, 0),
    "speed_overrides": (speed_overrides, {}, 0),
}
STEPS = 6000


def _state(v: Vehicle) -> np.ndarray:
    out = []
    for name in FIELDS:
        if name.startswith("_home_"):
            x = v.home_ned["ned".index(name[-1])]
        else:
            x = getattr(v, name)
        out.append(math.nan if x is None else float(x))
    return np.array(out)


def _plain(v: Vehicle) -> tuple:
    return (v.mode, v.sub, v.armed, v.land_complete, v.gps_fix, v.home_set, v.ekf_ready,
            v.home_version, v._boot_stage, v._rtl_stage, v.landed_state, list(v.statustexts))


def test_fleet_step_matches_the_scalar_vehicle_in_every_scenario_at_once() -> None:
    names = list(SCENARIOS)
    cfgs = [_config(**SCENARIOS[n][1]) for n in names]
    fleet = FleetPhysics(cfgs, [ParamStore() for _ in names])
    refs = [Vehicle(c, ParamStore()) for c in cfgs]
    starts = [SCENARIOS[n][2] for n in names]
    worst = dict.fromkeys(names, 0.0)
    for g in range(STEPS + max(starts)):
        for i, name in enumerate(names):
            if g == starts[i]:
                fleet.activate(i)
            k = g - starts[i]
            if 0 <= k < STEPS:
                script = SCENARIOS[name][0]
                script(refs[i], k)
                script(fleet.vehicles[i], k)
                fleet.touch(i)
                refs[i].step()
            elif k >= STEPS:
                fleet.deactivate(i)
        fleet.step()
        for i, name in enumerate(names):
            k = g - starts[i]
            if 0 <= k < STEPS and (k % 7 == 0 or k == STEPS - 1):
                a, b = _state(refs[i]), _state(fleet.vehicles[i])
                same_nan = np.isnan(a) == np.isnan(b)
                assert same_nan.all(), (name, k, [FIELDS[j] for j in np.flatnonzero(~same_nan)])
                err = np.nanmax(np.abs(a - b) / (1.0 + np.abs(a)))
                worst[name] = max(worst[name], float(err))
                assert err < 1e-9, (name, k, FIELDS[int(np.nanargmax(np.abs(a - b)))], err)
                assert _plain(refs[i]) == _plain(fleet.vehicles[i]), (name, k)
    # the scenarios did what they are named for
    by = dict(zip(names, refs))
    assert by["land"].land_complete and not by["land"].armed
    assert not by["rtl"].armed and math.hypot(by["rtl"].pn, by["rtl"].pe) < 0.5
    assert by["posvel_ramp_with_yaw"].pe > 50.0
    assert not by["setpoints_before_takeoff_disarm"].armed
    assert any(t.startswith("PreArm:") for _, t in by["idle_prearm_reports"].statustexts)
    assert by["brake_loiter_stabilize"].pd == 0.0


def test_a_fleet_vehicle_is_a_vehicle_whose_state_is_its_column() -> None:
    fleet = FleetPhysics([_config(), _config(home_hdg_deg=90.0)], [ParamStore(), ParamStore()])
    a, b = fleet.vehicles
    assert isinstance(a, FleetVehicle) and a.yaw == 0.0 and b.yaw == pytest.approx(math.pi / 2)
    a.tp_n = 3.5
    a.yaw_target = None
    b.yaw_target = 1.0
    assert fleet.S[FIELDS.index("tp_n"), 0] == 3.5 and a.yaw_target is None and b.yaw_target == 1.0
    assert a.armed is False and type(a.mode) is int and a.home_ned == (0.0, 0.0, 0.0)
    fleet.activate(0)
    for _ in range(10):
        fleet.step()
    assert a.t_s == pytest.approx(0.1) and b.t_s == 0.0     # b's clock has not started
    b.params.set("WPNAV_SPEED", 500)                        # cached for the vectorised step
    from sitl.builtin.fleet import _D
    assert fleet.D[_D["speed_xy"], 1] == 5.0 and fleet.D[_D["speed_xy"], 0] == 10.0
