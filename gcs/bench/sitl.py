"""``gcs bench sitl``: launch-to-ready time and vehicle CPU of N simulated vehicles (library half).

* Ready: per vehicle, wall time from its own launch (``Popen``) until MAVSDK reports health OK
  and armable, so boot, port listening and the MAVSDK connection are all inside the figure.
* CPU: each vehicle process's own accounting (utime + stime, /proc/<pid>/stat), sampled every
  :data:`CPU_SAMPLE_PERIOD_S` over a window while MAVSDK streams telemetry; a simulator process
  serving several vehicles is split evenly among them. A vehicle that exits
  during the window is reported (which one, exit code, CPU up to its last reading) and the result
  fails; per-vehicle averages are over the survivors only.
* ``gcs bench sitl-packing`` (:mod:`gcs.bench.simcpu`) compares one process per vehicle with
  packed processes at 13/50/100 vehicles under a MAVSDK-like client load.
"""

from __future__ import annotations

import asyncio
import math
import os
import signal
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from core.errors import SitlError, VehicleError
from gcs.link.fleet import Fleet
from gcs.sitlctl.smoke import Progress, install_sigterm, new_run_dir
from gcs.sitlctl.supervisor import plan_fleet
from sitl.backend import VehicleBackend, VehicleExit, VehicleProc, proc_cpu_s

#: Seconds between two readings of every vehicle's CPU accounting during the window.
CPU_SAMPLE_PERIOD_S = 0.2
#: Seconds to wait for every vehicle to be ready to arm.
READY_TIMEOUT_S = 120.0


@dataclass(frozen=True)
class VehicleCpu:
    """CPU one vehicle process used over the window, from its own accounting."""

    index: int
    name: str
    pid: int
    #: CPU time used within the window in [s] (up to its last reading if it died).
    cpu_s: float
    #: Wall time the reading covers in [s]: the whole window, or up to its last reading.
    measured_s: float
    #: Exit code if the process exited during the window (negative: killed by that signal).
    exit_code: int | None = None
    #: Seconds into the window when its exit was seen.
    died_after_s: float | None = None

    @property
    def died(self) -> bool:
        return self.exit_code is not None

    @property
    def cpu_pct(self) -> float:
        """Mean CPU over what was measured in [% of one core] (nan if nothing was)."""
        return 100.0 * self.cpu_s / self.measured_s if self.measured_s > 0 else math.nan

    def describe_exit(self) -> str:
        """One line: which vehicle died, how, when, and its CPU up to then."""
        if self.exit_code is None:
            return f"{self.name} ran the whole window"
        how = (f"killed by {signal.Signals(-self.exit_code).name}" if self.exit_code < 0
               else f"exited with code {self.exit_code}")
        return (f"{self.name} (pid {self.pid}) {how} {self.died_after_s:.1f} s into the window "
                f"({self.cpu_s:.2f} s CPU until its last reading)")

    def to_dict(self) -> dict:
        return {"index": self.index, "name": self.name, "pid": self.pid, "cpu_s": round(self.cpu_s, 3),
                "measured_s": round(self.measured_s, 3), "cpu_pct": round(self.cpu_pct, 2),
                "exit_code": self.exit_code,
                "died_after_s": None if self.died_after_s is None else round(self.died_after_s, 2)}


class CpuWindow:
    """CPU of several processes over one window, from each process's own accounting.

    Every :meth:`sample` reads each still-running process and keeps the reading, so a process
    that exits mid-window is counted up to its last reading (its exit is seen right after a
    reading, when its zombie still holds its final figures), never as zero.

    Parameters
    ----------
    procs : (name, pid) of each process, in index order.
    exit_code : index → exit code, or None while it runs.
    read_cpu_s : pid → utime + stime in [s], or None once the process is gone.
    clock_s : monotonic clock in [s].
    """

    def __init__(self, procs: Sequence[tuple[str, int]], exit_code: Callable[[int], int | None], *,
                 read_cpu_s: Callable[[int], float | None] = proc_cpu_s,
                 clock_s: Callable[[], float] = time.monotonic) -> None:
        self._procs = list(procs)
        self._exit_code = exit_code
        self._read = read_cpu_s
        self._clock = clock_s
        self.t0_s = clock_s()
        self.t_end_s: float | None = None
        self._cpu0 = [read_cpu_s(pid) for _, pid in self._procs]
        self._last = list(self._cpu0)
        self._t_last = [self.t0_s if c is not None else None for c in self._cpu0]
        self._exits: dict[int, tuple[int, float]] = {}
        self._note_exits(self.t0_s)

    def _note_exits(self, now_s: float) -> list[int]:
        new = []
        for i in range(len(self._procs)):
            if i not in self._exits:
                rc = self._exit_code(i)
                if rc is not None:
                    self._exits[i] = (rc, now_s - self.t0_s)
                    new.append(i)
        return new

    def sample(self) -> list[int]:
        """Read every running process; returns the indices seen to have exited since last time."""
        now = self._clock()
        for i, (_, pid) in enumerate(self._procs):
            if i in self._exits:
                continue
            c = self._read(pid)  # before asking for the exit code: a zombie still answers
            if c is not None:
                self._last[i], self._t_last[i] = c, now
        return self._note_exits(now)

    def finish(self) -> list[VehicleCpu]:
        """Last sample, then each process's figures over the window."""
        self.sample()
        self.t_end_s = self._clock()
        out = []
        for i, (name, pid) in enumerate(self._procs):
            c0, c1, t1 = self._cpu0[i], self._last[i], self._t_last[i]
            rc, after = self._exits.get(i, (None, None))
            measured = (self.t_end_s if rc is None else (t1 if t1 is not None else self.t0_s)) - self.t0_s
            cpu = (c1 - c0) if c0 is not None and c1 is not None else 0.0
            out.append(VehicleCpu(i, name, pid, cpu, measured, rc, after))
        return out


@dataclass
class BenchResult:
    backend: str
    n: int
    speedup: float
    listen_s: float = 0.0
    connect_s: float = 0.0
    #: Per vehicle: its launch (Popen) to MAVSDK health OK + armable, in [s wall].
    ready_to_arm_s: list[float] = field(default_factory=list)
    window_s: float = 0.0
    vehicles_cpu: list[VehicleCpu] = field(default_factory=list)
    gcs_cpu_pct: float = 0.0
    #: LOCAL_POSITION_NED updates per surviving vehicle in [Hz].
    telemetry_hz: float = 0.0

    @property
    def dead(self) -> list[VehicleCpu]:
        """Vehicles whose process exited during the window."""
        return [v for v in self.vehicles_cpu if v.died]

    @property
    def alive(self) -> list[VehicleCpu]:
        return [v for v in self.vehicles_cpu if not v.died]

    @property
    def passed(self) -> bool:
        """Every vehicle measured and still running at the end of the window."""
        return len(self.vehicles_cpu) == self.n and not self.dead

    @property
    def ready_max_s(self) -> float:
        return max(self.ready_to_arm_s) if self.ready_to_arm_s else float("nan")

    @property
    def cpu_total_pct(self) -> float:
        """CPU all vehicle processes used in the window (dead ones up to their exit) [% of one core]."""
        if self.window_s <= 0:
            return math.nan
        return 100.0 * sum(v.cpu_s for v in self.vehicles_cpu) / self.window_s

    @property
    def cpu_mean_pct(self) -> float:
        """Mean CPU of a surviving vehicle [% of one core] (nan if none survived)."""
        a = self.alive
        return sum(v.cpu_pct for v in a) / len(a) if a else math.nan

    @property
    def cpu_max_pct(self) -> float:
        """Highest CPU of a surviving vehicle [% of one core] (nan if none survived)."""
        a = self.alive
        return max(v.cpu_pct for v in a) if a else math.nan

    def to_dict(self) -> dict:
        def r(x: float, nd: int) -> float | None:
            return None if math.isnan(x) else round(x, nd)

        return {"backend": self.backend, "n": self.n, "speedup": self.speedup, "passed": self.passed,
                "listen_s": round(self.listen_s, 3), "connect_s": round(self.connect_s, 3),
                "ready_clock": "each vehicle's launch (Popen) to MAVSDK health OK + armable",
                "ready_to_arm_max_s": r(self.ready_max_s, 3),
                "ready_to_arm_s": [round(x, 3) for x in self.ready_to_arm_s],
                "cpu_window_s": round(self.window_s, 2), "cpu_total_pct_of_one_core": r(self.cpu_total_pct, 1),
                "cpu_pct_per_vehicle": [None if v.died else round(v.cpu_pct, 2) for v in self.vehicles_cpu],
                "cpu_mean_pct_per_surviving_vehicle": r(self.cpu_mean_pct, 2),
                "vehicles_died": len(self.dead), "dead_vehicles": [v.to_dict() for v in self.dead],
                "gcs_process_cpu_pct": round(self.gcs_cpu_pct, 1),
                "telemetry_position_hz_per_vehicle": round(self.telemetry_hz, 1),
                "targets": {"ready_to_arm_s": 10.0, "cpu_total_pct": 50.0}}


def _exit_error(proc: VehicleProc, returncode: int, when: str) -> SitlError:
    ex = VehicleExit(proc.spec, proc.pid, returncode, time.monotonic() - proc.started_s, proc.tail())
    return SitlError(f"{ex.message()} ({when})")


async def _bench(be: VehicleBackend, plan, res: BenchResult, run_dir: Path, window_s: float,
                 progress: Progress, on_window_start: Callable[[Sequence[VehicleProc]], None] | None) -> None:
    specs = plan.specs
    install_sigterm(asyncio.current_task())  # type: ignore[arg-type]
    t0 = time.monotonic()
    be.start(specs, run_dir)
    procs = list(be.procs)
    res.listen_s = time.monotonic() - t0
    progress(f"{len(specs)} processes listening after {res.listen_s:.2f} s")
    fleet = await Fleet.connect([s.port for s in specs], plan.frame, names=[s.name for s in specs], timeout_s=30.0)
    try:
        res.connect_s = time.monotonic() - t0
        progress(f"connected after {res.connect_s:.2f} s")
        ready: dict[int, float] = {}
        deadline = time.monotonic() + READY_TIMEOUT_S
        while len(ready) < len(specs) and time.monotonic() < deadline:
            for i, t in enumerate(fleet.telemetry()):
                if i not in ready and t.armable and t.healthy:
                    ready[i] = time.monotonic() - procs[i].started_s  # from its Popen: boot included
            for p in procs:
                rc = p.returncode
                if rc is not None:
                    raise _exit_error(p, rc, "before it was ready to arm")
            await asyncio.sleep(0.05)
        if len(ready) < len(specs):
            missing = [fleet.links[i].name for i in range(len(specs)) if i not in ready]
            raise VehicleError(f"not ready to arm within {READY_TIMEOUT_S:.0f} s: {', '.join(missing[:3])}")
        res.ready_to_arm_s = [ready[i] for i in range(len(specs))]
        progress(f"all ready to arm {res.ready_max_s:.2f} s after launch")
        progress(f"measuring CPU for {window_s:g} s while streaming telemetry")
        if on_window_start is not None:
            on_window_start(procs)
        # vehicles packed into one simulator process share its CPU: each is given its part
        share = {pid: sum(1 for q in procs if q.pid == pid) for pid in {p.pid for p in procs}}

        def read_share_s(pid: int) -> float | None:
            c = proc_cpu_s(pid)
            return None if c is None else c / share[pid]

        cpu = CpuWindow([(p.spec.name, p.pid) for p in procs], lambda i: procs[i].returncode,
                        read_cpu_s=read_share_s)
        me0 = os.times()
        last_t = [getattr(l, "_t_local_s", 0.0) for l in fleet.links]
        n_updates = [0] * len(specs)
        w0 = next_sample = time.monotonic()
        while time.monotonic() - w0 < window_s:
            await asyncio.sleep(0.02)
            for i, link in enumerate(fleet.links):
                t = getattr(link, "_t_local_s", 0.0)
                if t != last_t[i]:
                    n_updates[i] += 1
                    last_t[i] = t
            if time.monotonic() >= next_sample:
                next_sample += CPU_SAMPLE_PERIOD_S
                for i in cpu.sample():
                    msg = _exit_error(procs[i], procs[i].returncode, "during the CPU window")
                    progress(f"[red]{msg}[/]")
                    fleet.mark_lost(i, str(msg))
        res.vehicles_cpu = cpu.finish()
        res.window_s = cpu.t_end_s - cpu.t0_s
        me1 = os.times()
        res.gcs_cpu_pct = 100.0 * ((me1.user - me0.user) + (me1.system - me0.system)) / res.window_s
        alive = [v.index for v in res.alive]
        res.telemetry_hz = sum(n_updates[i] for i in alive) / len(alive) / res.window_s if alive else 0.0
    finally:
        await fleet.close()


def run_bench(n: int = 13, *, backend: str = "builtin", speedup: float = 1.0, window_s: float = 20.0,
              ardupilot_path: str | None = None, first_instance: int = 0,
              progress: Progress = lambda s: None,
              on_window_start: Callable[[Sequence[VehicleProc]], None] | None = None) -> BenchResult:
    """Ready-to-arm time and vehicle CPU for ``n`` vehicles (see module doc).

    ``on_window_start(procs)`` is called as the CPU window opens (tests use it to kill one).
    """
    plan, be, message = plan_fleet(n, backend=backend, speedup=speedup, ardupilot_path=ardupilot_path,
                                   first_instance=first_instance)
    progress(message)
    be.preflight(plan.specs)
    res = BenchResult(be.kind, n, speedup)
    try:
        asyncio.run(_bench(be, plan, res, new_run_dir("bench"), window_s, progress, on_window_start))
    except asyncio.CancelledError:
        raise KeyboardInterrupt from None
    finally:
        be.stop()
    return res
