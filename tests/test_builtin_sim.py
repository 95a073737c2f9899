"""The embedded ArduCopter-compatible simulator (sitl/builtin).

Three layers: the controller and physics without I/O (fast), the MAVLink face driven by
pymavlink in a real subprocess, and a MAVSDK (mavsdk.asyncio) flight. Expected behaviour comes
from /work/shared/ardupilot-sitl-facts.md and ArduCopter's source (AC_PosControl, ModeGuided).
Subprocess tests use instances 40+ (ports 6160+) and speedup 10. Each runs twice: on the
single-vehicle process and on a multi-vehicle one (``--fleet``: the vehicle under test and two
idle companions at instances 380+, stepped by the vectorised physics of sitl/builtin/fleet.py).
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl.builtin import READY_PREFIX, serial0_port
from sitl.builtin import vehicle as vh
from sitl.builtin.params import ParamStore
from sitl.builtin.vehicle import Vehicle, VehicleConfig, sqrt_controller

REPO = Path(__file__).resolve().parents[1]


# ============================================================== controller & physics (no I/O)
def make_vehicle(**kw: object) -> Vehicle:
    cfg = VehicleConfig(home_lat_deg=47.0, home_lon_deg=8.0, home_alt_m=500.0, **kw)
    return Vehicle(cfg, ParamStore())


def run_s(v: Vehicle, seconds: float) -> None:
    for _ in range(int(round(seconds / v.cfg.dt_s))):
        v.step()


def airborne(alt_m: float = 10.0, **kw: object) -> Vehicle:
    v = make_vehicle(**kw)
    run_s(v, v.cfg.ready_s + 0.1)
    assert v.set_mode(vh.GUIDED)[0] and v.arm()[0] and v.takeoff(alt_m)[0]
    run_s(v, 15.0)
    assert v.sub == vh.SUB_POS and abs(-v.est_pos_ned_m[2] - alt_m) < 0.05 + 3 * v.cfg.gps_noise_m
    return v


def test_sqrt_controller_is_linear_near_zero_then_sqrt_and_never_overshoots() -> None:
    assert sqrt_controller(0.5, 1.0, 1.25, 0.0) == pytest.approx(0.5)          # linear region
    assert sqrt_controller(10.0, 1.0, 1.25, 0.0) == pytest.approx(math.sqrt(2 * 1.25 * 9.375))
    assert sqrt_controller(-10.0, 1.0, 1.25, 0.0) == pytest.approx(-math.sqrt(2 * 1.25 * 9.375))
    assert sqrt_controller(0.001, 1000.0, 0.0, 0.01) == pytest.approx(0.1)     # |e|/dt cap


def test_prearm_timeline_until_guided_can_arm() -> None:
    # Real SITL (R ≈ 42 s): "Arm: System not initialised"; a mode set then is lost (init
    # sets STABILIZE); "Arm: Gyros inconsistent"; origin set ~21 s; STABILIZE arms ~23 s;
    # GUIDED: "Need Position Estimate" until "EKF3 IMU0 is using GPS" ~41 s.
    v = make_vehicle(ready_s=10.0, gps_fix_s=3.8)
    assert v.arm() == (False, "Arm: System not initialised")           # STABILIZE
    assert v.set_mode(vh.GUIDED) == (True, None)          # disarmed: any mode may be set
    run_s(v, 1.0)
    assert v.mode == vh.STABILIZE                         # reverted at "ArduPilot Ready"
    assert v.set_mode(vh.GUIDED) == (True, None)
    run_s(v, 2.0)
    assert v.arm() == (False, "Arm: Gyros inconsistent")
    run_s(v, 1.0)
    assert v.arm() == (False, "Arm: AHRS: waiting for home")
    run_s(v, 1.0)
    assert v.home_set and not v.ekf_ready
    assert "EKF3 IMU0 origin set" in [t for _, t in v.statustexts]
    run_s(v, 1.0)                                         # past 0.55 R: STABILIZE could arm
    assert v.arm() == (False, "Arm: Need Position Estimate")
    run_s(v, 4.1)
    assert v.ekf_ready and "EKF3 IMU0 is using GPS" in [t for _, t in v.statustexts]
    assert v.arm() == (True, None) and v.statustexts[-1] == (vh.SEV_INFO, "Arming motors")
    assert v.takeoff(10.0) == (True, None)


def test_failing_prearm_checks_are_reported_every_30_s_while_disarmed() -> None:
    v = make_vehicle(ready_s=200.0, gps_fix_s=76.0)
    v.set_mode(vh.GUIDED)
    run_s(v, 29.9)
    assert not any(t.startswith("PreArm:") for _, t in v.statustexts)
    run_s(v, 0.2)
    assert v.statustexts[-1] == (vh.SEV_CRITICAL, "PreArm: Accels inconsistent")
    run_s(v, 30.0)
    assert v.statustexts[-1] == (vh.SEV_CRITICAL, "PreArm: Gyros inconsistent")


def test_stabilize_arms_without_position_but_guided_needs_it_once_armed() -> None:
    v = make_vehicle(ready_s=10.0, gps_fix_s=3.8)
    run_s(v, 5.0)
    assert v.arm() == (False, "Arm: AHRS: EKF3 not ready")
    run_s(v, 0.6)
    assert v.mode == vh.STABILIZE and v.arm() == (True, None)           # ~0.55 ready_s
    assert v.set_mode(vh.GUIDED) == (False, "Mode change to GUIDED failed: requires position")
    run_s(v, 4.5)
    assert v.set_mode(vh.GUIDED) == (True, None)


@pytest.mark.parametrize("mode", [vh.BRAKE, vh.LAND, vh.RTL])
def test_modes_arducopter_refuses_to_arm_in(mode: int) -> None:
    v = make_vehicle()
    run_s(v, v.cfg.ready_s + 0.1)
    assert v.set_mode(mode)[0]
    ok, why = v.arm()
    assert not ok and why == f"Arm: {vh.MODE_NAMES[mode]} mode not armable"


def test_takeoff_needs_guided_and_armed_and_climbs_at_wpnav_speed_up() -> None:
    v = make_vehicle()
    run_s(v, v.cfg.ready_s + 0.1)
    assert not v.takeoff(10.0)[0]                        # STABILIZE, disarmed
    v.set_mode(vh.GUIDED)
    assert not v.takeoff(10.0)[0]                        # disarmed
    v.arm()
    assert v.takeoff(10.0)[0]
    t0, max_climb, t_95 = v.t_s, 0.0, None
    while v.t_s - t0 < 20.0:
        v.step()
        max_climb = max(max_climb, -v.vd)
        if t_95 is None and -v.pd >= 9.5:
            t_95 = v.t_s - t0
    assert max_climb <= 2.5 * 1.05                       # WPNAV_SPEED_UP 250 cm/s
    assert t_95 is not None and 6.0 < t_95 < 12.0        # real SITL: about 9.5 s for 10 m
    assert v.landed_state == 2 and not v.takeoff(20.0)[0]   # refused while flying


def test_position_velocity_target_velocity_is_feed_forward() -> None:
    # Facts: holding vel=(2,1,0) at a fixed target settled about 2.5 m past it.
    v = airborne()
    for _ in range(600):                                 # 30 s of 20 Hz re-sends (MAVSDK)
        v.set_guided_target(0x9C0, (0.0, 0.0, -10.0), (2.0, 1.0, 0.0), None, 0.0, None)
        run_s(v, 0.05)
    offset = math.hypot(v.pn, v.pe)
    assert 2.0 < offset < 3.2
    assert math.atan2(v.pe, v.pn) == pytest.approx(math.atan2(1.0, 2.0), abs=0.05)
    assert math.hypot(v.vn, v.ve) < 0.05


def test_position_velocity_target_with_matching_velocity_tracks_a_ramp() -> None:
    v = airborne()
    speed = 2.0
    for k in range(400):                                 # 20 s ramp east at 2 m/s
        t = (k + 1) * 0.05
        v.set_guided_target(0x9C0, (0.0, speed * t, -10.0), (0.0, speed, 0.0), None, 0.0, None)
        run_s(v, 0.05)
    assert v.pe == pytest.approx(speed * 20.0, abs=0.5)
    assert v.ve == pytest.approx(speed, abs=0.1)


def _worst_lag_on_an_accelerating_plan_m(with_accel: bool) -> float:
    v = airborne()
    accel, dt = 2.0, 0.05
    worst = 0.0
    for k in range(50):                                  # 2.5 s at 2 m/s² east, from rest
        t = (k + 1) * dt
        pos, vel = (0.0, 0.5 * accel * t * t, -10.0), (0.0, accel * t, 0.0)
        if with_accel:
            v.set_guided_target(0x800, pos, vel, (0.0, accel, 0.0), 0.0, None)
        else:
            v.set_guided_target(0x9C0, pos, vel, None, 0.0, None)
        run_s(v, dt)
        worst = max(worst, math.hypot(v.pn - pos[0], v.pe - pos[1]))
    return worst


def test_position_velocity_acceleration_target_follows_an_accelerating_plan() -> None:
    """MAVSDK's pos-vel-accel setpoint (type_mask 0x800) gives AC_PosControl the acceleration
    as feed-forward; without it the shaper builds the acceleration from a velocity lag, and the
    vehicle falls behind a plan that accelerates at 2 m/s² (what is left with it: the jerk
    limit PSC_JERK_XY ramping the acceleration up, and the attitude lag)."""
    with_ff, without = _worst_lag_on_an_accelerating_plan_m(True), _worst_lag_on_an_accelerating_plan_m(False)
    assert with_ff < 0.4 and without > 0.6 and with_ff < 0.5 * without, (with_ff, without)


def test_position_target_respects_wpnav_speed_and_holds() -> None:
    v = airborne()
    v.params.set("WPNAV_SPEED", 300)
    v.set_guided_target(0xDF8, (60.0, 0.0, -10.0), None, None, None, None)
    max_speed = 0.0
    for _ in range(int(40 / v.cfg.dt_s)):
        v.step()
        max_speed = max(max_speed, math.hypot(v.vn, v.ve))
    assert max_speed <= 3.0 * 1.03
    assert v.pn == pytest.approx(60.0, abs=0.05) and v.pd == pytest.approx(-10.0, abs=0.05)
    run_s(v, 10.0)                                       # position targets never time out
    assert v.pn == pytest.approx(60.0, abs=0.05)


def test_velocity_target_times_out_after_guid_timeout() -> None:
    v = airborne()
    v.set_guided_target(0xDC7, None, (3.0, 0.0, 0.0), None, None, None)
    run_s(v, 2.9)
    assert v.vn == pytest.approx(3.0, abs=0.2)           # still going just before 3 s
    run_s(v, 6.0)
    assert abs(v.vn) < 0.05                              # stopped after GUID_TIMEOUT
    x_stop = v.pn
    run_s(v, 3.0)
    assert v.pn == pytest.approx(x_stop, abs=0.05)       # and holds there
    v.params.set("GUID_TIMEOUT", 1.0)
    v.set_guided_target(0xDC7, None, (3.0, 0.0, 0.0), None, None, None)
    run_s(v, 2.0)
    assert v.vn < 2.5                                    # a shorter timeout brakes sooner


def test_acceleration_target_accelerates_then_times_out() -> None:
    v = airborne()
    v.set_guided_target(0xC3F, None, None, (1.0, 0.0, 0.0), None, None)
    run_s(v, 2.0)
    assert 1.0 < v.vn < 2.5
    run_s(v, 8.0)
    assert abs(v.vn) < 0.05


def test_invalid_type_mask_stops_and_yaw_is_applied() -> None:
    v = airborne()
    v.set_guided_target(0x9C0, (10.0, 0.0, -10.0), (0.0, 0.0, 0.0), None, math.radians(90), None)
    run_s(v, 10.0)
    assert v.yaw == pytest.approx(math.pi / 2, abs=0.01)
    v.set_guided_target(0xDC7, None, (3.0, 0.0, 0.0), None, None, None)
    run_s(v, 1.0)
    v.set_guided_target(0xFFF, None, None, None, None, None)   # nothing usable: stop
    run_s(v, 5.0)
    assert abs(v.vn) < 0.05 and v.sub == vh.SUB_POS


def test_targets_ignored_while_landed_and_auto_disarm_after_disarm_delay() -> None:
    v = make_vehicle()
    run_s(v, v.cfg.ready_s + 0.1)
    v.set_mode(vh.GUIDED)
    v.arm()
    # Facts: setpoints streaming before/at takeoff keep the copter on the ground.
    v.takeoff(10.0)
    for _ in range(40):
        v.set_guided_target(0x9C0, (5.0, 0.0, -10.0), (0.0, 0.0, 0.0), None, 0.0, None)
        run_s(v, 0.05)
    assert v.pd == 0.0 and v.land_complete and v.armed
    run_s(v, 8.5)                                        # 10.5 s after arming
    assert not v.armed and v.pn == 0.0


def test_land_disarms_on_touchdown() -> None:
    v = airborne(5.0)
    assert v.set_mode(vh.LAND)[0]
    assert v.landed_state == 4
    for _ in range(int(30 / v.cfg.dt_s)):
        v.step()
        assert v.vd <= 0.5 * 1.05 or not v.armed          # LAND_SPEED below LAND_ALT_LOW
        if not v.armed:
            break
    assert not v.armed and v.pd == 0.0 and v.landed_state == 1


def test_rtl_climbs_returns_home_and_lands() -> None:
    v = airborne(5.0)
    v.set_guided_target(0xDF8, (30.0, 20.0, -5.0), None, None, None, None)
    run_s(v, 20.0)
    assert v.set_mode(vh.RTL)[0]
    min_d = 0.0
    for _ in range(int(90 / v.cfg.dt_s)):
        v.step()
        min_d = min(min_d, v.pd)
        if not v.armed:
            break
    assert min_d == pytest.approx(-15.0, abs=0.3)        # RTL_ALT 1500 cm
    assert not v.armed and math.hypot(v.pn, v.pe) < 0.5


def test_wind_is_rejected_by_the_velocity_integrator() -> None:
    v = airborne(wind_mps=5.0, wind_from_deg=270.0)      # from the west: pushes east
    run_s(v, 20.0)
    assert math.hypot(v.pn, v.pe) < 0.3
    assert v.roll < -0.01                                # leaning west, into the wind


def test_gps_noise_is_seeded_and_bounded() -> None:
    def trace(seed: int) -> list[tuple[float, float, float]]:
        v = airborne(gps_noise_m=0.5, seed=seed)
        return [v.est_pos_ned_m for _ in range(3) if run_s(v, 1.0) is None]

    a, b, c = trace(1), trace(1), trace(2)
    assert a == b and a != c
    assert all(abs(x) < 3.0 for p in a for x in p[:2])


def test_battery_drains_faster_in_flight() -> None:
    v = make_vehicle()
    run_s(v, 10.0)
    idle = v.batt_used_mah
    v2 = airborne()
    used = v2.batt_used_mah
    run_s(v2, 60.0)
    assert (v2.batt_used_mah - used) / 60.0 > 10 * idle / 10.0
    assert v2.batt_voltage_v < 12.6 and v2.battery_remaining_pct < 100


def test_defaults_file_applies_known_params_and_names_bad_lines(tmp_path: Path) -> None:
    f = tmp_path / "copter.parm"
    f.write_text("# comment\nWPNAV_SPEED 500\nFRAME_CLASS,1\nNOT_A_PARAM 3\nANGLE_MAX 2500.7\n")
    ps = ParamStore()
    assert ps.load_defaults_file(f) == ["NOT_A_PARAM"]
    assert ps.get("WPNAV_SPEED") == 500.0 and ps.get("ANGLE_MAX") == 2501.0   # INT16 cast
    assert ps.get("NOT_A_PARAM") == 3.0                  # kept, so reads of it still answer
    f.write_text("WPNAV_SPEED fast\n")
    with pytest.raises(ValueError, match=r"copter.parm:1"):
        ps.load_defaults_file(f)


# ============================================================== subprocess helpers
def _free(port: int) -> bool:
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)   # as the simulator binds
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


#: Run each process test on a single-vehicle simulator and on a multi-vehicle one.
PACKED = pytest.mark.parametrize("packed", [False, True], ids=["single", "packed"])
HOME = "47.397742,8.545594,488,0"


def companions(instance: int) -> list[int]:
    """Instances of the two other vehicles a packed test process serves beside ``instance``."""
    return [380 + 2 * (instance - 40), 381 + 2 * (instance - 40)]


def packed_argv(instance: int, extra: tuple[str, ...], folder: Path) -> list[str]:
    """``--fleet`` command line: the vehicle under test (instance, ``--sysid`` from ``extra``)
    plus two idle companions, stepped by the vectorised physics."""
    extra = list(extra)
    sysid = None
    if "--sysid" in extra:
        k = extra.index("--sysid")
        sysid = int(extra[k + 1])
        del extra[k:k + 2]
    others = companions(instance)
    vehicles = [{"instance": instance, "sysid": sysid or 1, "home": HOME}]
    vehicles += [{"instance": i, "sysid": 100 + n, "home": f"47.3978,8.5457{n},488,0"}
                 for n, i in enumerate(others)]
    path = folder / f"fleet-{instance}.json"
    path.write_text(json.dumps({"vehicles": vehicles}))
    return ["--fleet", str(path), "--physics", "vector", *extra]


@contextmanager
def simulator(instance: int, *extra: str, speedup: float = 10.0, packed: bool = False):
    """Run ``python -m sitl.builtin`` and wait for its READY line; yields (proc, port).

    ``packed``: one multi-vehicle process (``--fleet``) serving this vehicle and two others.
    """
    import tempfile

    port = serial0_port(instance)
    ports = [port] + ([serial0_port(i) for i in companions(instance)] if packed else [])
    deadline = time.monotonic() + 30.0  # another run of these tests may still hold it briefly
    while not all(_free(p) for p in ports) and time.monotonic() < deadline:
        time.sleep(0.2)
    if not all(_free(p) for p in ports):  # a simulator left running is a failure, not a skip
        pytest.fail(f"TCP ports {ports} (instance {instance}) still in use after 30 s")
    folder = Path(tempfile.mkdtemp(prefix="sim-fleet-"))
    args = (packed_argv(instance, extra, folder) if packed
            else ["--instance", str(instance), "--home", HOME, *extra])
    proc = subprocess.Popen(
        [sys.executable, "-m", "sitl.builtin", "--speedup", str(speedup), *args],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        for line in proc.stdout:
            if line.startswith(READY_PREFIX) and f"port={port}" in line:
                break
        else:
            pytest.fail(f"simulator exited: {proc.wait()} {proc.stderr.read()}")
        yield proc, port
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(5)
            except subprocess.TimeoutExpired:
                proc.kill()
        proc.stdout.close()
        proc.stderr.close()
        shutil.rmtree(folder, ignore_errors=True)


class Link:
    """A pymavlink GCS link (sysid 255, compid 190) to one simulator."""

    def __init__(self, port: int) -> None:
        self.m = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255,
                                            source_component=190)
        hb = self.m.wait_heartbeat(timeout=5)
        assert hb is not None
        self.hb = hb
        self.sysid = hb.get_srcSystem()
        self.texts: list[str] = []

    def close(self) -> None:
        self.m.close()

    def recv(self, types: str | list[str] | None = None, timeout: float = 3.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            msg = self.m.recv_match(blocking=True, timeout=0.1)
            if msg is None:
                continue
            if msg.get_type() == "STATUSTEXT":
                self.texts.append(msg.text)
            if types is None or msg.get_type() in ([types] if isinstance(types, str) else types):
                return msg
        return None

    def wait(self, mtype: str, cond, timeout: float = 10.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            msg = self.recv(mtype, timeout=deadline - time.monotonic())
            if msg is not None and cond(msg):
                return msg
        return None

    def cmd(self, command: int, *params: float, timeout: float = 3.0) -> int | None:
        p = list(params) + [0.0] * (7 - len(params))
        self.m.mav.command_long_send(self.sysid, 1, command, 0, *p)
        ack = self.wait("COMMAND_ACK", lambda a: a.command == command, timeout)
        return None if ack is None else ack.result

    def interval(self, msgid: int, hz: float) -> None:
        assert self.cmd(511, msgid, 1e6 / hz) == mavlink.MAV_RESULT_ACCEPTED

    def target_local(self, frame: int, mask: int, pos=(0, 0, 0), vel=(0, 0, 0), acc=(0, 0, 0),
                     yaw: float = 0.0) -> None:
        self.m.mav.set_position_target_local_ned_send(0, self.sysid, 0, frame, mask, *pos, *vel,
                                                      *acc, yaw, 0.0)

    def local(self, timeout: float = 3.0):
        """The newest LOCAL_POSITION_NED (drains what is already queued)."""
        newest = None
        while (msg := self.m.recv_match(blocking=False)) is not None:
            if msg.get_type() == "LOCAL_POSITION_NED":
                newest = msg
            elif msg.get_type() == "STATUSTEXT":
                self.texts.append(msg.text)
        return newest or self.recv("LOCAL_POSITION_NED", timeout)

    def near(self, n: float, e: float, d: float, tol: float = 0.3, timeout: float = 10.0):
        return self.wait("LOCAL_POSITION_NED",
                         lambda p: math.dist((p.x, p.y, p.z), (n, e, d)) < tol, timeout)


# ============================================================== pymavlink against the process
@PACKED
def test_mavlink_session_like_arducopter(packed: bool) -> None:
    # speedup 20 with a boot twice as long in simulated time (--ready-s 60): the boot's events
    # at the same wall times as at speedup 10 with --ready-s 30 (the fresh link's quiet window
    # and the pre-arm refusal come before the GPS fix, 0.38 x ready-s), the flight in half the
    # wall time; the asserted figures are on the vehicle's clock and came out the same as at 10
    # (GLOBAL_POSITION_INT gaps 190-210 ms, top speed 2.94 m/s, yaw 0.02-0.06 rad off, 3.8-3.9 s
    # to stop after the last velocity setpoint, 5.2-5.4 m on, BRAKE drift 0.031 m; 6.2-6.4 s a
    # run where speedup 10 took 9.2 s)
    with simulator(40, "--ready-s", "60", "--sysid", "7", packed=packed, speedup=20.0) as (proc, port):
        link = Link(port)
        hb = link.hb
        assert (link.sysid, hb.get_srcComponent()) == (7, 1)
        assert (hb.type, hb.autopilot) == (mavlink.MAV_TYPE_QUADROTOR,
                                           mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)
        assert hb.custom_mode == vh.STABILIZE and hb.base_mode & 1 and not hb.base_mode & 128
        assert hb.system_status == mavlink.MAV_STATE_BOOT and hb.base_mode == 89   # as SITL
        assert link.wait("HEARTBEAT", lambda h: h.system_status == mavlink.MAV_STATE_STANDBY, 3)

        # A fresh link gets only HEARTBEAT and STATUSTEXT (and TIMESYNC every 10 s, as SITL).
        seen = set()
        t_end = time.monotonic() + 0.6
        while time.monotonic() < t_end:
            msg = link.recv(timeout=0.1)
            if msg is not None:
                seen.add(msg.get_type())
        assert seen <= {"HEARTBEAT", "STATUSTEXT", "TIMESYNC"} and "HEARTBEAT" in seen

        # Pre-arm fails until the position estimate is ready.
        assert link.cmd(176, 1, vh.GUIDED) == mavlink.MAV_RESULT_ACCEPTED   # disarmed: allowed
        assert link.cmd(400, 1) == mavlink.MAV_RESULT_FAILED
        assert link.wait("STATUSTEXT", lambda s: s.text.startswith("Arm: "), 2) is not None
        assert link.cmd(31000) == mavlink.MAV_RESULT_UNSUPPORTED

        # Intervals are in simulated time (speedup 20: 5 Hz sim = 100 Hz wall).
        link.interval(mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 5.0)
        stamps = [link.recv("GLOBAL_POSITION_INT").time_boot_ms for _ in range(11)]
        gaps = [b - a for a, b in zip(stamps, stamps[1:])]
        assert sum(gaps) / len(gaps) == pytest.approx(200, rel=0.1), gaps
        assert all(50 <= g <= 400 for g in gaps), gaps
        assert link.cmd(511, 9999, 1e5) == mavlink.MAV_RESULT_DENIED   # no such message

        # Parameters.
        link.m.mav.param_request_read_send(link.sysid, 1, b"WPNAV_SPEED", -1)
        pv = link.wait("PARAM_VALUE", lambda p: p.param_id == "WPNAV_SPEED", 3)
        assert pv.param_value == 1000.0 and pv.param_type == mavlink.MAV_PARAM_TYPE_REAL32
        link.m.mav.param_set_send(link.sysid, 1, b"GUID_TIMEOUT", 2.0,
                                  mavlink.MAV_PARAM_TYPE_REAL32)
        pv = link.wait("PARAM_VALUE", lambda p: p.param_id == "GUID_TIMEOUT", 3)
        assert pv.param_value == 2.0
        link.m.mav.param_request_read_send(link.sysid, 1, b"MAV_SYSID", -1)
        assert link.wait("PARAM_VALUE", lambda p: p.param_id == "MAV_SYSID", 3).param_value == 7
        link.m.mav.param_request_list_send(link.sysid, 1)
        first = link.wait("PARAM_VALUE", lambda p: True, 3)
        names = {first.param_id}
        while len(names) < first.param_count:
            names.add(link.recv("PARAM_VALUE", 2).param_id)
        assert {"PSC_POSXY_P", "WPNAV_ACCEL", "DISARM_DELAY", "MAV1_EXT_STAT"} <= names
        link.m.mav.mission_request_list_send(link.sysid, 1)
        assert link.recv("MISSION_COUNT").count == 0

        # Wait for the estimate (SYS_STATUS pre-arm bit, as MAVSDK's is_armable).
        link.interval(mavlink.MAVLINK_MSG_ID_SYS_STATUS, 5.0)
        prearm = mavlink.MAV_SYS_STATUS_PREARM_CHECK
        st = link.wait("SYS_STATUS", lambda s: s.onboard_control_sensors_health & prearm, 8)
        assert st is not None and st.onboard_control_sensors_health & 0x27 == 0x27
        link.interval(mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT, 5.0)
        ekf_ok = link.wait("EKF_STATUS_REPORT",
                           lambda e: e.flags & 0x10 and not e.flags & 0x80, 4)
        assert ekf_ok is not None and any("EKF3 IMU0 is using GPS" in t for t in link.texts)
        link.m.mav.command_long_send(link.sysid, 1, 512, 0, 242, 0, 0, 0, 0, 0, 0)
        home = link.recv("HOME_POSITION")
        assert (home.latitude, home.longitude, home.altitude) == (473977420, 85455940, 488000)
        link.m.mav.command_long_send(link.sysid, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0)
        ver = link.recv("AUTOPILOT_VERSION")
        caps = mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | \
            mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED | \
            mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
        assert ver.capabilities & caps == caps and ver.flight_sw_version >> 24 == 4

        # Arm and take off (GUIDED only), POSITION_TARGET_LOCAL_NED feedback.
        link.interval(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 10.0)
        link.interval(mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 2.0)
        link.interval(mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED, 2.0)
        assert link.cmd(22, 0, 0, 0, 0, 0, 0, 10) == mavlink.MAV_RESULT_FAILED   # not armed
        assert link.cmd(176, 1, vh.GUIDED) == mavlink.MAV_RESULT_ACCEPTED
        assert link.cmd(400, 1) == mavlink.MAV_RESULT_ACCEPTED
        assert link.wait("HEARTBEAT", lambda h: h.base_mode & 128, 3).custom_mode == vh.GUIDED
        assert link.cmd(22, 0, 0, 0, 0, 0, 0, 10) == mavlink.MAV_RESULT_ACCEPTED
        assert link.near(0, 0, -10, tol=0.1, timeout=5) is not None
        assert link.wait("EXTENDED_SYS_STATE", lambda s: s.landed_state == 2, 2) is not None

        # Each type_mask kind in LOCAL_NED; feedback target equals what was sent.
        assert link.cmd(178, 1, 3.0) == mavlink.MAV_RESULT_ACCEPTED    # DO_CHANGE_SPEED 3 m/s
        assert link.cmd(178, 1, -1.0) == mavlink.MAV_RESULT_DENIED
        link.target_local(1, 0xDF8, pos=(10, 5, -10))                   # position only
        speeds: list[float] = []
        assert link.wait("LOCAL_POSITION_NED", lambda p: speeds.append(math.hypot(p.vx, p.vy))
                         or math.dist((p.x, p.y, p.z), (10, 5, -10)) < 0.1, 8) is not None
        assert 2.8 < max(speeds) <= 3.0 * 1.03
        tgt = link.recv("POSITION_TARGET_LOCAL_NED")
        assert (tgt.x, tgt.y, tgt.z, tgt.type_mask & 0x1FF) == (10, 5, -10, 0x1F8)
        link.target_local(7, 0xDF8, pos=(0, -5, 0))                     # LOCAL_OFFSET_NED
        assert link.near(10, 0, -10, tol=0.15, timeout=6) is not None
        # Yaw was ignored, so the copter turned to face its travel (WP_YAW_BEHAVIOR 2): west.
        link.interval(mavlink.MAVLINK_MSG_ID_ATTITUDE, 5.0)
        yaw = link.recv("ATTITUDE").yaw
        assert yaw == pytest.approx(-math.pi / 2, abs=0.2)
        link.target_local(9, 0x9F8, pos=(5, 0, 0), yaw=0.0)             # BODY_OFFSET: 5 m ahead
        assert link.near(10 + 5 * math.cos(yaw), 5 * math.sin(yaw), -10, 0.15, 6) is not None
        link.target_local(1, 0x9C0, pos=(15, 0, -10), vel=(0, 0, 0))    # pos+vel
        # Velocity only, streamed for 3 s of simulated time. Counted on the vehicle's clock, not
        # the wall's: a loaded machine slows the simulator (it drops lag beyond 0.25 s wall).
        last = link.local()
        first_ms = last.time_boot_ms
        while last.time_boot_ms < first_ms + 3000:
            link.target_local(1, 0xDC7, vel=(0, 2, 0))
            last = link.recv("LOCAL_POSITION_NED")
            assert last is not None
        assert last.vy == pytest.approx(2.0, abs=0.1)
        later = link.wait("LOCAL_POSITION_NED", lambda p: p.time_boot_ms > last.time_boot_ms + 1500)
        assert later.vy > 1.8                                           # still going: timeout 2 s
        stopped = link.wait("LOCAL_POSITION_NED", lambda p: abs(p.vy) < 0.05, 6)
        assert stopped is not None
        assert 2000 < stopped.time_boot_ms - last.time_boot_ms < 7000
        assert stopped.y - last.y > 2.0 * 2 - 0.5
        link.target_local(1, 0x5FF & ~0x1C0 | 0x200, acc=(3, 0, 0))    # force + accel: refused
        after = link.local()
        assert abs(after.vx) < 0.05

        # SET_POSITION_TARGET_GLOBAL_INT (relative altitude).
        lat, lon = home.latitude / 1e7, home.longitude / 1e7
        link.m.mav.set_position_target_global_int_send(
            0, link.sysid, 1, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0xDF8,
            int(round((lat + 20 / vh.M_PER_DEG) * 1e7)), int(round(lon * 1e7)), 8.0,
            0, 0, 0, 0, 0, 0, 0, 0)
        assert link.near(20, 0, -8, tol=0.2, timeout=8) is not None

        # Targets outside GUIDED are ignored silently.
        assert link.cmd(176, 1, vh.BRAKE) == mavlink.MAV_RESULT_ACCEPTED
        braked = link.local()
        held = link.wait("LOCAL_POSITION_NED", lambda p: p.time_boot_ms > braked.time_boot_ms + 3000)
        link.target_local(1, 0xDF8, pos=(0, 0, -10))
        now = link.wait("LOCAL_POSITION_NED", lambda p: p.time_boot_ms > held.time_boot_ms + 3000)
        assert math.dist((held.x, held.y, held.z), (now.x, now.y, now.z)) < 0.05

        # LAND: descends, disarms on touchdown; then BRAKE is not armable.
        assert link.cmd(21) == mavlink.MAV_RESULT_ACCEPTED
        assert link.wait("HEARTBEAT", lambda h: not h.base_mode & 128, 8) is not None
        assert link.wait("EXTENDED_SYS_STATE", lambda s: s.landed_state == 1, 2) is not None
        assert link.cmd(176, 1, vh.BRAKE) == mavlink.MAV_RESULT_ACCEPTED
        assert link.cmd(400, 1) == mavlink.MAV_RESULT_FAILED
        assert link.wait("STATUSTEXT", lambda s: s.text == "Arm: BRAKE mode not armable", 2)
        link.close()


@PACKED
def test_intervals_persist_across_reconnect_and_sigterm_exits_cleanly(packed: bool) -> None:
    with simulator(41, packed=packed) as (proc, port):
        link = Link(port)
        link.interval(mavlink.MAVLINK_MSG_ID_ATTITUDE, 10.0)
        link.m.mav.param_set_send(link.sysid, 1, b"MAV1_EXTRA2", 4.0, mavlink.MAV_PARAM_TYPE_INT16)
        assert link.recv("ATTITUDE") is not None and link.recv("VFR_HUD") is not None
        link.close()
        time.sleep(0.2)
        link = Link(port)                                 # new client, nothing requested
        assert link.recv("ATTITUDE") is not None and link.recv("VFR_HUD") is not None
        link.m.mav.request_data_stream_send(link.sysid, 1, mavlink.MAV_DATA_STREAM_POSITION,
                                            4, 1)
        assert link.recv("GLOBAL_POSITION_INT") is not None
        link.close()
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(3) == 0 and time.monotonic() - t0 < 2.0
        assert _free(port)


def test_streams_whose_intervals_divide_each_other_fall_due_together_at_their_rates() -> None:
    """10, 5 and 2 Hz streams requested at different moments leave at the same simulated
    instants (one send per link and tick, not one per message) and keep their rates."""
    with simulator(42, speedup=5.0) as (proc, port):
        link = Link(port)
        link.interval(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 10.0)
        link.recv("LOCAL_POSITION_NED")
        link.interval(mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 5.0)
        link.recv("LOCAL_POSITION_NED")
        link.interval(mavlink.MAVLINK_MSG_ID_ATTITUDE, 2.0)
        stamps: dict[str, list[int]] = {"LOCAL_POSITION_NED": [], "GLOBAL_POSITION_INT": [], "ATTITUDE": []}
        link.recv("ATTITUDE")  # the request's own first message, sent when it was accepted
        while len(stamps["ATTITUDE"]) < 8:
            msg = link.recv(list(stamps))
            assert msg is not None
            stamps[msg.get_type()].append(msg.time_boot_ms)
        link.close()
    local, glob, att = (np.array(stamps[k]) for k in ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "ATTITUDE"))
    span_s = (att[-1] - att[0]) / 1000.0
    assert np.median(np.diff(local)) == pytest.approx(100, abs=3)
    assert np.median(np.diff(glob)) == pytest.approx(200, abs=3)
    assert np.median(np.diff(att)) == pytest.approx(500, abs=3)
    inside = (local >= att[0]) & (local <= att[-1])
    assert inside.sum() == pytest.approx(10 * span_s + 1, abs=3)  # a loaded machine may skip a slot
    # every slower message goes out at the same instant as one of the 10 Hz stream's
    for slower in (glob[(glob >= local[0]) & (glob <= local[-1])], att):
        gaps = np.min(np.abs(slower[:, None] - local[None, :]), axis=1)
        assert gaps.max() <= 3, gaps


def test_bad_options_and_busy_port_exit_2_with_one_line() -> None:
    def run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "sitl.builtin", *args], cwd=REPO,
                              capture_output=True, text=True, timeout=20)

    r = run("--instance", "42", "--sysid", "300")
    assert r.returncode == 2 and "sysid 300" in r.stderr and "Traceback" not in r.stderr
    r = run("--instance", "42", "--bind", "0.0.0.0")
    assert r.returncode == 2 and "not loopback" in r.stderr
    with socket.socket() as blocker:
        blocker.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        blocker.bind(("127.0.0.1", serial0_port(42)))
        blocker.listen(1)
        r = run("--instance", "42")
    assert r.returncode == 2 and str(serial0_port(42)) in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_simulator_exits_when_its_parent_dies() -> None:
    launcher = ("import subprocess, sys, time\n"
                "p = subprocess.Popen([sys.executable, '-m', 'sitl.builtin', '--instance', '43'],"
                " stdout=subprocess.PIPE, text=True)\n"
                "print(p.pid, flush=True)\n"
                "sys.stdout.write(p.stdout.readline()); sys.stdout.flush()\n"
                "time.sleep(60)\n")
    parent = subprocess.Popen([sys.executable, "-c", launcher], cwd=REPO,
                              stdout=subprocess.PIPE, text=True)
    try:
        child = int(parent.stdout.readline())
        assert "SERIAL0" in parent.stdout.readline()
        parent.kill()
        parent.wait(5)
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:
            try:
                os.kill(child, 0)
            except ProcessLookupError:
                break
            try:   # reap if it became our zombie (it is the launcher's child, normally not)
                os.waitpid(child, os.WNOHANG)
            except ChildProcessError:
                pass
            time.sleep(0.05)
        else:
            os.kill(child, signal.SIGKILL)
            pytest.fail("simulator outlived its parent")
    finally:
        parent.kill()
        parent.stdout.close()


def test_packed_bad_fleet_and_busy_port_exit_2_with_one_line(tmp_path: Path) -> None:
    def run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "sitl.builtin", *args], cwd=REPO,
                              capture_output=True, text=True, timeout=20)

    def fleet(*vehicles: dict) -> str:
        path = tmp_path / "fleet.json"
        path.write_text(json.dumps({"vehicles": list(vehicles)}))
        return str(path)

    r = run("--fleet", fleet({"instance": 392, "sysid": 300}))
    assert r.returncode == 2 and "sysid 300" in r.stderr and "Traceback" not in r.stderr
    r = run("--fleet", fleet({"instance": 392, "sysid": 1}, {"instance": 392, "sysid": 2}))
    assert r.returncode == 2 and "the same instance" in r.stderr
    r = run("--fleet", fleet({"instance": 392}), "--instance", "3")
    assert r.returncode == 2 and "--instance" in r.stderr
    r = run("--fleet", str(tmp_path / "missing.json"))
    assert r.returncode == 2 and "missing.json" in r.stderr
    with socket.socket() as blocker:
        blocker.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        blocker.bind(("127.0.0.1", serial0_port(394)))
        blocker.listen(1)
        r = run("--fleet", fleet(*({"instance": i, "sysid": i - 391} for i in (392, 393, 394))))
    assert r.returncode == 2 and str(serial0_port(394)) in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert _free(serial0_port(392)) and _free(serial0_port(393))   # nothing left bound


def test_packed_simulator_exits_when_its_parent_dies(tmp_path: Path) -> None:
    path = tmp_path / "fleet.json"
    path.write_text(json.dumps({"vehicles": [{"instance": 395, "sysid": 1}, {"instance": 396, "sysid": 2}]}))
    launcher = ("import subprocess, sys, time\n"
                f"p = subprocess.Popen([sys.executable, '-m', 'sitl.builtin', '--fleet', {str(path)!r}],"
                " stdout=subprocess.PIPE, text=True)\n"
                "print(p.pid, flush=True)\n"
                "sys.stdout.write(p.stdout.readline()); sys.stdout.flush()\n"
                "time.sleep(60)\n")
    parent = subprocess.Popen([sys.executable, "-c", launcher], cwd=REPO,
                              stdout=subprocess.PIPE, text=True)
    try:
        child = int(parent.stdout.readline())
        assert "SERIAL0" in parent.stdout.readline()
        parent.kill()
        parent.wait(5)
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:
            try:
                os.kill(child, 0)
            except ProcessLookupError:
                break
            try:
                os.waitpid(child, os.WNOHANG)
            except ChildProcessError:
                pass
            time.sleep(0.05)
        else:
            os.kill(child, signal.SIGKILL)
            pytest.fail("multi-vehicle simulator outlived its parent")
    finally:
        parent.kill()
        parent.stdout.close()


# ============================================================== MAVSDK (mavsdk.asyncio)
@PACKED
def test_mavsdk_connect_health_arm_takeoff_offboard_land(packed: bool) -> None:
    import mavsdk.asyncio as mavsdk_asyncio
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync, PositionNedYaw, VelocityNedYaw
    from mavsdk.asyncio.plugins.param import ParamAsync
    from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync

    async def flight(port: int) -> dict:
        out: dict = {}
        drone = mavsdk_asyncio.Mavsdk(mavsdk_asyncio.Configuration.create_with_component_type(
            mavsdk_asyncio.ComponentType.GROUND_STATION))
        try:
            await drone.add_any_connection(f"tcpout://127.0.0.1:{port}")
            system = await drone.first_autopilot(10.0)
            assert system is not None
            tel, act = TelemetryAsync(system), ActionAsync(system)
            off, par = OffboardAsync(system), ParamAsync(system)
            await tel.set_rate_health(2.0)                   # SYS_STATUS → is_armable etc.
            await tel.set_rate_position(10.0)
            await tel.set_rate_position_velocity_ned(10.0)
            await tel.set_rate_landed_state(2.0)
            out["wpnav"] = await par.get_param_float("WPNAV_SPEED")

            async def healthy():
                async for h in tel.subscribe_health():
                    if h.is_armable and h.is_global_position_ok and h.is_home_position_ok \
                            and h.is_local_position_ok and h.is_gyrometer_calibration_ok:
                        return h
            out["health"] = await asyncio.wait_for(healthy(), 10)
            await act.arm()
            await act.set_takeoff_altitude(5.0)
            await act.takeoff()

            async def reach(n: float, e: float, d: float, tol: float):
                async for pv in tel.subscribe_position_velocity_ned():
                    p = pv.position
                    if math.dist((p.north_m, p.east_m, p.down_m), (n, e, d)) < tol:
                        return p
            await asyncio.wait_for(reach(0, 0, -5, 0.3), 10)
            await off.set_position_velocity_ned(PositionNedYaw(10, -5, -6, 0),
                                                VelocityNedYaw(0, 0, 0, 0))
            await off.start()
            out["end"] = await asyncio.wait_for(reach(10, -5, -6, 0.05), 10)
            async for mode in tel.subscribe_flight_mode():
                out["mode"] = mode
                break
            await off.stop()
            await act.land()

            async def disarmed():
                async for armed in tel.subscribe_armed():
                    if not armed:
                        return True
            out["disarmed"] = await asyncio.wait_for(disarmed(), 15)
        finally:
            drone.destroy()
        return out

    with simulator(44, packed=packed) as (proc, port):
        out = asyncio.run(flight(port))
    assert out["wpnav"] == 1000.0
    assert out["mode"] == FlightMode.OFFBOARD                # GUIDED reads as OFFBOARD
    assert out["disarmed"]
    assert out["end"].north_m == pytest.approx(10, abs=0.05)


# ============================================================== against real ArduPilot SITL
def test_probe_figures_match_real_ardupilot_sitl(tmp_path: Path) -> None:
    """Same probe (sitl/builtin/probe.py) on real arducopter and on the simulator."""
    from sitl.builtin.probe import run_probe

    binary = os.environ.get("ARDUPILOT_SITL")
    if not binary:
        pytest.skip("ARDUPILOT_SITL is not set: no real ArduPilot binary to compare with")
    if not os.access(binary, os.X_OK):
        pytest.fail(f"ARDUPILOT_SITL={binary} is set but is not an executable file")
    if shutil.which("unshare") is None or os.geteuid() != 0:
        pytest.skip("needs root and unshare to run SITL in a loopback-only network namespace")
    tree_parm = Path(binary).resolve().parents[3] / "Tools/autotest/default_params/copter.parm"
    defaults = tree_parm if tree_parm.is_file() else REPO / "sitl/params/copter-gcs.parm"
    script = (f"ip link set lo up && cd {tmp_path} && "
              f"{binary} --model + --speedup 10 -I 0 --defaults {defaults} "
              f"--home -35.363261,149.165230,584,353 > ap.out 2>&1 & AP=$!; "
              f"{sys.executable} -m sitl.builtin.probe --port 5760 --speedup 10; "
              f"kill $AP; wait $AP")
    env = dict(os.environ, PYTHONPATH=str(REPO))
    r = subprocess.run(["unshare", "-n", "sh", "-c", script], cwd=REPO, env=env,
                       capture_output=True, text=True, timeout=180)
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
    assert lines, f"probe on real SITL printed nothing: {r.stderr[-500:]}"
    real = json.loads(lines[-1])
    with simulator(45, "--ready-s", "42") as (proc, port):
        sim = run_probe(port, 10.0)
    assert sim["heartbeat"] == real["heartbeat"]
    assert sim["base_mode_armed"] == real["base_mode_armed"] == 217
    assert abs(sim["guided_armable_s"] - real["guided_armable_s"]) < 8.0
    assert sim["takeoff_9m5_s"] == pytest.approx(real["takeoff_9m5_s"], rel=0.15)
    assert sim["ff_offset_m"] == pytest.approx(real["ff_offset_m"], abs=0.4)
    assert sim["vy_2s_after_last"] > 2.5 and real["vy_2s_after_last"] > 2.5
    assert sim["stopped_after_last_s"] == pytest.approx(real["stopped_after_last_s"], abs=1.5)
    assert sim["land_disarm_s"] == pytest.approx(real["land_disarm_s"], rel=0.15)
    assert sim["arm_in_brake"] == real["arm_in_brake"] == mavlink.MAV_RESULT_FAILED


@PACKED
def test_truth_log_records_the_true_position_against_the_wall_clock(tmp_path: Path, monkeypatch,
                                                                  packed: bool) -> None:
    """$GCS_SIM_TRUTH_DIR: the validation log of where the vehicle really was, and when (wall)."""
    monkeypatch.setenv("GCS_SIM_TRUTH_DIR", str(tmp_path))
    t_before = time.time()
    with simulator(42, packed=packed) as (proc, port):
        link = Link(port)  # the clock starts with the first client
        time.sleep(1.0)
        link.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(3) == 0
    rows = np.loadtxt(tmp_path / "truth-42.csv", delimiter=",", ndmin=2)
    assert rows.shape[1] == 5 and len(rows) >= 40  # ≥ 4 s simulated at speedup 10, every 0.1 s
    wall, sim_t = rows[:, 0], rows[:, 1]
    assert t_before <= wall[0] and wall[-1] <= time.time() and np.all(np.diff(wall) >= 0)
    assert np.allclose(np.diff(sim_t), 0.1, atol=0.011)
    assert np.allclose(rows[:, 2], 47.397742, atol=1e-6) and np.allclose(rows[:, 3], 8.545594, atol=1e-6)
