"""Beyond one machine: the orchestrator and each vehicle with its agent on hosts of their own.

The hosts are network namespaces joined by a bridge, made here (root and ``ip`` needed; skipped
with the reason otherwise). Each vehicle's namespace runs its simulator and, started there
through the fleet file's ``launch`` prefix, its agent; the orchestrator's namespace holds the
bridge. Addresses exist only inside these namespaces, so every prediction an agent receives has
crossed the bridge.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

N = 3
HOME = (47.397742, 8.545594, 488.0)
#: simulators and mission clock at speedup 6 (three vehicles: 3.01-3.04 m apart, 0 % of steps
#: late, the offsets measured 50.0 / 0.0 ms, in three runs; 11-12.5 s where speedup 4 took 14.4 s)
SPEEDUP = "6"


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check)


def _namespaces_or_skip() -> None:
    if shutil.which("ip") is None:
        pytest.skip("no `ip` command: cannot make network namespaces")
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root")
    probe = f"gcs-probe-{os.getpid()}"
    r = _ip("netns", "add", probe, check=False)
    if r.returncode != 0:
        pytest.skip(f"cannot make a network namespace: {r.stderr.strip()}")
    _ip("netns", "del", probe, check=False)


@pytest.fixture
def hosts(tmp_path):
    """An orchestrator namespace with a bridge at 10.77.0.1/24 and N vehicle namespaces at
    10.77.0.10+i, each running the embedded simulator on its own address (port 5760)."""
    _namespaces_or_skip()
    tag = uuid.uuid4().hex[:6]
    orch, vns = f"gcs-{tag}-o", [f"gcs-{tag}-v{i}" for i in range(N)]
    sims: list[subprocess.Popen] = []
    made: list[str] = []
    try:
        for ns in [orch, *vns]:
            _ip("netns", "add", ns)
            made.append(ns)
            _ip("-n", ns, "link", "set", "lo", "up")
        _ip("-n", orch, "link", "add", "br0", "type", "bridge")
        _ip("-n", orch, "addr", "add", "10.77.0.1/24", "dev", "br0")
        _ip("-n", orch, "link", "set", "br0", "up")
        addrs = []
        for i, ns in enumerate(vns):
            addr = f"10.77.0.{10 + i}"
            _ip("-n", orch, "link", "add", f"vb{i}", "type", "veth", "peer", "name", "eth0", "netns", ns)
            _ip("-n", orch, "link", "set", f"vb{i}", "master", "br0", "up")
            _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")
            addrs.append(addr)
            east_m = 6.0 * i
            lon = HOME[1] + math.degrees(east_m / (6378137.0 * math.cos(math.radians(HOME[0]))))
            log = open(tmp_path / f"sim-{i}.log", "wb")
            sims.append(subprocess.Popen(
                ["ip", "netns", "exec", ns, sys.executable, "-m", "sitl.builtin", "-I", "0", "--sysid", str(i + 1),
                 "--home", f"{HOME[0]},{lon:.8f},{HOME[2]},0", "--bind", addr, "--allow-remote",
                 "--speedup", SPEEDUP, "--ready-s", "3"],
                stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL))
            log.close()
        lines = ['control = "10.77.0.1"', f"origin = [{HOME[0]}, {HOME[1]}, {HOME[2]}]"]
        for i, (ns, addr) in enumerate(zip(vns, addrs)):
            lines += ["", "[[vehicle]]", f'url = "tcpout://{addr}:5760"', f'agent = "{addr}"',
                      f'launch = "ip netns exec {ns}"']
        fleet = tmp_path / "fleet.toml"
        fleet.write_text("\n".join(lines) + "\n")
        yield orch, fleet, addrs
    finally:
        for p in sims:
            p.terminate()
        for p in sims:
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
        for ns in made:
            _ip("netns", "del", ns, check=False)


def _listening_port(orch: str, host: str, timeout_s: float = 60.0) -> str:
    """The TCP port the orchestrator listens on at ``host`` (its control channel)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        words = subprocess.run(["ip", "netns", "exec", orch, "ss", "-ltnH", "src", host],
                               capture_output=True, text=True).stdout.split()
        ports = [w.rsplit(":", 1)[1] for w in words if w.startswith(host + ":")]
        if ports:
            return ports[0]
        time.sleep(0.2)
    raise AssertionError(f"the orchestrator never listened on {host}")


def test_agents_on_their_own_hosts_fly_refuse_a_stranger_and_detect_a_host_clock_50ms_off(hosts, tmp_path):
    """Three vehicles, each agent in its vehicle's namespace, predictions over the bridge; vehicle
    1's host clock runs 50 ms ahead. Meanwhile a stranger on the bridge says hello with a wrong
    token: it gets nothing (not the run key), and the run goes on."""
    orch, fleet, addrs = hosts
    gcs = subprocess.Popen(
        ["ip", "netns", "exec", orch, str(Path(sys.executable).with_name("gcs")), "transform", "--fleet", str(fleet),
         "--from", "line", "--to", "circle", "-n", str(N), "--altitude", "4", "--speedup", SPEEDUP, "--json", "--quiet", "--force",
         "--fault-clock-offset", "1@50", "--log", str(tmp_path / "run.mcap")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    try:
        port = _listening_port(orch, "10.77.0.1")
        probe = subprocess.run(
            ["ip", "netns", "exec", orch, sys.executable, "-c",
             "import socket, json; s = socket.create_connection(('10.77.0.1', %s), timeout=5); "
             "s.sendall(json.dumps({'type': 'hello', 'vehicle': 0, 'token': 'nope'}).encode() + b'\\n'); "
             "s.settimeout(5); print(repr(s.recv(4096)))" % port], capture_output=True, text=True, timeout=20)
        assert probe.stdout.strip() == "b''", probe  # closed, nothing sent
        out, err = gcs.communicate(timeout=240)
    finally:
        if gcs.poll() is None:
            gcs.kill()
    text = " ".join(err.split())  # the terminal wraps long lines
    assert gcs.returncode == 0, text[-3000:]
    s = json.loads(out)
    assert s["ok"] and s["collision_free"] and not s["lost_vehicles"], s
    assert "refused an agent hello for vehicle 0" in text and "wrong token" in text
    # every agent heard the others: over the bridge, from namespaces of their own
    assert s["udp"]["received"] > 0 and s["udp"]["dropped"].get("bad-mac", 0) == 0
    # the host whose clock runs 50 ms ahead is measured so (latency on the bridge: < 5 ms) and
    # named; the others are not; every agent flew the orchestrator's mission clock
    off = {int(k): v for k, v in s["clock_offsets_ms"].items()}
    assert set(off) == set(range(N))
    assert abs(off[1] - 50.0) < 5.0 and all(abs(off[i]) < 5.0 for i in (0, 2)), off
    assert "vehicle 1's agent host clock is +5" in text and s["clock_sync"] is True
