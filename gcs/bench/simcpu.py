"""``gcs bench sitl-packing``: simulator CPU per vehicle, one process per vehicle against packed.

For each fleet size (13, 50, 100 by default) and each way of running the embedded simulator
(``vehicles_per_process=1``, then the default packing), in one run:

1. start the fleet (:class:`sitl.backend.BuiltinBackend`), connect a MAVSDK-like client to every
   vehicle (:class:`gcs.bench.simload.LoadClient`: the streams ``MavsdkLink`` requests, a GCS
   heartbeat; one selector loop, no ``mavsdk_server`` per vehicle) and wait until every vehicle
   streams its local position;
2. **idle**: measure the simulators' CPU over the window, connected and streaming, on the ground;
3. **hover**: GUIDED, arm, take off to 10 m, then a position+velocity setpoint 20 times a second
   per vehicle (as MAVSDK's offboard re-sends it); measure again once all hover.

CPU is each simulator process's own accounting (utime + stime from /proc) over the window,
summed over the processes and divided by the vehicles: % of one core per vehicle. The client's
own CPU (this process) is reported apart: it is not the simulators'. ``sim rate`` is the slowest
vehicle's simulated seconds per wall second in the window (from its LOCAL_POSITION_NED
``time_boot_ms``): below the speedup means that simulator was starved and let time slip.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

from core.errors import SitlError
from core.frames import FleetFrame, GeoPoint, homes_for_formation
from gcs.bench.simload import LoadClient
from sitl.backend import BuiltinBackend, make_specs, proc_cpu_s

Progress = Callable[[str], None]
ORIGIN = GeoPoint(-35.363261, 149.165230, 584.0)
HOVER_ALT_M = 10.0


@dataclass(frozen=True)
class PackingRow:
    """One fleet size, one way of running the simulators, one phase."""

    n: int
    layout: str                 #: "one per vehicle" or "packed"
    processes: int
    phase: str                  #: "idle" or "hover"
    window_s: float
    sim_cpu_pct_per_vehicle: float   #: simulators' CPU / vehicles [% of one core]
    sim_cpu_pct_total: float         #: all simulator processes [% of one core]
    client_cpu_pct: float            #: this process (the MAVLink client) [% of one core]
    sim_rate_min: float              #: slowest vehicle's simulated s per wall s (nan: none)
    vehicles_measured: int           #: vehicles that streamed in the window (hover: hovering)
    load_avg_1min: float             #: the machine's load average when the window closed

    def to_dict(self) -> dict:
        d = asdict(self)
        for k, v in d.items():
            if isinstance(v, float):
                d[k] = None if math.isnan(v) else round(v, 3)
        return d


def _grid(n: int, spacing_m: float = 5.0) -> list[list[float]]:
    cols = math.ceil(math.sqrt(n))
    return [[spacing_m * (i % cols), spacing_m * (i // cols), 0.0] for i in range(n)]


def _window(backend: BuiltinBackend, client: LoadClient, window_s: float) -> tuple[float, float, float, int]:
    """(simulators' CPU s, client CPU s, wall s, vehicles whose rate was measured); the rate
    itself is read from the client afterwards."""
    pids = sorted({p.pid for p in backend.procs})
    cpu0 = {pid: proc_cpu_s(pid) for pid in pids}
    me0 = os.times()
    t0 = time.monotonic()
    client.open_window()
    client.pump(window_s)
    client.close_window()
    wall = time.monotonic() - t0
    me1 = os.times()
    cpu1 = {pid: proc_cpu_s(pid) for pid in pids}
    dead = [pid for pid in pids if cpu1[pid] is None]
    if dead:
        raise SitlError(f"simulator process(es) {dead} ended during the window")
    sims = sum(cpu1[pid] - cpu0[pid] for pid in pids)
    mine = (me1.user - me0.user) + (me1.system - me0.system)
    return sims, mine, wall, sum(1 for v in client.vehicles if v.sim_rate() is not None)


def bench_layout(n: int, per_process: int | None, *, window_s: float, speedup: float, first_instance: int,
                 run_dir: Path, progress: Progress) -> list[PackingRow]:
    """Idle and hover rows for ``n`` vehicles with ``per_process`` vehicles per process
    (None: the backend's default packing)."""
    frame = FleetFrame(ORIGIN)
    specs = make_specs(homes_for_formation(frame, _grid(n)), speedup=speedup, first_instance=first_instance)
    backend = BuiltinBackend(vehicles_per_process=per_process)
    layout = "one per vehicle" if per_process == 1 else "packed"
    rows: list[PackingRow] = []
    t0 = time.monotonic()
    backend.start(specs, run_dir)
    try:
        n_proc = len({p.pid for p in backend.procs})
        progress(f"{n} vehicles, {layout}: {n_proc} processes listening after {time.monotonic() - t0:.1f} s")
        client = LoadClient([s.port for s in specs])
        try:
            client.pump(0.5)
            client.request_streams()
            deadline = time.monotonic() + 60.0
            while not all(v.ekf_ready for v in client.vehicles):
                if time.monotonic() > deadline:
                    missing = sum(1 for v in client.vehicles if not v.ekf_ready)
                    raise SitlError(f"{missing} of {n} vehicles sent no position within 60 s")
                client.pump(0.5)
            client.pump(2.0)
            for phase in ("idle", "hover"):
                if phase == "hover":
                    client.start_hover(HOVER_ALT_M)
                    deadline = time.monotonic() + 90.0
                    while client.hovering() < n and time.monotonic() < deadline:
                        client.pump(0.5)
                    progress(f"{n} vehicles, {layout}: {client.hovering()} hovering")
                    client.pump(2.0)
                progress(f"{n} vehicles, {layout}: measuring {phase} for {window_s:g} s")
                sims_s, mine_s, wall_s, measured = _window(backend, client, window_s)
                rates = [r for v in client.vehicles if (r := v.sim_rate()) is not None]
                rows.append(PackingRow(
                    n, layout, n_proc, phase, wall_s, 100.0 * sims_s / wall_s / n, 100.0 * sims_s / wall_s,
                    100.0 * mine_s / wall_s, min(rates) if rates else math.nan,
                    client.hovering() if phase == "hover" else measured, os.getloadavg()[0]))
        finally:
            client.close()
    finally:
        backend.stop()
    return rows


def run_packing_bench(counts: Sequence[int] = (13, 50, 100), *, window_s: float = 20.0, speedup: float = 1.0,
                      first_instance: int = 300, run_dir: Path | None = None,
                      progress: Progress = lambda s: None) -> list[PackingRow]:
    """Both layouts for every fleet size in ``counts``, one after the other in this process."""
    from gcs.sitlctl.smoke import new_run_dir

    run_dir = Path(run_dir) if run_dir is not None else new_run_dir("bench-packing")
    rows: list[PackingRow] = []
    for n in counts:
        for per in (1, None):
            sub = run_dir / f"n{n}-{'single' if per == 1 else 'packed'}"
            rows += bench_layout(n, per, window_s=window_s, speedup=speedup, first_instance=first_instance,
                                 run_dir=sub, progress=progress)
            time.sleep(1.0)   # let the ports of the last fleet go
    return rows
