"""Preflight capacity: can this machine fly N vehicles at speedup X?

The estimate is the CPU the run will need, from measured per-event costs, against the cores this
process may use. A vehicle costs a fixed share of a core plus a share per unit of speedup X, for its agent and
for its simulator, plus ``5·X·(N−1)`` received predictions a second for its agent; the
orchestrator a fixed share plus a share per vehicle and unit of X (:class:`CostModel`, fitted to
runs on the reference machine: a 2-core VM of the project's CI kind). :func:`machine_speed`
times a DMPC step and a datagram decode here (CPU time, ~0.6 s; a reading is re-used on this host
for 10 minutes) and scales every cost by the ratio to the reference machine's (trusted up to
×1.5, see :func:`estimate`). A fleet fits when its
demand is at most the usable share of the cores (:meth:`CostModel.usable`): above that,
measured on the reference machine, DMPC steps start to be late (13 vehicles at speedup 1: 1.0
cores, 0 late steps; 25: 2.0 cores, 3–5 % late; 40: 3.2 cores, 28 % late and a collision).

Other work on the machine counts too (:func:`other_load`: the runnable tasks and the cores they
use while this process sleeps, ~0.25 s). The usable cores are shared out as Linux's fair
scheduler shares the cores, by water-filling (:func:`fair_shares`): a process that needs less
than an equal share gets what it needs, the others split the rest (a busy loop wants a whole
core). A fleet fits when every one of its agent and simulator processes gets what it needs. So
many small processes fit beside CPU hogs where a few big ones do not: with two busy loops on the
2 cores, 13 vehicles (27 small processes) flew with 0 late steps, while 40 (two agent processes
of 20, which the estimate passed as 1.4–1.6 cores of 1.6 when it did not look at the load) ran
6–14 % late, and 2 runs in 7 came to 1.14 and 1.38 m.

A packed agent process (beyond 16 vehicles) runs its agents' steps one after another on one
event loop, and at a leg's start all of them re-plan against every conflict at once. So no agent
process's steps may need more than :attr:`CostModel.agent_process_steps_max` (40 vehicles in two
processes of 20 ran a third of their first window's steps late while the machine had cores
spare), and beside other work its steps count :attr:`CostModel.packed_burst_factor` times. Past
either, the run is over capacity: refused, or with ``--force`` started slowed (as far as its
steps fit) with each leg at the governor's floor.
"""

from __future__ import annotations

import math
import os
import time
import dataclasses
from dataclasses import dataclass
from typing import Callable

import numpy as np

from core.errors import ConfigError
from sitl.backend import auto_vehicles_per_process


@dataclass(frozen=True)
class CostModel:
    """CPU per vehicle on the reference machine [cores], linear in the speedup X, fitted to the
    run summaries of ``gcs transform`` (agents / simulators / orchestrator, % of a core):
    13 vehicles at X = 1: 5.0 / 2.0 / 11 (all); 4 at X = 4: 12.3 / 4.8 / 17; 6 at X = 6:
    13.5 / 5.4 / 23; 4 at X = 8: 16.8 / 7.3 / 25. Received predictions are counted apart, as
    they grow with the fleet. The usable share of the cores falls with the speedup, as a step's
    wall period shrinks and scheduling jitter makes it late: 13 vehicles on ArduPilot SITL at
    X = 1 (1.39 cores measured) flew with 0 late steps, 6 on the embedded simulator at X = 6
    (1.36 cores) had 7.9 % late steps."""

    def usable(self, speedup: float) -> float:
        """Usable share of the cores at ``speedup`` (at least half)."""
        return max(0.5, self.usable_share - self.usable_drop_per_x * max(speedup - 1.0, 0.0))

    agent_fixed: float = 0.033  #: an agent's cores at any speedup (asyncio, MAVSDK, reports)
    agent_per_x: float = 0.017  #: ... plus this per unit of speedup
    datagram_cpu_s: float = 20e-6  #: one received prediction (decode, HMAC, bookkeeping) [CPU s]
    builtin_fixed: float = 0.013  #: embedded simulator's cores at any speedup ...
    builtin_per_x: float = 0.0075  #: ... plus this per unit of speedup
    ardupilot_fixed: float = 0.032  #: arducopter SITL (5.2 % of a core each at X = 1, 13 M→A) ...
    ardupilot_per_x: float = 0.020
    #: the orchestrator's own cores ... (0.7 / 0.5 / 0.44 % of a core per vehicle at 13 / 25 / 50,
    #: stop 27: 4.5 % + 0.4 % per vehicle, ×1.1 for the ×0.9 reading; was 3 % + 0.6 %)
    orch_fixed: float = 0.045
    orch_per_vehicle_x: float = 0.004  #: ... plus this per vehicle and unit of speedup
    #: an agent process's DMPC steps at most [cores] (the part of its agents' cost that slows
    #: down with the fleet: per unit of speedup and datagrams): its event loop runs its agents'
    #: steps one after another, and at a leg's start all of them re-plan against every conflict
    #: at once. Measured (stop 27, grid -> O, two agent processes, machine ×0.88–0.91): 25
    #: vehicles (~0.08 cores of steps each) 0 % late; 40 (0.14) 33 % of the first window's steps
    #: late with cores to spare, and 41–48 % of the first windows' beside a busy loop; 50 (0.18)
    #: 3.3 % late, lateness p99 182 ms. Beyond this the run is over capacity: refused, or with
    #: --force started slowed (as far as the steps fit) and each leg at the governor's floor (50
    #: so: 0 % late, 2.70 / 2.56 m)
    agent_process_steps_max: float = 0.1
    #: beside other work a packed agent process needs this times its steps' average (the part
    #: that slows down with the fleet): its agents' steps come in a burst each period, and a busy
    #: loop takes what it is given.
    #: Beside two busy loops 40 vehicles in two processes of 20 ran 6–14 % late (2 runs in 7
    #: below r_min); beside one, 40 (0.40 cores each, measured) ran 41–48 % late in the first
    #: windows. Fitted so that those do not fit and 20 beside one busy loop, or 32 beside two
    #: light tasks of 0.1 core, do
    packed_burst_factor: float = 1.8
    usable_share: float = 0.8  #: of the cores at X = 1; beyond it steps start to be late ...
    usable_drop_per_x: float = 0.025  #: ... less this per unit of speedup above 1 (shorter periods)
    #: packed agents (gcs.live.orchestrator.auto_agents_per_process: beyond 16 vehicles, one
    #: process per core): one interpreter, loop and decode cache for many. The fixed share is
    #: what does not slow down with the fleet (setpoints, telemetry, reports, MAVSDK's threads):
    #: 0.010 had a fleet forced to the governor's floor read as fitting that did not (90
    #: vehicles at 20 % used 1.52 % of a core per agent, 1.83 cores in all, 7.7 % late, 1.42 m);
    #: fitted to that run and to 40 at full speed (2.23 %/vehicle), machine ×0.61
    #:
    #: Refitted at stop 27 (the hot-started QP, core.active_set), machine read ×0.89–0.92:
    #: packed agents 1.7 % of a core per vehicle at 25 and 2.0 % at 50 (full speed), 1.52 % at
    #: 90 slowed to 20 %. So most of a packed agent's cost does not slow down: fixed 1.45 %,
    #: 0.55 % per unit of speedup, plus its datagrams (each 10 µs: half of 20, decoded once per
    #: process). The fit before (1.9 % fixed + the solo agent's 1.7 % per unit) said 3.8 % at
    #: 50, twice what was measured, and refused 50 vehicles even slowed to the floor.
    agent_packed_fixed: float = 0.0145
    agent_packed_per_x: float = 0.0055
    datagram_packed_share: float = 0.5  #: ... and each datagram decoded once per process
    #: the embedded simulator beyond one vehicle per core: one process for many (sitl.backend),
    #: 0.6 / 0.5 / 0.3 % of a core per vehicle at 13 / 25 / 50 (gcs bench live, stop 27), 0.31
    #: at 90: 6.5 % + 0.275 % per vehicle (it was 6.5 % + 0.4 %, fitted to 0.7 / 0.6 / 0.4)
    builtin_packed_fixed: float = 0.065  #: cores of the packed process at any size ...
    builtin_packed_per_vehicle_x: float = 0.00275  #: ... plus this per vehicle and unit of speedup
    ref_step_cpu_s: float = 1.2e-3  #: :func:`machine_speed`'s DMPC step, reference machine [CPU s]
    #: :func:`machine_speed`'s decode, reference machine [CPU s]: 14.5 µs since the wire format
    #: grew (tubes, the far flag); 10 µs before, which read this VM as ×1.4-1.5 while its DMPC
    #: step read ×0.92-0.99, and refused 13 vehicles on ArduPilot SITL that flew on 1.24 cores
    ref_datagram_cpu_s: float = 14.5e-6
    #: each DMPC step's CPU beyond the paper's planner [CPU s, reference machine]
    #: (:meth:`for_planner`: :data:`MODEL_STEP_EXTRA_CPU_S`, :data:`PLANES_STEP_EXTRA_CPU_S`)
    step_extra_cpu_s: float = 0.0

    def for_planner(self, autopilot_model: bool, rows: str) -> "CostModel":
        """This model for a fleet planning with an autopilot model or not, and with the collision
        rows ``rows`` (core.dmpc.COLLISION_ROWS)."""
        extra = (MODEL_STEP_EXTRA_CPU_S if autopilot_model else 0.0) + (PLANES_STEP_EXTRA_CPU_S if rows == "planes" else 0.0)
        return dataclasses.replace(self, step_extra_cpu_s=extra)


COSTS = CostModel()

#: The planner's CPU a DMPC step beyond the paper's planner [CPU s, reference machine], counted
#: in the demand: with an autopilot model (its 21-state closed-loop prediction) and with the
#: planes' rows (a row at every conflicting step, up to 30 neighbours). Measured on the embedded
#: simulator, grid -> O, machine ×0.91-0.92 (gcs bench live, packed agents at 25 vehicles,
#: % of a core per vehicle / step solve p50): paper's planner 1.99 % / 1.35 ms, the model 2.33 % /
#: 2.59 ms, the model and the planes 2.47 % / 2.52 ms; at 50 (slowed to the governor's floor) the
#: model's step p50 3.34 against 2.38 ms. So 0.7 ms more CPU a step with the model, 0.3 ms more
#: with the planes on top. Solo agents at 13 showed no difference in CPU (3.75-4.0 % either way,
#: the model's fleets arrive sooner). Not counted in an agent process's steps
#: (:attr:`CostModel.agent_process_steps_max`, fitted to the paper's planner): at full speed
#: (--no-governor) fleets of 30, 36 and 40 with the model and the planes, in two processes, had
#: 0 % late steps (lateness p99 7, 10, 120 ms)
MODEL_STEP_EXTRA_CPU_S = 0.75e-3
PLANES_STEP_EXTRA_CPU_S = 0.3e-3


#: up to this many vehicles on one machine, each agent has its own process (as on companion
#: computers); beyond it, one process per core carries them (auto_agents_per_process)
SOLO_AGENTS_MAX = 16


#: ... and beside ArduPilot SITL, whose arducopter processes take ~5.8 % of a core each: 13
#: agents in 13 processes had a step p99 of 96 ms, in 2 processes of 7 of 13.9 ms (2.01 m apart)
SOLO_AGENTS_MAX_ARDUPILOT = 8


def auto_agents_per_process(n_local: int, cores: int, backend: str = "builtin") -> int:
    """Agents per process when not told: one each up to :data:`SOLO_AGENTS_MAX` vehicles
    (:data:`SOLO_AGENTS_MAX_ARDUPILOT` on the ``ardupilot`` backend), else as many processes as
    cores. Every agent process costs a Python interpreter, an event loop and a MAVSDK instance
    (~3 % of a core at speedup 1 here), the algorithm a fraction of that: at 40 vehicles on 2
    cores, 40 processes were 86 % late and collided, 2 processes of 20 flew."""
    if n_local <= (SOLO_AGENTS_MAX_ARDUPILOT if backend == "ardupilot" else SOLO_AGENTS_MAX):
        return 1
    return max(1, math.ceil(n_local / max(cores, 1)))


@dataclass(frozen=True)
class CapacityEstimate:
    """CPU demand of a run [cores] against what this machine offers."""

    n: int
    speedup: float
    backend: str
    cores: int
    speed_factor: float  #: this machine's cost per event / the reference machine's
    agents_cores: float
    simulators_cores: float
    orchestrator_cores: float
    usable_cores: float
    max_n: int  #: the largest fleet that fits at this speedup
    #: other work on the machine (:func:`other_load`); none when not measured
    others: "OtherLoad | None" = None
    #: every process of the run gets what it needs beside ``others`` (:func:`fair_shares`)
    fits_beside_others: bool = True
    process_steps_cores: float = 0.0  #: the largest agent process's DMPC steps [cores]
    process_steps_max: float = COSTS.agent_process_steps_max  #: the model's limit on them [cores]
    model: CostModel = COSTS  #: the costs it was estimated with (its planner's: CostModel.for_planner)

    @property
    def demand_cores(self) -> float:
        return self.agents_cores + self.simulators_cores + self.orchestrator_cores

    @property
    def fits_processes(self) -> bool:
        """No agent process's steps need more than :attr:`CostModel.agent_process_steps_max`."""
        return self.process_steps_cores <= self.process_steps_max

    @property
    def fits(self) -> bool:
        return self.demand_cores <= self.usable_cores and self.fits_beside_others and self.fits_processes

    def steps_over(self) -> str:
        """Why the agent processes do not fit ("" when they do), for a message."""
        return ("" if self.fits_processes else
                f"an agent process's steps would need ~{self.process_steps_cores:.2f} cores, more than "
                f"{self.process_steps_max:g} (a leg's first steps come at once)")

    def line(self) -> str:
        """One line for the terminal."""
        return (f"capacity: {self.n} vehicles at speedup {self.speedup:g} need ~{self.demand_cores:.1f} cores "
                f"(agents {self.agents_cores:.1f}, simulators {self.simulators_cores:.1f}, orchestrator "
                f"{self.orchestrator_cores:.1f}) of {self.usable_cores:.1f} usable ({self.cores} cores × "
                f"{self.usable_cores / self.cores:.0%}, machine speed ×{self.speed_factor:.2f})"
                + (f", beside other work ({self.others.describe()})" if self.others is not None and self.others.busy else "")
                + (f", but {self.steps_over()}" if self.steps_over() else "")
                + f"; this machine fits up to {self.max_n}")


#: The largest slow-down the calibration may claim (see :func:`estimate`).
SPEED_TRUSTED = 1.5


def cores_available() -> int:
    """Cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


#: a machine speed reading is re-used this long on the same host [s]: every `gcs transform`
#: timed it (0.6 s of its 1.1 s preflight), and the suite's ~40 runs paid it each time
SPEED_CACHE_S = 600.0


def _speed_cache_path() -> str:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "formation-gcs", "machine-speed.json")


def _speed_cache_key(model: "CostModel", repeats: int) -> str:
    import platform

    import gcs

    return (f"{platform.node()}|{os.cpu_count()}|{cores_available()}|{gcs.__version__}|"
            f"{model.ref_step_cpu_s!r}|{model.ref_datagram_cpu_s!r}|{repeats}")


def _cached_speed(key: str, max_age_s: float) -> float | None:
    import json

    try:
        with open(_speed_cache_path()) as f:
            doc = json.load(f)
        if doc.get("key") == key and 0.0 <= time.time() - float(doc["t_wall_s"]) <= max_age_s:
            return float(doc["speed"])
    except (OSError, ValueError, KeyError, TypeError):
        pass
    return None


def _store_speed(key: str, speed: float) -> None:
    import json

    path = _speed_cache_path()
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        tmp = f"{path}.{os.getpid()}.tmp"
        with open(tmp, "w") as f:
            json.dump({"key": key, "t_wall_s": time.time(), "speed": speed}, f)
        os.replace(tmp, path)
    except OSError:
        pass  # a read-only home: measured again next time


def machine_speed(model: CostModel = COSTS, repeats: int = 30, max_age_s: float = SPEED_CACHE_S) -> float:
    """This machine's cost per event relative to the reference machine (1.0 = as fast; 2.0 =
    twice as slow): the DMPC step and the datagram decode, timed in CPU time, best of nine (~0.6 s).
    A reading of the last ``max_age_s`` on this host (``~/.cache/formation-gcs``) is re-used
    (0: measure now) when it is no slower than the reference; a slower one is measured again
    and the faster of the two kept (one disturbed reading read ×1.53 here between ×0.92–1.15:
    re-used, it would have refused fleets for ten minutes)."""
    key = _speed_cache_key(model, repeats)
    cached = _cached_speed(key, max_age_s) if max_age_s > 0 else None
    if cached is not None and cached <= 1.0:
        return cached
    speed = _measure_machine_speed(model, repeats)
    if cached is not None:
        speed = min(speed, cached)
    _store_speed(key, speed)
    return speed


def _measure_machine_speed(model: CostModel, repeats: int) -> float:
    from core.dmpc import DmpcConfig, DmpcPlanner, NeighbourPrediction
    from gcs.live import wire

    # the yardstick is the machine, not the planner: the reference figure was timed on the
    # paper's planner, and the jerk rows (the default since stop 20) cost ~40 % more per step,
    # which would read as a machine 1.4-2x slower (13 vehicles on ArduPilot SITL were refused);
    # likewise PIQP every step: the hot start (core.active_set) skips it on most steps
    planner = DmpcPlanner(0, DmpcConfig(jerk_max_mps3=None, hot_start=False))
    k = planner.config.horizon_k
    nbs = [NeighbourPrediction(j, 0.0, np.tile([6.0, 2.0 * j - 3.0, 10.0], (k, 1)), None, 0.2) for j in range(4)]
    key = b"k" * 32
    data = wire.encode(wire.WirePrediction(1, 0, 0.0, 0.2, np.zeros((k + 1, 3)), np.zeros((k + 1, 3))), key)

    def steps() -> float:
        t0 = time.process_time()
        for s in range(1, repeats + 1):
            planner.step(0.2 * s, [0.5 * s * 0.2, 0, 10], [2.5, 0, 0], [20, 0, 10], nbs)
        return (time.process_time() - t0) / repeats

    def decodes() -> float:
        t0 = time.process_time()
        for _ in range(20 * repeats):
            wire.decode(data, key)
        return (time.process_time() - t0) / (20 * repeats)

    steps()  # warm-up: solver set-up, caches
    step_s = min(steps() for _ in range(9))  # the best of nine: the least disturbed by other work
    dgram_s = min(decodes() for _ in range(9))
    ratio = 0.5 * (step_s / model.ref_step_cpu_s + dgram_s / model.ref_datagram_cpu_s)
    return float(min(max(ratio, 0.25), 20.0))


@dataclass(frozen=True)
class OtherLoad:
    """Work on the machine that is not this run's: ``tasks`` runnable tasks (median over the
    samples) using ``cores`` cores [cores] while this process slept."""

    tasks: int
    cores: float
    saturated: bool = False  #: they used (nearly) every core: each may want more than it got

    @property
    def busy(self) -> bool:
        return self.tasks > 0

    def demands(self) -> list[float]:
        """Each task's demand [cores]: a whole core each when the cores were saturated (a busy
        loop takes all it gets), else the measured use shared among them (at most 1 each)."""
        if self.tasks <= 0:
            return []
        each = 1.0 if self.saturated else min(1.0, self.cores / self.tasks)
        return [each] * self.tasks

    def describe(self) -> str:
        return f"{self.tasks} busy task{'s' if self.tasks != 1 else ''} using {self.cores:.1f} cores"


NO_OTHER_LOAD = OtherLoad(0, 0.0)


def _cpu_jiffies(cpus: set[int] | None) -> tuple[int, int] | None:
    """(busy, total) jiffies of the given CPUs from /proc/stat (all when None); None off Linux."""
    try:
        lines = open("/proc/stat").read().splitlines()
    except OSError:
        return None
    busy = total = 0
    for ln in lines:
        name, *vals = ln.split()
        if not name.startswith("cpu") or name == "cpu":
            continue
        if cpus is not None and int(name[3:]) not in cpus:
            continue
        v = [int(x) for x in vals[:8]]  # user nice system idle iowait irq softirq steal
        total += sum(v)
        busy += sum(v) - v[3] - v[4]
    return busy, total


def other_load(window_s: float = 0.25, samples: int = 10) -> OtherLoad:
    """What other work uses this machine now: the runnable tasks (``/proc/loadavg``'s running
    count less this reader, median of ``samples``) and the cores busy while this process sleeps
    over ``window_s`` [s] (``/proc/stat``, the CPUs this process may use). No load off Linux."""
    try:
        cpus: set[int] | None = set(os.sched_getaffinity(0))
    except AttributeError:
        cpus = None
    first = _cpu_jiffies(cpus)
    if first is None:
        return NO_OTHER_LOAD
    running = []
    for _ in range(max(1, samples)):
        time.sleep(window_s / max(1, samples))
        try:
            running.append(int(open("/proc/loadavg").read().split()[3].split("/")[0]) - 1)
        except (OSError, ValueError, IndexError):
            return NO_OTHER_LOAD
    last = _cpu_jiffies(cpus)
    if last is None or last[1] <= first[1]:
        return NO_OTHER_LOAD
    n_cpu = len(cpus) if cpus is not None else (os.cpu_count() or 1)
    share = (last[0] - first[0]) / (last[1] - first[1])  # busy share of the CPUs' time
    cores = share * n_cpu
    tasks = int(np.median(running)) if running else 0
    if cores < 0.1 or tasks <= 0:  # idle: the odd daemon waking up
        return OtherLoad(0, round(cores, 2))
    return OtherLoad(tasks, round(cores, 2), saturated=share >= 0.9)


def fair_shares(demands: list[float], cores: float) -> list[float]:
    """What each of ``demands`` [cores] gets of ``cores`` [cores] under a fair scheduler:
    water-filling (no task gets more than it needs; the tasks that need more than the level
    all get the level; no task more than one core)."""
    d = [min(max(x, 0.0), 1.0) for x in demands]
    if sum(d) <= cores:
        return d
    order = sorted(range(len(d)), key=lambda i: d[i])
    out = [0.0] * len(d)
    left, k = cores, len(d)
    for idx, i in enumerate(order):
        level = left / (k - idx)
        if d[i] <= level:
            out[i] = d[i]
            left -= d[i]
        else:
            for j in order[idx:]:
                out[j] = level
            break
    return out


def _process_demands(n: int, speedup: float, backend: str, speed: float, model: CostModel,
                     cores: int, scale: float) -> list[float]:
    """Each of the run's processes' demand [cores] beside other work: agent processes, simulator
    processes, the orchestrator (as :func:`_demand`, split the way the run packs them; a packed
    agent process's steps × :attr:`CostModel.packed_burst_factor`)."""
    from sitl.backend import pack

    a, s, o = _demand(n, speedup, backend, speed, model, cores, scale)
    app = auto_agents_per_process(n, max(1, int(cores)), backend)
    if app > 1:  # the steps' part (what slows down) comes in bursts; the fixed part does not
        steps = _packed_steps_cores(n, speedup, backend, speed, model, cores, scale)
        a += (model.packed_burst_factor - 1.0) * steps
    agents = [a * len(g) / n for g in pack(n, app)]
    if backend in ("fake", "attached"):
        sims: list[float] = []
    elif backend == "ardupilot":
        sims = [s / n] * n
    else:
        groups = pack(n, auto_vehicles_per_process(n, speedup, max(1, int(cores))))
        sims = [s * len(g) / n for g in groups]
    return agents + sims + [o]


def _fits_beside(n: int, speedup: float, backend: str, speed: float, model: CostModel, cores: int,
                 usable: float, others: OtherLoad, scale: float = 1.0) -> bool:
    """The run fits beside ``others``: its processes and the other tasks share the usable cores
    as the fair scheduler shares the cores (:func:`fair_shares`), and every agent and simulator
    process gets what it needs (the orchestrator takes its share: when it falls behind, its
    record has gaps, said in the summary, and no vehicle waits for it)."""
    if not others.busy:
        return True
    ours = _process_demands(n, speedup, backend, speed, model, cores, scale)
    got = fair_shares(ours + others.demands(), usable)
    vehicles = range(len(ours) - 1)  # the last is the orchestrator
    return max(ours) <= 1.0 and all(got[i] >= ours[i] - 1e-9 for i in vehicles)


def _fits(n: int, speedup: float, backend: str, speed: float, model: CostModel, cores: int,
          usable: float, others: OtherLoad, scale: float = 1.0) -> bool:
    """``n`` vehicles at speed ``scale`` fit: their demand is at most the usable cores, no agent
    process's steps need more than ``model.agent_process_steps_max`` (a leg's first steps come
    at once), and every agent and simulator process gets what it needs beside ``others``."""
    return (sum(_demand(n, speedup, backend, speed, model, cores, scale)) <= usable
            and _agent_processes_fit(n, speedup, backend, speed, model, cores, scale)
            and _fits_beside(n, speedup, backend, speed, model, cores, usable, others, scale))


def process_steps_cores(n: int, speedup: float, backend: str, speed: float, model: CostModel, cores: int,
                        scale: float = 1.0) -> float:
    """The DMPC steps of the run's largest agent process [cores]: the part of its agents' cost
    that slows down with the fleet (0 when each agent has its own process)."""
    per = min(auto_agents_per_process(n, max(1, int(cores)), backend), n)
    if per <= 1:
        return 0.0
    return _packed_steps_cores(n, speedup, backend, speed, model, cores, scale) * per / n


def _packed_steps_cores(n: int, speedup: float, backend: str, speed: float, model: CostModel, cores: int,
                        scale: float) -> float:
    """The packed agents' DMPC steps, all of them [cores]: their demand less the fixed part, in
    the paper's planner's costs (the limit on them was fitted so: :data:`MODEL_STEP_EXTRA_CPU_S`)."""
    paper = dataclasses.replace(model, step_extra_cpu_s=0.0)
    return _demand(n, speedup, backend, speed, paper, cores, scale)[0] - n * model.agent_packed_fixed * speed


def _agent_processes_fit(n: int, speedup: float, backend: str, speed: float, model: CostModel, cores: int,
                         scale: float = 1.0) -> bool:
    """No agent process's steps need more than ``model.agent_process_steps_max`` cores."""
    return process_steps_cores(n, speedup, backend, speed, model, cores, scale) <= model.agent_process_steps_max


def _demand(n: int, speedup: float, backend: str, speed: float, model: CostModel,
            cores: int = 2, scale: float = 1.0) -> tuple[float, float, float]:
    """(agents, simulators, orchestrator) [cores]; ``scale``: the fleet's speed scale, the
    agents' steps (and so their per-speedup share and the predictions) dilated by it."""
    x = speedup
    packed = auto_agents_per_process(n, max(1, int(cores)), backend) > 1
    fixed = model.agent_packed_fixed if packed else model.agent_fixed
    per_x = model.agent_packed_per_x if packed else model.agent_per_x
    dgram = model.datagram_cpu_s * (model.datagram_packed_share if packed else 1.0)
    agent = fixed + scale * (per_x * x + 5.0 * x * (max(n - 1, 0) * dgram + model.step_extra_cpu_s))
    if backend == "ardupilot":
        sims = n * (model.ardupilot_fixed + model.ardupilot_per_x * x)
    elif backend in ("fake", "attached"):  # point masses inside the agents; someone else's vehicles
        sims = 0.0
    elif auto_vehicles_per_process(n, x, cores) > 1:
        sims = model.builtin_packed_fixed + model.builtin_packed_per_vehicle_x * n * x
    else:
        sims = n * (model.builtin_fixed + model.builtin_per_x * x)
    orch = model.orch_fixed + n * x * model.orch_per_vehicle_x
    return n * agent * speed, sims * speed, orch * speed


def estimate(n: int, speedup: float, backend: str = "builtin", *, cores: int | None = None,
             speed_factor: float | None = None, model: CostModel = COSTS,
             others: OtherLoad | None = None) -> CapacityEstimate:
    """The CPU a run of ``n`` vehicles at ``speedup`` needs on this machine (``cores`` and
    ``speed_factor`` default to this machine's; ``others``, the machine's other work, is
    measured (:func:`other_load`) when ``speed_factor`` is not given, else none)."""
    if n < 1 or not (speedup > 0 and math.isfinite(speedup)):
        raise ConfigError(f"capacity: need n >= 1 and speedup > 0, got {n}, {speedup}")
    cores = cores_available() if cores is None else cores
    if speed_factor is None:
        # the calibration is a 0.3 s micro-benchmark: on the reference VM it read ×1.2 to ×3.1
        # within minutes while the 13-vehicle runs it judged used 0.96–1.06 cores each, as the
        # model says at ×1.0; it is trusted to say a machine is slower only up to SPEED_TRUSTED
        if others is None:
            others = other_load()
        speed = min(machine_speed(model), SPEED_TRUSTED)
    else:
        speed = speed_factor
    others = NO_OTHER_LOAD if others is None else others
    usable = model.usable(speedup) * cores
    a, s, o = _demand(n, speedup, backend, speed, model, cores)

    max_n = _largest_fitting(lambda m: _fits(m, speedup, backend, speed, model, cores, usable, others),
                             _regime_starts(cores))
    beside = _fits_beside(n, speedup, backend, speed, model, cores, usable, others)
    steps = process_steps_cores(n, speedup, backend, speed, model, cores)
    return CapacityEstimate(n, float(speedup), backend, cores, speed, a, s, o, usable, max_n,
                            others if others.busy else None, beside, steps, model.agent_process_steps_max, model)


def _largest_fitting(fits: Callable[[int], bool], starts: tuple[int, ...] = (1,)) -> int:
    """The largest n ≥ 0 with ``fits(n)``. Demand grows with n within a packing regime, but
    packing can lower it where a regime starts (``starts``: packed agents past 16 vehicles, packed
    simulators past one vehicle per core), so each regime is searched from its start, by
    doubling then bisection, and the largest of them is taken."""
    best = 0
    for start in sorted(set(starts)):
        if start < 1 or not fits(start):
            continue
        lo, hi = start, 2 * start
        while fits(hi) and hi < 100000:
            lo, hi = hi, hi * 2
        while hi - lo > 1:
            mid = (lo + hi) // 2
            lo, hi = (mid, hi) if fits(mid) else (lo, mid)
        best = max(best, lo)
    return best


def _regime_starts(cores: int) -> tuple[int, ...]:
    """Where a packing regime starts (:func:`_largest_fitting`): 1, past one simulator per core,
    past the solo agents (ArduPilot's and the embedded simulator's limits)."""
    return (1, max(1, int(cores)) + 1, SOLO_AGENTS_MAX_ARDUPILOT + 1, SOLO_AGENTS_MAX + 1)


def _demand_of(est: CapacityEstimate, scale: float, model: CostModel | None, n: int | None = None) -> float:
    """Cores the run of ``est`` (or of ``n`` vehicles like it) needs at speed ``scale`` (costs:
    ``model``, else the estimate's own)."""
    return sum(_demand(est.n if n is None else n, est.speedup, est.backend, est.speed_factor, model or est.model,
                       est.cores, scale))


def _fits_at(est: CapacityEstimate, scale: float, model: CostModel | None, n: int | None = None) -> bool:
    """The run of ``est`` (or of ``n`` vehicles like it) fits at speed ``scale``, beside the
    machine's other work (costs: ``model``, else the estimate's own)."""
    return _fits(est.n if n is None else n, est.speedup, est.backend, est.speed_factor, model or est.model,
                 est.cores, est.usable_cores, est.others or NO_OTHER_LOAD, scale)


def start_scale(est: CapacityEstimate, scale_min: float, model: CostModel | None = None) -> float:
    """The fleet's speed scale to start a run with (:mod:`core.governor`): 1 when ``est`` fits,
    else the largest scale in [``scale_min``, 1] at which the dilated agents fit (two decimals,
    rounded down), ``scale_min`` when none does. An over-capacity run (``--force``) then starts
    slowed instead of running late until the governor catches up: its first seconds at full
    rate were where starved agents' vehicles flew on unsupervised."""
    if est.fits:
        return 1.0

    def fits(sc: float) -> bool:
        return _fits_at(est, sc, model)

    if not fits(scale_min):
        return scale_min
    lo, hi = scale_min, 1.0
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if fits(mid) else (lo, mid)
    return max(scale_min, math.floor(lo * 100) / 100)


def fits_slowest(est: CapacityEstimate, scale_min: float, model: CostModel | None = None) -> bool:
    """Whether the run of ``est`` fits slowed to ``scale_min`` (the slowest the governor goes)."""
    return _fits_at(est, scale_min, model)


def slowest_demand_cores(est: CapacityEstimate, scale_min: float, model: CostModel | None = None) -> float:
    """Cores the run of ``est`` needs slowed to ``scale_min`` (the slowest the governor goes)."""
    return _demand_of(est, scale_min, model)


def forced_max_n(est: CapacityEstimate, scale_min: float, model: CostModel | None = None) -> int:
    """The largest fleet ``--force`` may fly at ``est``'s speedup: slowed to ``scale_min`` it
    fits (its demand is at most the usable share of the cores, beside the machine's other work).
    Beyond it the agents starve even in slow motion: 100 vehicles on 2 cores, slowed to 20 %
    (2.6 cores needed of 1.6 usable), came to 1.19 m with 16 % of the steps late and five agents
    silent for 6 s."""
    return _largest_fitting(lambda n: _fits_at(est, scale_min, model, n), _regime_starts(est.cores))
