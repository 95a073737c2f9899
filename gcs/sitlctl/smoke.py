"""Fleet smoke test (library side of ``gcs sitl smoke``).

Start N vehicles (foreground, owned by this process), connect all with MAVSDK, wait for
health, GUIDED, arm, take off to 10 m, fly every vehicle 10 m east with position+velocity
setpoints, check arrival, land, stop. Phases run on all vehicles in parallel; if a phase fails
on some vehicles (a refusal, a timeout naming the vehicle and its STATUSTEXT, a process that
died), the others are landed and everything is stopped. Every vehicle gets a pass/fail line.
The benchmark (``gcs bench sitl``) is in :mod:`gcs.bench.sitl` and shares the helpers here.
"""

from __future__ import annotations

import asyncio
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from gcs.link.base import LinkConfig
from gcs.link.fleet import Fleet, FleetError
from core.frames import GeoPoint
from gcs.sitlctl.supervisor import plan_fleet, state_dir_default
from sitl.backend import VehicleBackend, VehicleExit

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


def new_run_dir(prefix: str) -> Path:
    """A fresh run folder ``<state dir>/<prefix>-<date>-<time>[-k]`` (not created)."""
    base = state_dir_default()
    d = base / time.strftime(f"{prefix}-%Y%m%d-%H%M%S")
    k = 1
    while d.exists():
        d = base / (time.strftime(f"{prefix}-%Y%m%d-%H%M%S") + f"-{k}")
        k += 1
    return d


def install_sigterm(task: asyncio.Task) -> None:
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
    install_sigterm(asyncio.current_task())  # type: ignore[arg-type]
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
    run_dir = new_run_dir("smoke")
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
