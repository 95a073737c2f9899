"""Fleet smoke test and the SITL benchmark (library side of ``gcs sitl smoke``/``gcs bench sitl``).

Smoke: start N vehicles (foreground, owned by this process), connect all with MAVSDK, wait for
health, GUIDED, arm, take off to 10 m, fly every vehicle 10 m east with position+velocity
setpoints, check arrival, land, stop. Phases run on all vehicles in parallel; if a phase fails
on some vehicles (a refusal, a timeout naming the vehicle and its STATUSTEXT, a process that
died), the others are landed and everything is stopped. Every vehicle gets a pass/fail line.

Bench: time from start to ready-to-arm for N vehicles, then the CPU the vehicle processes use
over a window while streaming telemetry to MAVSDK.
"""

from __future__ import annotations

import asyncio
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from core.errors import VehicleError
from gcs.link.base import LinkConfig
from gcs.link.fleet import Fleet, FleetError
from core.frames import GeoPoint
from gcs.sitlctl.supervisor import plan_fleet, state_dir_default
from sitl.backend import VehicleBackend, VehicleExit, proc_cpu_s

Progress = Callable[[str], None]


@dataclass
class VehicleResult:
    """Outcome of one vehicle in the smoke test."""

    index: int
    sysid: int
    port: int
    passed: bool = False
    reason: str = ""
    arrival_error_m: float | None = None

    def to_dict(self) -> dict:
        return {"index": self.index, "sysid": self.sysid, "port": self.port, "passed": self.passed,
                "reason": self.reason, "arrival_error_m": self.arrival_error_m}


@dataclass
class SmokeResult:
    backend: str
    n: int
    speedup: float
    run_dir: str
    vehicles: list[VehicleResult]
    #: phase name → wall seconds it took
    phases_s: dict[str, float] = field(default_factory=dict)
    total_s: float = 0.0

    @property
    def passed(self) -> bool:
        return all(v.passed for v in self.vehicles)

    def to_dict(self) -> dict:
        return {"backend": self.backend, "n": self.n, "speedup": self.speedup, "run_dir": self.run_dir,
                "passed": self.passed, "phases_s": {k: round(v, 3) for k, v in self.phases_s.items()},
                "total_s": round(self.total_s, 3), "vehicles": [v.to_dict() for v in self.vehicles]}


def _run_dir(prefix: str) -> Path:
    base = state_dir_default()
    d = base / time.strftime(f"{prefix}-%Y%m%d-%H%M%S")
    k = 1
    while d.exists():
        d = base / (time.strftime(f"{prefix}-%Y%m%d-%H%M%S") + f"-{k}")
        k += 1
    return d


def _install_sigterm(task: asyncio.Task) -> None:
    """SIGTERM cancels the main task like Ctrl-C does, so the same cleanup runs."""
    try:
        asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, task.cancel)
    except (NotImplementedError, RuntimeError):
        pass


async def _smoke(backend: VehicleBackend, plan, result: SmokeResult, progress: Progress, *,
                 alt_m: float, east_m: float, timeout_scale: float) -> None:
    specs = plan.specs
    n = len(specs)
    t0 = time.monotonic()
    _install_sigterm(asyncio.current_task())  # type: ignore[arg-type]
    fleet: Fleet | None = None
    exits: dict[int, VehicleExit] = {}

    def phase(name: str, t_start: float) -> None:
        result.phases_s[name] = time.monotonic() - t_start
        progress(f"{name}: {result.phases_s[name]:.1f} s")

    def on_exit(ex: VehicleExit) -> None:  # watcher thread
        exits[ex.spec.index] = ex
        progress(f"[red]{ex.message()}[/]")
        if fleet is not None:
            fleet.mark_lost(ex.spec.index, ex.message())

    def fail_from(exc: BaseException) -> None:
        failures = exc.failures if isinstance(exc, FleetError) else {i: exc for i in range(n)}
        for i, e in failures.items():
            if not result.vehicles[i].reason:
                result.vehicles[i].reason = str(e)

    ts = time.monotonic()
    progress(f"starting {n} vehicles ({backend.describe()}, speedup {specs[0].speedup:g})")
    backend.start(specs, Path(result.run_dir))  # main thread: parent-death signal stays valid
    backend.watch(on_exit)
    phase("start processes", ts)
    ts = time.monotonic()
    try:
        fleet = await Fleet.connect([s.port for s in specs], plan.frame, names=[s.name for s in specs],
                                    timeout_s=30.0 * timeout_scale, config=LinkConfig())
    except FleetError as exc:
        fail_from(exc)
        return
    for i, ex in exits.items():
        fleet.mark_lost(i, ex.message())
    phase("connect", ts)
    takeoff_s = (alt_m / 1.0 + 15.0) * timeout_scale
    try:
        ts = time.monotonic()
        await fleet.wait_healthy(90.0 * timeout_scale)
        phase("health (position estimate + home)", ts)
        ts = time.monotonic()
        await fleet.set_guided(10.0 * timeout_scale)
        await fleet.arm(60.0 * timeout_scale)
        phase("GUIDED + arm", ts)
        ts = time.monotonic()
        await fleet.takeoff(alt_m, takeoff_s)
        phase(f"takeoff to {alt_m:g} m", ts)
        ts = time.monotonic()
        homes = np.array([plan.frame.enu_from_geodetic(s.home) for s in specs])
        targets = np.column_stack([homes[:, 0] + east_m, homes[:, 1], np.full(n, homes[:, 2] + alt_m)])
        reports = await fleet.goto_enu(targets, speed_mps=2.0, tolerance_m=0.5, time_scale=specs[0].speedup,
                                       timeout_s=(east_m / 2.0 + 20.0) * timeout_scale)
        for i, r in enumerate(reports):
            result.vehicles[i].arrival_error_m = round(r.error_m, 3) if r else None
        phase(f"fly {east_m:g} m east", ts)
        ts = time.monotonic()
        await fleet.land(60.0 * timeout_scale)
        phase("land", ts)
        for v in result.vehicles:
            v.passed = not v.reason
    except FleetError as exc:
        fail_from(exc)
        ok = [i for i in range(n) if i not in exc.failures]
        for i in ok:
            result.vehicles[i].reason = f"aborted: {exc.op} failed on another vehicle"
        progress(f"[red]{exc}[/]")
        progress("landing the others")
        await fleet.land_all(60.0 * timeout_scale)
    finally:
        if fleet is not None:
            await fleet.close()
        result.total_s = time.monotonic() - t0


def run_smoke(n: int, *, backend: str = "auto", speedup: float = 1.0, origin: GeoPoint | None = None,
              ardupilot_path: str | None = None, first_instance: int = 0, alt_m: float = 10.0,
              east_m: float = 10.0, formation: str | None = None,
              progress: Progress = lambda s: None) -> SmokeResult:
    """Run the smoke test; returns per-vehicle results (never leaves a process behind)."""
    plan, be, message = plan_fleet(n, formation=formation, backend=backend, speedup=speedup, origin=origin,
                                   ardupilot_path=ardupilot_path, first_instance=first_instance)
    progress(message)
    if plan.homes_note and plan.homes_note != "under the formation":
        progress(f"homes: {plan.homes_note}")
    be.preflight(plan.specs)
    run_dir = _run_dir("smoke")
    result = SmokeResult(be.kind, n, speedup, str(run_dir),
                         [VehicleResult(s.index, s.sysid, s.port) for s in plan.specs])
    # Timeouts are in wall seconds; the simulators run `speedup` times faster, but real SITL
    # at speedup 1 needs ~45 s to be ready, so scale generously only below speedup 1.
    scale = max(1.0, 1.0 / speedup)
    t0 = time.monotonic()
    try:
        asyncio.run(_smoke(be, plan, result, progress, alt_m=alt_m, east_m=east_m, timeout_scale=scale))
    except (KeyboardInterrupt, asyncio.CancelledError):
        for v in result.vehicles:
            if not v.passed and not v.reason:
                v.reason = "interrupted"
        raise KeyboardInterrupt from None
    finally:
        ts = time.monotonic()
        be.stop()
        result.phases_s["stop processes"] = time.monotonic() - ts
        result.total_s = time.monotonic() - t0
    return result


# --------------------------------------------------------------------------------------------
# bench
# --------------------------------------------------------------------------------------------
@dataclass
class BenchResult:
    backend: str
    n: int
    speedup: float
    listen_s: float = 0.0
    connect_s: float = 0.0
    ready_to_arm_s: list[float] = field(default_factory=list)
    window_s: float = 0.0
    cpu_pct_per_vehicle: list[float] = field(default_factory=list)
    gcs_cpu_pct: float = 0.0
    telemetry_hz: float = 0.0

    @property
    def ready_max_s(self) -> float:
        return max(self.ready_to_arm_s) if self.ready_to_arm_s else float("nan")

    @property
    def cpu_total_pct(self) -> float:
        return float(sum(self.cpu_pct_per_vehicle))

    def to_dict(self) -> dict:
        return {"backend": self.backend, "n": self.n, "speedup": self.speedup,
                "listen_s": round(self.listen_s, 3), "connect_s": round(self.connect_s, 3),
                "ready_to_arm_max_s": round(self.ready_max_s, 3),
                "ready_to_arm_s": [round(x, 3) for x in self.ready_to_arm_s],
                "cpu_window_s": round(self.window_s, 2), "cpu_total_pct_of_one_core": round(self.cpu_total_pct, 1),
                "cpu_pct_per_vehicle": [round(x, 2) for x in self.cpu_pct_per_vehicle],
                "gcs_process_cpu_pct": round(self.gcs_cpu_pct, 1),
                "telemetry_position_hz_per_vehicle": round(self.telemetry_hz, 1),
                "targets": {"ready_to_arm_s": 10.0, "cpu_total_pct": 50.0}}


async def _bench(be: VehicleBackend, plan, res: BenchResult, run_dir: Path, window_s: float,
                 progress: Progress) -> None:
    import os

    specs = plan.specs
    _install_sigterm(asyncio.current_task())  # type: ignore[arg-type]
    t0 = time.monotonic()
    be.start(specs, run_dir)
    res.listen_s = time.monotonic() - t0
    progress(f"{len(specs)} processes listening after {res.listen_s:.2f} s")
    fleet = await Fleet.connect([s.port for s in specs], plan.frame, names=[s.name for s in specs], timeout_s=30.0)
    try:
        res.connect_s = time.monotonic() - t0
        progress(f"connected after {res.connect_s:.2f} s")
        ready: dict[int, float] = {}
        deadline = time.monotonic() + 120.0
        while len(ready) < len(specs) and time.monotonic() < deadline:
            for i, t in enumerate(fleet.telemetry()):
                if i not in ready and t.armable and t.healthy:
                    ready[i] = time.monotonic() - t0
            await asyncio.sleep(0.05)
        if len(ready) < len(specs):
            missing = [fleet.links[i].name for i in range(len(specs)) if i not in ready]
            raise VehicleError(f"not ready to arm within 120 s: {', '.join(missing[:3])}")
        res.ready_to_arm_s = [ready[i] for i in range(len(specs))]
        progress(f"all ready to arm after {res.ready_max_s:.2f} s")
        progress(f"measuring CPU for {window_s:g} s while streaming telemetry")
        pids = [p.pid for p in be.procs]
        cpu0 = [proc_cpu_s(pid) or 0.0 for pid in pids]
        me0 = os.times()
        counts0 = [getattr(l, "_t_local_s", 0.0) for l in fleet.links]
        n_updates = [0] * len(specs)
        last_t = list(counts0)
        w0 = time.monotonic()
        while time.monotonic() - w0 < window_s:
            await asyncio.sleep(0.02)
            for i, link in enumerate(fleet.links):
                t = getattr(link, "_t_local_s", 0.0)
                if t != last_t[i]:
                    n_updates[i] += 1
                    last_t[i] = t
        res.window_s = time.monotonic() - w0
        cpu1 = [proc_cpu_s(pid) or 0.0 for pid in pids]
        me1 = os.times()
        res.cpu_pct_per_vehicle = [100.0 * (b - a) / res.window_s for a, b in zip(cpu0, cpu1)]
        res.gcs_cpu_pct = 100.0 * ((me1.user - me0.user) + (me1.system - me0.system)) / res.window_s
        res.telemetry_hz = sum(n_updates) / len(specs) / res.window_s
    finally:
        await fleet.close()


def run_bench(n: int = 13, *, backend: str = "builtin", speedup: float = 1.0, window_s: float = 20.0,
              ardupilot_path: str | None = None, first_instance: int = 0,
              progress: Progress = lambda s: None) -> BenchResult:
    """Ready-to-arm time and vehicle CPU for ``n`` vehicles (see module doc)."""
    plan, be, message = plan_fleet(n, backend=backend, speedup=speedup, ardupilot_path=ardupilot_path,
                                   first_instance=first_instance)
    progress(message)
    be.preflight(plan.specs)
    res = BenchResult(be.kind, n, speedup)
    try:
        asyncio.run(_bench(be, plan, res, _run_dir("bench"), window_s, progress))
    except asyncio.CancelledError:
        raise KeyboardInterrupt from None
    finally:
        be.stop()
    return res
