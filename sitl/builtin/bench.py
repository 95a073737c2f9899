"""Benchmark of the embedded simulator: N vehicles streaming telemetry to MAVSDK.

Measures what issue 4 targets: the time from launch until every vehicle reports MAVSDK health
OK (ready to arm), and the CPU the simulator processes use together while MAVSDK streams
telemetry at typical fleet rates (optionally while flying offboard setpoints at 20 Hz).
CPU time is read from /proc/<pid>/stat (Linux). ``python -m sitl.builtin.bench -n 13``.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from sitl.builtin import READY_PREFIX, serial0_port

REPO = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class SimBenchResult:
    """Figures of one run: ``ready_s`` per vehicle [s wall], CPU [% of one core]."""

    n: int
    speedup: float
    ready_s: tuple[float, ...]
    cpu_pct_per_vehicle: tuple[float, ...]
    cpu_pct_total: float
    measured_s: float
    flying: bool

    def to_dict(self) -> dict:
        return asdict(self)


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def _link(port: int, fly: bool):
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync, PositionNedYaw, VelocityNedYaw
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    t0 = time.monotonic()
    drone = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    await drone.add_any_connection(f"tcpout://127.0.0.1:{port}")
    system = await drone.first_autopilot(20.0)
    if system is None:
        raise RuntimeError(f"no autopilot on port {port}")
    tel = TelemetryAsync(system)
    await tel.set_rate_health(2.0)
    await tel.set_rate_position(10.0)
    await tel.set_rate_position_velocity_ned(10.0)
    await tel.set_rate_attitude_euler(10.0)
    await tel.set_rate_gps_info(5.0)
    await tel.set_rate_landed_state(2.0)
    await tel.set_rate_battery(1.0)
    async for h in tel.subscribe_health():
        if h.is_armable and h.is_global_position_ok and h.is_home_position_ok:
            break
    ready = time.monotonic() - t0
    if fly:
        act, off = ActionAsync(system), OffboardAsync(system)
        await act.arm()
        await act.set_takeoff_altitude(5.0)
        await act.takeoff()
        async for pv in tel.subscribe_position_velocity_ned():
            if pv.position.down_m < -4.7:
                break
        await off.set_position_velocity_ned(PositionNedYaw(5, 5, -5, 0), VelocityNedYaw(0, 0, 0, 0))
        await off.start()
    return drone, ready


async def _run(n: int, instance0: int, speedup: float, seconds: float,
               fly: bool) -> SimBenchResult:
    procs = [subprocess.Popen(
        [sys.executable, "-m", "sitl.builtin", "--instance", str(instance0 + i),
         "--sysid", str(i + 1), "--speedup", f"{speedup:g}"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        for i in range(n)]
    links = []
    try:
        for p in procs:
            for line in p.stdout:
                if line.startswith(READY_PREFIX):
                    break
        results = await asyncio.gather(*(_link(serial0_port(instance0 + i), fly)
                                         for i in range(n)))
        links = [d for d, _ in results]
        c0 = [_cpu_s(p.pid) for p in procs]
        w0 = time.monotonic()
        await asyncio.sleep(seconds)
        c1 = [_cpu_s(p.pid) for p in procs]
        wall = time.monotonic() - w0
        per = tuple(round(100.0 * (b - a) / wall, 2) for a, b in zip(c0, c1))
        return SimBenchResult(n, speedup, tuple(round(r, 2) for _, r in results), per,
                              round(sum(per), 2), round(wall, 2), fly)
    finally:
        for d in links:
            d.destroy()
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                p.kill()


def run_bench(n: int = 13, instance0: int = 100, speedup: float = 1.0, seconds: float = 20.0,
              fly: bool = False) -> SimBenchResult:
    """Launch ``n`` simulators (instances ``instance0``..), stream, measure; see module doc."""
    if n < 1 or seconds <= 0:
        raise ValueError("n must be >= 1 and seconds > 0")
    return asyncio.run(_run(n, instance0, speedup, seconds, fly))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sitl.builtin.bench")
    ap.add_argument("-n", type=int, default=13)
    ap.add_argument("--instance0", type=int, default=100)
    ap.add_argument("--speedup", type=float, default=1.0)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--fly", action="store_true", help="measure while flying offboard")
    a = ap.parse_args(argv)
    r = run_bench(a.n, a.instance0, a.speedup, a.seconds, a.fly)
    print(f"vehicles: {r.n}  speedup: {r.speedup:g}  flying: {r.flying}")
    print(f"ready (health OK) after: max {max(r.ready_s):.1f} s, min {min(r.ready_s):.1f} s")
    print(f"CPU total: {r.cpu_pct_total:.1f} % of one core over {r.measured_s:.0f} s "
          f"({r.cpu_pct_total / r.n:.2f} % per vehicle)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
