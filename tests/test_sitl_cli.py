"""`gcs sitl ...` end to end on the embedded simulator, and the fault cases.

Instances 20-39 (ports 5960-6153) are for tests, so other engineers' fleets are not disturbed;
each test leases its instances (tests/sitl_instances.py) so concurrent runs never share a port.
"""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from gcs.cli.main import app
import sitl.builtin.__main__  # noqa: F401  (the simulator these tests run)
from sitl.backend import BuiltinBackend, listening_tcp_ports, make_specs
from sitl.builtin.vehicle import BOOT_S
from core.frames import FleetFrame, GeoPoint, homes_for_formation
from sitl.ardupilot import serial0_port
from sitl_instances import lease

runner = CliRunner()
ROOT = Path(__file__).resolve().parent.parent
GCS = [sys.executable, "-m", "gcs"]


@pytest.fixture(autouse=True)
def state_dir(tmp_path, monkeypatch):
    d = tmp_path / "sitl"
    monkeypatch.setenv("GCS_SITL_DIR", str(d))
    monkeypatch.delenv("ARDUPILOT_SITL", raising=False)
    return d


def sim_pids(instance_from: int, instance_to: int) -> list[int]:
    """PIDs of embedded-simulator processes serving instances in [from, to]."""
    pids = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            argv = Path(f"/proc/{entry}/cmdline").read_bytes().split(b"\0")
            state = Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if b"sitl.builtin" in argv and b"--instance" in argv and state != "Z":
            inst = int(argv[argv.index(b"--instance") + 1])
            if instance_from <= inst <= instance_to:
                pids.append(int(entry))
    return pids


def child_pids() -> list[int]:
    """Live children of this test process."""
    me, out = os.getpid(), []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                fields = Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == me and fields[0] != "Z":
                out.append(int(entry))
    return out


def wait_until(cond, timeout_s):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.05)
    return cond()


@pytest.mark.timeout(120)
def test_smoke_three_vehicles_passes():
    # speedup 8: arrival errors 0.03-0.06 m as at 5 (0.04-0.05 m), the run 6.1 s where 5 took 9.3 s
    with lease(3) as first:
        r = runner.invoke(app, ["sitl", "smoke", "-n", "3", "--speedup", "8", "--backend", "builtin",
                                "--first-instance", str(first), "--json"])
        assert r.exit_code == 0, r.output
        res = json.loads(r.stdout[r.stdout.index("{"):])
        assert res["passed"] and res["n"] == 3 and res["backend"] == "builtin"
        assert [v["passed"] for v in res["vehicles"]] == [True] * 3
        assert all(v["arrival_error_m"] < 0.5 for v in res["vehicles"])
        assert [v["port"] for v in res["vehicles"]] == [serial0_port(first + k) for k in range(3)]
        assert not sim_pids(first, first + 2)


def test_missing_binary_one_line_error():
    r = runner.invoke(app, ["sitl", "up", "-n", "2", "--backend", "ardupilot", "--ardupilot", "/nonexistent/arducopter"])
    assert r.exit_code != 0
    assert "not found: /nonexistent/arducopter" in r.output
    assert "Traceback" not in r.output and len([l for l in r.output.splitlines() if "error" in l]) == 1


def test_non_executable_binary_one_line_error(tmp_path):
    f = tmp_path / "arducopter"
    f.write_text("not a program")
    f.chmod(0o644)
    r = runner.invoke(app, ["sitl", "smoke", "-n", "1", "--ardupilot", str(f)])
    assert r.exit_code != 0 and "is not an executable file" in r.output and "Traceback" not in r.output


def test_ardupilot_backend_without_binary_is_an_error(monkeypatch):
    monkeypatch.setenv("PATH", "/nonexistent")
    r = runner.invoke(app, ["sitl", "up", "-n", "1", "--backend", "ardupilot"])
    assert r.exit_code != 0 and "no ArduPilot SITL binary" in r.output


def test_auto_backend_says_builtin_when_no_ardupilot(monkeypatch):
    from sitl.backend import BuiltinBackend, select_backend

    be, msg = select_backend("auto", None, env={"PATH": "/nonexistent"})
    assert isinstance(be, BuiltinBackend) and "no ArduPilot SITL found" in msg


@pytest.mark.parametrize("args, match", [
    (["-n", "300"], "system ids"),
    (["-n", "10", "--first-instance", "5970"], "beyond 65535"),
    (["-n", "0"], "at least 1"),
    (["-n", "2", "--speedup", "0"], "speedup"),
    (["-n", "2", "--origin", "100,0"], "latitude"),
    (["-n", "2", "--formation", "no-such-formation"], ""),
])
def test_bad_fleet_requests_rejected_before_anything_starts(args, match, state_dir):
    r = runner.invoke(app, ["sitl", "up", "--backend", "builtin", *args])
    assert r.exit_code == 2, r.output
    assert match in r.output and "Traceback" not in r.output
    # nothing started: no child process, no run folder
    assert not child_pids() and not (state_dir.exists() and any(state_dir.iterdir()))


def test_port_in_use_one_line_error():
    with lease(2) as first:
        port = serial0_port(first + 1)  # the second vehicle's SERIAL0
        s = socket.socket()
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", port))
        s.listen(1)
        try:
            r = runner.invoke(app, ["sitl", "smoke", "-n", "2", "--backend", "builtin", "--first-instance", str(first)])
        finally:
            s.close()
        assert r.exit_code == 1
        assert f"TCP port {port} needed by vehicle 1 (sysid 2, port {port}) is already in use" in r.output
        assert "Traceback" not in r.output
        assert not sim_pids(first, first + 1)


def test_relative_run_folder_works_from_inside_each_vehicle_workdir(tmp_path, monkeypatch):
    """Vehicles run with their own folder as cwd: a relative run folder such as the default
    logs/... must still reach their parameter files (a fresh clone's first run failed so)."""
    monkeypatch.chdir(tmp_path)
    with lease(1) as first:
        frame = FleetFrame(GeoPoint(47.0, 8.0, 400.0))
        specs = make_specs(homes_for_formation(frame, [[0, 0, 10]]), first_instance=first)
        backend = BuiltinBackend()
        try:
            backend.start(specs, "logs/run-relative")
            assert backend.procs[0].returncode is None
            assert serial0_port(first) in listening_tcp_ports()
        finally:
            backend.stop()
    assert (tmp_path / "logs/run-relative/vehicle-0/vehicle.parm").is_file()


def test_dead_vehicle_reported_within_a_second_others_keep_running(tmp_path):
    with lease(2) as first:
        _dead_vehicle(tmp_path, first)


def _dead_vehicle(tmp_path, first):
    frame = FleetFrame(GeoPoint(47.0, 8.0, 400.0))
    specs = make_specs(homes_for_formation(frame, [[0, 0, 10], [5, 0, 10]]), first_instance=first)
    backend = BuiltinBackend()
    backend.start(specs, tmp_path)
    exits = []
    try:
        backend.watch(exits.append, period_s=0.2)
        victim = backend.procs[1]
        t_kill = time.monotonic()
        os.kill(victim.pid, signal.SIGKILL)
        assert wait_until(lambda: exits, 1.0)
        dt = time.monotonic() - t_kill
        assert dt < 1.0
        ex = exits[0]
        assert ex.spec.index == 1 and ex.returncode == -signal.SIGKILL
        assert f"vehicle 1 (sysid 2, port {serial0_port(first + 1)}) killed by SIGKILL" in ex.message()
        assert "last output:" in ex.message()  # the tail of its stdout
        time.sleep(0.3)
        assert backend.procs[0].returncode is None  # the other keeps running
        assert len(exits) == 1
    finally:
        t0 = time.monotonic()
        backend.stop()
        assert time.monotonic() - t0 < 5.0
    assert not sim_pids(first, first + 1)


@pytest.mark.timeout(120)
def test_up_status_down_and_vehicle_death_recorded(state_dir):
    with lease(2) as first:
        _up_status_down(state_dir, first)


def _up_status_down(state_dir, first):
    r = runner.invoke(app, ["sitl", "up", "-n", "2", "--backend", "builtin", "--speedup", "5",
                            "--first-instance", str(first), "--json"])
    assert r.exit_code == 0, r.output
    st = json.loads(r.stdout[r.stdout.index("{"):])
    ports = [serial0_port(first), serial0_port(first + 1)]
    assert st["status"] == "running" and [v["port"] for v in st["vehicles"]] == ports
    pids = [v["pid"] for v in st["vehicles"]]
    assert sorted(pids) == sorted(sim_pids(first, first + 1))
    # a second `up` is refused
    r2 = runner.invoke(app, ["sitl", "up", "-n", "2", "--backend", "builtin", "--first-instance", str(first)])
    assert r2.exit_code != 0 and "already up" in r2.output
    # wait for ready (embedded: a few simulated seconds after the first connection)
    def ready():
        r = runner.invoke(app, ["sitl", "status", "--json", "--timeout", "1.5"])
        return all(v.get("health") == "ready" for v in json.loads(r.stdout)["vehicles"])
    assert wait_until(ready, 20)
    r = runner.invoke(app, ["sitl", "status", "--json"])
    vs = json.loads(r.stdout)["vehicles"]
    assert [v["mode"] for v in vs] == ["STABILIZE"] * 2 and [v["armed"] for v in vs] == [False, False]
    assert abs(vs[1]["pos_enu_m"][0] - 5.0) < 0.3 and abs(vs[1]["pos_enu_m"][2]) < 0.3
    r = runner.invoke(app, ["sitl", "status"])
    assert r.exit_code == 0 and "ready" in r.stdout and str(ports[1]) in r.stdout
    # an orchestrator connects to the running fleet from its state
    import asyncio
    from gcs.sitlctl.supervisor import connect_running_fleet

    async def connect():
        fleet, _ = await connect_running_fleet(timeout_s=10)
        try:
            await fleet.wait_healthy(10)
            return [(l.sysid, l.telemetry().pos_enu_m) for l in fleet.links]
        finally:
            await fleet.close()
    got = asyncio.run(connect())
    assert [g[0] for g in got] == [1, 2] and abs(got[1][1][0] - 5.0) < 0.3
    # a vehicle dies: recorded within 1 s, the other keeps running
    os.kill(pids[0], signal.SIGKILL)
    state_file = Path(st["run_dir"]).parent / "state.json"
    t0 = time.monotonic()
    assert wait_until(lambda: json.loads(state_file.read_text())["vehicles"][0]["process"] == "exited", 1.0)
    assert time.monotonic() - t0 < 1.0
    v0 = json.loads(state_file.read_text())["vehicles"][0]
    assert v0["exit_code"] == -9
    events = [json.loads(l) for l in (Path(st["run_dir"]) / "events.jsonl").read_text().splitlines()]
    assert any(e["event"] == "vehicle-exited" and e["exit_code"] == -9 for e in events)
    r = runner.invoke(app, ["sitl", "status", "--json"])
    vs = json.loads(r.stdout)["vehicles"]
    assert vs[0]["health"] == "exited (-9)" and vs[1]["health"] == "ready"
    # down: everything gone within 5 s
    t0 = time.monotonic()
    r = runner.invoke(app, ["sitl", "down"])
    assert r.exit_code == 0 and "fleet down" in r.output
    assert time.monotonic() - t0 < 5.0
    assert not sim_pids(first, first + 1) and not state_file.exists()
    r = runner.invoke(app, ["sitl", "down"])
    assert r.exit_code == 0 and "nothing to stop" in r.output


@pytest.mark.timeout(120)
def test_killing_the_supervisor_leaves_no_orphans(state_dir):
    with lease(2) as first:
        r = runner.invoke(app, ["sitl", "up", "-n", "2", "--backend", "builtin", "--first-instance", str(first), "--json"])
        assert r.exit_code == 0, r.output
        st = json.loads(r.stdout[r.stdout.index("{"):])
        assert len(sim_pids(first, first + 1)) == 2
        os.kill(st["supervisor_pid"], signal.SIGKILL)  # no cleanup code runs: parent-death signal only
        assert wait_until(lambda: not sim_pids(first, first + 1), 5.0)
    # the stale state is noticed and cleared
    r = runner.invoke(app, ["sitl", "status"])
    assert r.exit_code == 0 and "no fleet is up" in r.stdout


@pytest.mark.timeout(120)
def test_sigterm_to_gcs_stops_every_vehicle_within_5_s(state_dir):
    with lease(2) as first:
        _sigterm(state_dir, first)


def _sigterm(state_dir, first):
    env = dict(os.environ, GCS_SITL_DIR=str(state_dir))
    proc = subprocess.Popen(GCS + ["sitl", "smoke", "-n", "2", "--backend", "builtin", "--first-instance", str(first)],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        assert wait_until(lambda: {serial0_port(first), serial0_port(first + 1)} <= listening_tcp_ports(), 20)
        pids = sim_pids(first, first + 1)
        assert len(pids) == 2
        time.sleep(0.5)  # let it connect
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        assert wait_until(lambda: not sim_pids(first, first + 1), 5.0)
        assert time.monotonic() - t0 < 5.0
        proc.wait(timeout=10)
        assert proc.returncode != 0
        assert b"interrupted" in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()


@pytest.mark.timeout(120)
def test_vehicle_killed_during_smoke_is_named_and_the_rest_stopped(state_dir):
    with lease(2) as first:
        env = dict(os.environ, GCS_SITL_DIR=str(state_dir))
        proc = subprocess.Popen(GCS + ["sitl", "smoke", "-n", "2", "--backend", "builtin", "--speedup", "1",
                                       "--first-instance", str(first), "--json"],
                                cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        try:
            assert wait_until(lambda: len(sim_pids(first, first + 1)) == 2, 20)
            time.sleep(1.5)  # connected, waiting for health
            victim = [p for p in sim_pids(first + 1, first + 1)][0]
            t0 = time.monotonic()
            os.kill(victim, signal.SIGKILL)
            out, err = proc.communicate(timeout=30)
            assert time.monotonic() - t0 < 10.0  # not the 90 s health timeout
        finally:
            if proc.poll() is None:
                proc.kill()
        assert proc.returncode == 1
        res = json.loads(out[out.index(b"{"):])
        v0, v1 = res["vehicles"]
        assert not v1["passed"] and "killed by SIGKILL" in v1["reason"]
        assert not v0["passed"] and "aborted" in v0["reason"]
        assert b"killed by SIGKILL" in err and b"smoke failed on 2 of 2 vehicles" in err
        assert not sim_pids(first, first + 1)


# ---------------------------------------------------------------------------------------------
# gcs bench sitl: a vehicle that dies during the CPU window
# ---------------------------------------------------------------------------------------------
def test_cpu_window_counts_a_dead_vehicle_up_to_its_death_and_leaves_it_out_of_the_averages():
    """Fake process table: vehicle 1 burns 40 % for 2 s, dies (exit -9) and is reaped."""
    from gcs.bench.sitl import BenchResult, CpuWindow

    now = [100.0]
    cpu = {11: 5.0, 12: 7.0}  # pid -> utime + stime [s]; a reaped process is absent
    rc = {0: None, 1: None}
    w = CpuWindow([("vehicle 0", 11), ("vehicle 1", 12)], rc.get,
                  read_cpu_s=cpu.get, clock_s=lambda: now[0])
    for _ in range(10):  # 2 s at 0.2 s: both at 40 %
        now[0] += 0.2
        cpu[11] += 0.08
        cpu[12] += 0.08
        assert w.sample() == []
    rc[1] = -signal.SIGKILL  # died right after that reading
    del cpu[12]  # reaped: /proc/<pid> gone
    now[0] += 0.2
    cpu[11] += 0.08
    assert w.sample() == [1]
    for _ in range(39):  # vehicle 0 runs on to 10 s
        now[0] += 0.2
        cpu[11] += 0.08
        w.sample()
    vs = w.finish()
    assert not vs[0].died and vs[0].measured_s == pytest.approx(10.0) and vs[0].cpu_pct == pytest.approx(40.0)
    v1 = vs[1]
    assert v1.died and v1.exit_code == -9 and v1.died_after_s == pytest.approx(2.2)
    assert v1.cpu_s == pytest.approx(0.8) and v1.cpu_pct == pytest.approx(40.0)  # not 0 %
    assert "vehicle 1 (pid 12) killed by SIGKILL 2.2 s into the window" in v1.describe_exit()
    res = BenchResult("builtin", 2, 1.0, window_s=10.0, vehicles_cpu=vs)
    assert not res.passed and [v.index for v in res.dead] == [1]
    assert res.cpu_mean_pct == pytest.approx(40.0)  # survivors only: not (40 + 0) / 2
    assert res.cpu_total_pct == pytest.approx(100.0 * (4.0 + 0.8) / 10.0)
    d = res.to_dict()
    assert d["passed"] is False and d["vehicles_died"] == 1 and d["cpu_pct_per_vehicle"] == [40.0, None]
    assert d["dead_vehicles"][0]["exit_code"] == -9


@pytest.mark.timeout(120)
def test_bench_sitl_vehicle_killed_mid_window_fails_and_is_named(monkeypatch):
    import threading

    import gcs.bench.sitl as bench

    killed: list[int] = []

    def kill_vehicle_1_after_1_s(procs):
        def kill():
            killed.append(procs[1].pid)
            os.kill(procs[1].pid, signal.SIGKILL)
        threading.Timer(1.0, kill).start()

    real = bench.run_bench
    results = []

    def run_bench(*a, **kw):
        results.append(real(*a, on_window_start=kill_vehicle_1_after_1_s, **kw))
        return results[-1]

    monkeypatch.setattr(bench, "run_bench", run_bench)
    with lease(2) as first:
        t0 = time.monotonic()
        r = runner.invoke(app, ["bench", "sitl", "-n", "2", "--backend", "builtin", "--speedup", "5",
                                "--window", "3", "--first-instance", str(first)], env={"COLUMNS": "200"})
        assert not sim_pids(first, first + 1)
    assert r.exit_code == 1, r.output
    assert "bench FAILED: 1 of 2 vehicles died during the CPU window" in r.output
    assert f"vehicle 1 (sysid 2, port {serial0_port(first + 1)}) (pid {killed[0]}) killed by SIGKILL" in r.output
    assert "FAIL: 1 of 2 died" in r.stdout and "mean of 1 alive" in r.stdout
    res = results[0]
    assert not res.passed and [(v.index, v.exit_code) for v in res.dead] == [(1, -9)]
    dead, alive = res.vehicles_cpu[1], res.vehicles_cpu[0]
    assert 0.7 < dead.died_after_s < 1.6 and dead.cpu_s > 0.0  # its own accounting up to its death
    assert res.cpu_mean_pct == pytest.approx(alive.cpu_pct)
    # ready is from each vehicle's launch: boot (BOOT_S simulated, at speedup 5) included
    assert all(t >= BOOT_S / 5 for t in res.ready_to_arm_s)
    assert time.monotonic() - t0 < 60.0


@pytest.mark.timeout(120)
def test_bench_sitl_two_vehicles_pass_json():
    with lease(2) as first:
        r = runner.invoke(app, ["bench", "sitl", "-n", "2", "--backend", "builtin", "--speedup", "5",
                                "--window", "2", "--first-instance", str(first), "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout[r.stdout.index("{"):])
    assert d["passed"] and d["vehicles_died"] == 0 and len(d["cpu_pct_per_vehicle"]) == 2
    assert all(x > 0 for x in d["cpu_pct_per_vehicle"]) and d["ready_to_arm_max_s"] >= BOOT_S / 5
