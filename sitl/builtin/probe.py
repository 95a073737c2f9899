"""Behaviour probe: fly one ArduCopter-like vehicle through a fixed script, report figures.

The same probe runs against real ArduPilot SITL and the embedded simulator, so their GUIDED
behaviour can be compared number by number (tests/test_builtin_sim.py does, when
``ARDUPILOT_SITL`` is set). Figures are in simulated seconds / metres / NED.
``python -m sitl.builtin.probe --port 5760 --speedup 10`` prints them as JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

from pymavlink import mavutil


class _Probe:
    def __init__(self, port: int, speedup: float, timeout_s: float = 30.0) -> None:
        self.speedup = speedup
        deadline = time.monotonic() + timeout_s
        while True:   # the vehicle may still be binding its port
            try:
                self.m = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255,
                                                    source_component=190, autoreconnect=False)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        self.t0 = time.monotonic()
        self.texts: list[str] = []
        self.hb = self.m.wait_heartbeat(timeout=timeout_s)
        if self.hb is None:
            raise TimeoutError(f"no HEARTBEAT on port {port}")
        self.sysid = self.hb.get_srcSystem()

    def sim_s(self) -> float:
        return (time.monotonic() - self.t0) * self.speedup

    def recv(self, mtype: str, timeout: float):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            x = self.m.recv_match(blocking=True, timeout=0.1)
            if x is None:
                continue
            if x.get_type() == "STATUSTEXT":
                self.texts.append(x.text)
            if x.get_type() == mtype:
                return x
        return None

    def wait(self, mtype: str, cond, timeout_sim_s: float):
        deadline = time.monotonic() + timeout_sim_s / self.speedup + 2.0
        while time.monotonic() < deadline:
            x = self.recv(mtype, deadline - time.monotonic())
            if x is not None and cond(x):
                return x
        return None

    def cmd(self, command: int, *params: float) -> int | None:
        p = list(params) + [0.0] * (7 - len(params))
        self.m.mav.command_long_send(self.sysid, 1, command, 0, *p)
        ack = self.wait("COMMAND_ACK", lambda a: a.command == command, 3.0 * self.speedup)
        return None if ack is None else ack.result

    def latest(self, mtype: str):
        last = None
        while (x := self.m.recv_match(blocking=False)) is not None:
            if x.get_type() == "STATUSTEXT":
                self.texts.append(x.text)
            if x.get_type() == mtype:
                last = x
        return last or self.recv(mtype, 3.0)

    def target(self, mask: int, pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0)) -> None:
        self.m.mav.set_position_target_local_ned_send(0, self.sysid, 1, 1, mask, *pos, *vel,
                                                      0, 0, 0, 0, 0)


def run_probe(port: int, speedup: float, boot_timeout_sim_s: float = 120.0) -> dict:
    """Connect, wait until GUIDED arms, take off 10 m, feed-forward hold, velocity timeout,
    land; return the figures (see keys) as a JSON-able dict."""
    p = _Probe(port, speedup)
    out: dict = {"heartbeat": {"type": p.hb.type, "autopilot": p.hb.autopilot,
                               "compid": p.hb.get_srcComponent(), "custom_mode": p.hb.custom_mode}}
    # LOCAL_POSITION_NED, EXTENDED_SYS_STATE, EKF_STATUS_REPORT
    for msgid, hz in ((32, 10.0), (245, 2.0), (193, 5.0)):
        p.cmd(511, msgid, 1e6 / hz)
    # A mode set while the autopilot still boots (HEARTBEAT status BOOT) is lost: wait.
    booted = p.wait("HEARTBEAT", lambda h: h.system_status != 1, 30)
    out["booted_s"] = None if booted is None else round(p.sim_s(), 1)
    out["guided_ack"] = p.cmd(176, 1, 4)
    # 1. First time GUIDED arms (needs the position estimate).
    t_arm = None
    deadline = p.sim_s() + boot_timeout_sim_s
    while p.sim_s() < deadline:
        if p.cmd(400, 1) == 0:
            t_arm = round(p.sim_s(), 1)
            p.cmd(400, 0)
            break
        time.sleep(2.0 / speedup)
    out["guided_armable_s"] = t_arm
    # 2. Position estimate ready = LOCAL_POSITION_NED flows.
    ready = p.wait("LOCAL_POSITION_NED", lambda x: True, boot_timeout_sim_s)
    out["local_position_s"] = None if ready is None else round(p.sim_s(), 1)
    # 3. The EKF trusts its absolute horizontal position (flag 0x10, const-pos 0x80 cleared).
    ekf = p.wait("EKF_STATUS_REPORT", lambda e: e.flags & 0x10 and not e.flags & 0x80,
                 boot_timeout_sim_s)
    out["ekf_position_s"] = None if ekf is None else round(p.sim_s(), 1)
    if t_arm is None or ready is None or ekf is None:
        out["texts"] = p.texts[-10:]
        return out
    time.sleep(1.0 / speedup)
    out["arm_ack"] = p.cmd(400, 1)
    hb = p.wait("HEARTBEAT", lambda h: h.base_mode & 128, 5 * speedup)
    out["base_mode_armed"] = None if hb is None else hb.base_mode
    z0 = p.latest("LOCAL_POSITION_NED").z
    t0 = p.sim_s()
    out["takeoff_ack"] = p.cmd(22, 0, 0, 0, 0, 0, 0, 10)
    up = p.wait("LOCAL_POSITION_NED", lambda x: z0 - x.z >= 9.5, 40)
    out["takeoff_9m5_s"] = None if up is None else round(p.sim_s() - t0, 2)
    time.sleep(3.0 / speedup)
    here = p.latest("LOCAL_POSITION_NED")
    tgt = (here.x, here.y, here.z)
    t0 = p.sim_s()
    while p.sim_s() - t0 < 25.0:                    # MAVSDK-like 20 Hz re-sends
        p.target(0x9C0, tgt, (2.0, 1.0, 0.0))
        time.sleep(0.05)
    x = p.latest("LOCAL_POSITION_NED")
    out["ff_offset_m"] = round(math.hypot(x.x - tgt[0], x.y - tgt[1]), 2)
    p.target(0x9C0, tgt)
    time.sleep(10.0 / speedup)
    t_first = p.sim_s()
    while p.sim_s() - t_first < 2.0:
        p.target(0xDC7, vel=(0.0, 3.0, 0.0))
        time.sleep(0.05)
    t_last = p.sim_s()
    moving = p.wait("LOCAL_POSITION_NED", lambda x: p.sim_s() > t_last + 2.0, 10)
    out["vy_2s_after_last"] = None if moving is None else round(moving.vy, 2)
    stopped = p.wait("LOCAL_POSITION_NED", lambda x: abs(x.vy) < 0.05, 15)
    out["stopped_after_last_s"] = None if stopped is None else round(p.sim_s() - t_last, 1)
    t0 = p.sim_s()
    out["land_ack"] = p.cmd(21)
    dis = p.wait("HEARTBEAT", lambda h: not h.base_mode & 128, 60)
    out["land_disarm_s"] = None if dis is None else round(p.sim_s() - t0, 1)
    out["brake_ack"] = p.cmd(176, 1, 17)
    out["arm_in_brake"] = p.cmd(400, 1)
    time.sleep(1.0 / speedup + 0.2)
    p.latest("HEARTBEAT")
    out["texts"] = p.texts[-12:]
    p.m.close()
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sitl.builtin.probe")
    ap.add_argument("--port", type=int, default=5760)
    ap.add_argument("--speedup", type=float, default=1.0)
    a = ap.parse_args(argv)
    print(json.dumps(run_probe(a.port, a.speedup)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
