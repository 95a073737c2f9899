"""Vehicles packed into multi-vehicle simulator processes (BuiltinBackend, sitl.builtin --fleet).

One process serves several vehicles, each on its own ports and sysid; the backend reports every
vehicle of a process that dies, each once; ``kill_vehicle`` kills one vehicle alone; a transform
and ``gcs sitl up/status/down`` work on packed processes. Instances 400+ (ports 9760+).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from core.frames import FleetFrame, GeoPoint, homes_for_formation
from sitl.backend import BuiltinBackend, auto_vehicles_per_process, listening_tcp_ports, make_specs, pack

ROOT = Path(__file__).resolve().parent.parent
GCS = [sys.executable, "-m", "gcs"]
GUIDED = 4


def _free(instance: int) -> bool:
    base = 5760 + 10 * instance
    return not {base, base + 2, base + 3} & listening_tcp_ports()


def _fleet(first: int, n: int, per_process: int, tmp_path: Path, **kw) -> tuple[BuiltinBackend, list]:
    deadline = time.monotonic() + 20.0
    while not all(_free(first + i) for i in range(n)):
        if time.monotonic() > deadline:
            pytest.fail(f"instances {first}..{first + n - 1} still in use after 20 s")
        time.sleep(0.2)
    frame = FleetFrame(GeoPoint(47.0, 8.0, 400.0))
    specs = make_specs(homes_for_formation(frame, [[6.0 * i, 0, 10] for i in range(n)]),
                       first_instance=first, first_sysid=41, **kw)
    backend = BuiltinBackend(extra_args=["--ready-s", "3"], vehicles_per_process=per_process)
    backend.start(specs, tmp_path)
    return backend, specs


def _link(port: int):
    m = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255, source_component=190)
    hb = m.wait_heartbeat(timeout=5)
    assert hb is not None, f"no HEARTBEAT on {port}"
    return m, hb


def _cmd(m, sysid: int, command: int, *p: float, timeout: float = 5.0) -> int | None:
    m.mav.command_long_send(sysid, 1, command, 0, *(list(p) + [0.0] * (7 - len(p))))
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.2)
        if ack is not None and ack.command == command:
            return ack.result
    return None


def _until(pred, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.05)
    return pred()


def test_packing_policy_one_per_vehicle_up_to_the_cores_then_as_few_as_keep_up() -> None:
    assert [len(g) for g in pack(13, 7)] == [7, 6] and [len(g) for g in pack(100, 25)] == [25] * 4
    assert [len(g) for g in pack(5, 2)] == [2, 2, 1] and [len(g) for g in pack(150, 100)] == [75, 75]
    assert auto_vehicles_per_process(2, 1.0, 2) == 1             # one per vehicle, one per core
    assert auto_vehicles_per_process(13, 1.0, 2) == 13           # then all in one process
    assert auto_vehicles_per_process(100, 1.0, 2) == 100
    assert auto_vehicles_per_process(100, 4.0, 2) == 25          # 100 vehicle·speedup per process
    be = BuiltinBackend(vehicles_per_process=1)
    frame = FleetFrame(GeoPoint(47.0, 8.0, 400.0))
    specs = make_specs(homes_for_formation(frame, [[5.0 * i, 0, 10] for i in range(4)]), first_instance=400)
    assert [len(g) for g in be.process_groups(specs)] == [1, 1, 1, 1]   # today's behaviour
    assert [len(g) for g in BuiltinBackend(vehicles_per_process=3).process_groups(specs)] == [2, 2]


@pytest.mark.timeout(60)
def test_one_process_serves_each_vehicle_on_its_own_port_and_sysid(tmp_path: Path) -> None:
    backend, specs = _fleet(400, 3, 3, tmp_path, speedup=5.0)
    links = []
    try:
        assert len({p.pid for p in backend.procs}) == 1 and all(p.host is not None for p in backend.procs)
        assert (tmp_path / "simulator-0-2" / "fleet.json").is_file()
        for s in specs:
            m, hb = _link(s.port)
            links.append(m)
            assert hb.get_srcSystem() == s.sysid and hb.get_srcComponent() == 1
            assert hb.type == mavlink.MAV_TYPE_QUADROTOR
        m, sysid = links[1], specs[1].sysid
        for mid in (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT):
            assert _cmd(m, sysid, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mid, 1e5) == mavlink.MAV_RESULT_ACCEPTED
        assert _until(lambda: m.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=0.2) is not None, 8)
        assert _cmd(m, sysid, mavlink.MAV_CMD_DO_SET_MODE, 1, GUIDED) == mavlink.MAV_RESULT_ACCEPTED
        assert _until(lambda: _cmd(m, sysid, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, timeout=1) == 0, 8)
        assert _cmd(m, sysid, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5) == mavlink.MAV_RESULT_ACCEPTED
        climbed = _until(lambda: (p := m.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=0.2))
                         is not None and p.z < -4.5, 15)
        assert climbed, "the commanded vehicle took off"
        gpi = m.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=2)
        assert gpi is not None and gpi.get_srcSystem() == sysid and gpi.relative_alt > 4000
        for k in (0, 2):   # the others stayed on the ground, disarmed
            o = links[k]
            assert _cmd(o, specs[k].sysid, mavlink.MAV_CMD_REQUEST_MESSAGE,
                        mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT) == mavlink.MAV_RESULT_ACCEPTED
            g = o.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=2)
            assert g is not None and g.get_srcSystem() == specs[k].sysid and abs(g.relative_alt) < 100
            hb = o.recv_match(type="HEARTBEAT", blocking=True, timeout=2)
            assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    finally:
        for m in links:
            m.close()
        backend.stop()
    assert all(_free(400 + i) for i in range(3))


@pytest.mark.timeout(60)
def test_a_dead_packed_process_is_reported_for_every_vehicle_it_carried_once(tmp_path: Path) -> None:
    backend, specs = _fleet(403, 5, 3, tmp_path)   # processes of 3 + 2 vehicles
    exits = []
    try:
        groups = {}
        for p in backend.procs:
            groups.setdefault(p.pid, []).append(p.spec.index)
        assert sorted(groups.values()) == [[0, 1, 2], [3, 4]]
        shares = backend.vehicle_cpu_s()
        assert len(shares) == 5 and shares[0] == shares[1] == shares[2]   # one process, split
        backend.watch(exits.append, period_s=0.1)
        victim = backend.procs[3].pid
        os.killpg(victim, signal.SIGKILL)
        assert _until(lambda: len(exits) >= 2, 3.0)
        time.sleep(0.5)
        assert sorted(e.spec.index for e in exits) == [3, 4]           # each once, no others
        for e in exits:
            msg = e.message()
            assert msg.startswith(f"vehicle {e.spec.index} (sysid {e.spec.sysid}")
            assert f"simulator process pid {victim} (vehicles 3–4) killed by SIGKILL" in msg
        assert all(backend.procs[i].returncode is None for i in range(3))
        m, hb = _link(specs[0].port)                                    # the other process serves on
        m.close()
        assert backend.poll() == []
    finally:
        backend.stop()


@pytest.mark.timeout(60)
def test_kill_vehicle_kills_exactly_that_vehicle_and_the_others_keep_serving(tmp_path: Path) -> None:
    backend, specs = _fleet(408, 3, 3, tmp_path)
    links = []
    try:
        links = [_link(s.port)[0] for s in specs]
        backend.kill_vehicle(1)
        assert _until(lambda: specs[1].port not in listening_tcp_ports(), 2.0), "its port closed"
        exits = []
        assert _until(lambda: bool(exits.extend(backend.poll()) or exits), 2.0)
        assert [e.spec.index for e in exits] == [1] and exits[0].returncode == -signal.SIGKILL
        assert "died inside its simulator process" in exits[0].message()
        assert backend.procs[1].returncode == -signal.SIGKILL
        assert backend.procs[0].returncode is None and backend.procs[2].returncode is None
        # its client sees the connection close, as with a crashed simulator
        sock = links[1].port
        sock.setblocking(True)
        sock.settimeout(2.0)
        closed = False
        deadline = time.monotonic() + 3.0
        while not closed and time.monotonic() < deadline:
            try:
                closed = sock.recv(65536) == b""
            except (ConnectionResetError, socket.timeout):
                closed = True
        assert closed
        for k in (0, 2):
            hb = links[k].recv_match(type="HEARTBEAT", blocking=True, timeout=3)
            assert hb is not None and hb.get_srcSystem() == specs[k].sysid
        with pytest.raises(OSError):
            socket.create_connection(("127.0.0.1", specs[1].port), timeout=1).close()
        time.sleep(0.3)
        assert backend.poll() == []                                     # reported once
        pid = backend.procs[0].pid
        assert backend.procs[0].popen.poll() is None and os.path.exists(f"/proc/{pid}")
    finally:
        for m in links:
            m.close()
        backend.stop()


def _run_gcs(args, env_extra, timeout=120):
    env = dict(os.environ, PYTHONPATH=str(ROOT), **env_extra)
    return subprocess.run([*GCS, *args], capture_output=True, text=True, timeout=timeout, env=env, cwd=ROOT)


@pytest.mark.timeout(150)
def test_transform_flies_on_one_packed_simulator_process(tmp_path: Path) -> None:
    """Four vehicles swap corners of a 16 m square at speedup 5 (as the single-process swap in
    tests/test_transform.py), all four served by one simulator process (vectorised physics)."""
    start = [[0, 0, 10], [16, 16, 10], [16, 0, 10], [0, 16, 10]]
    goal = [start[1], start[0], start[3], start[2]]
    (tmp_path / "s.json").write_text(json.dumps({"points_enu_m": start}))
    (tmp_path / "g.json").write_text(json.dumps({"points_enu_m": goal}))
    log = tmp_path / "packed.mcap"
    # at speedup 5: 3.02-3.70 m apart in the ellipsoid metric, 0 % of steps late (three runs);
    # 9.6-11.2 s of wall time where speedup 4 took 12.1 s
    r = _run_gcs(["transform", "--force", "--from", str(tmp_path / "s.json"), "--to", str(tmp_path / "g.json"),
                  "--assign", "fixed", "--backend", "builtin", "--speedup", "5", "--instance", "412",
                  "--log", str(log), "--json", "--no-land"], {"GCS_SIM_VEHICLES_PER_PROCESS": "4"}, timeout=140)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    s = json.loads(r.stdout)
    assert s["ok"] and s["collision_free"] and s["max_final_error_m"] <= 0.5
    run_dir = log.with_suffix("")
    assert (run_dir / "simulator-0-3" / "fleet.json").is_file()
    assert not (run_dir / "vehicle-0" / "stdout.log").exists()      # no process of its own


@pytest.mark.timeout(90)
def test_sitl_up_status_down_with_packed_processes(tmp_path: Path) -> None:
    env = {"GCS_SITL_DIR": str(tmp_path / "state"), "GCS_SIM_VEHICLES_PER_PROCESS": "3"}
    r = _run_gcs(["sitl", "up", "-n", "3", "--backend", "builtin", "--speedup", "5", "--first-instance", "420",
                  "--json"], env, timeout=60)
    try:
        assert r.returncode == 0, r.stdout + r.stderr
        st = json.loads(r.stdout[r.stdout.index("{"):])
        pids = {v["pid"] for v in st["vehicles"]}
        assert len(st["vehicles"]) == 3 and len(pids) == 1
        r = _run_gcs(["sitl", "status", "--json"], env, timeout=60)
        assert r.returncode == 0, r.stdout + r.stderr
        status = json.loads(r.stdout[r.stdout.index("{"):])
        assert [v["index"] for v in status["vehicles"]] == [0, 1, 2]
        assert all(v["link"] == "ok" and v["process"] == "running" for v in status["vehicles"]), status
    finally:
        r = _run_gcs(["sitl", "down"], env, timeout=60)
    assert r.returncode == 0 and "3 vehicles stopped" in r.stdout
    pid = pids.pop()
    assert _until(lambda: not os.path.exists(f"/proc/{pid}") or open(f"/proc/{pid}/stat").read().split()[2] == "Z", 5)
    assert all(_free(420 + i) for i in range(3))
