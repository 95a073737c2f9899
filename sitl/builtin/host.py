"""The loop of one simulator process: one or many vehicles, one selector, one shared tick.

At each tick (at least 10 ms of wall time apart and at most 20 ms simulated; otherwise when the
next message falls due, at most 25 ms wall / 50 ms simulated later) the loop

1. reads every socket that has data (commands apply at the simulated time of the previous
   tick, so batching them adds no simulated latency) and accepts new clients;
2. steps the physics of every running vehicle up to the wall clock (all vehicles together:
   :class:`~sitl.builtin.fleet.FleetPhysics`, or one by one: :class:`ScalarPhysics`), writing
   truth-log lines as they fall due;
3. sends each vehicle's STATUSTEXTs, HOME_POSITION changes and due telemetry, one ``send`` per
   link;
4. sleeps until the next tick. It does not wake for each incoming message: with 100 vehicles
   and MAVSDK re-sending setpoints at 20 Hz that is 2,000 wake-ups a second saved.

A CPU-starved process lets simulated time slip (as SITL slows down), for all its vehicles at
once. One vehicle's failure stays its own: an exception while serving it (or in its scalar
physics) prints the traceback, closes its ports (:meth:`Simulator.kill`) and reports
``EXIT instance=I code=1 ...`` on stdout while the others carry on; ``kill I`` on the control
stdin does the same on request (code -9, as SIGKILL would). When no vehicle is left the
process exits (code 1 if the last one crashed).
"""

from __future__ import annotations

import math
import os
import selectors
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

from sitl.builtin.mavlink_server import Simulator, _print_line, _Stop
from sitl.builtin.params import ParamStore
from sitl.builtin.vehicle import Vehicle, VehicleConfig

#: Prefix of the line a process prints on stdout when one of its vehicles dies inside it.
EXIT_PREFIX = "EXIT "
#: Vehicles from which :func:`make_physics` steps them together with numpy (below: one by one).
#: Measured per 10 ms step in flight: scalar ~25 µs per vehicle, vectorised ~300–450 µs for any
#: number up to 100, so numpy wins from about 15 vehicles.
VECTOR_MIN_VEHICLES = 16


@dataclass(frozen=True)
class HostConfig:
    """How the process runs its loop.

    speedup : simulated time / wall time, for every vehicle of the process.
    tick_s : wall seconds between two ticks; None: 10 ms, at most 20 ms simulated.
    watch_parent : exit when the parent process dies (ppid check every second).
    watch_stdin : exit when stdin reaches end of file.
    control_stdin : read control lines on stdin (``kill INSTANCE``).
    """

    speedup: float = 1.0
    tick_s: float | None = None
    watch_parent: bool = True
    watch_stdin: bool = False
    control_stdin: bool = False

    def __post_init__(self) -> None:
        if self.tick_s is not None and not 0.0005 <= self.tick_s <= 0.1:
            raise ValueError(f"tick {self.tick_s * 1e3:g} ms out of range 0.5..100 ms")

    @property
    def tick_wall_s(self) -> float:
        """Shortest wall time between two ticks [s]: 10 ms, at most 20 ms simulated."""
        if self.tick_s is not None:
            return self.tick_s
        return min(0.01, max(0.002, 0.02 / self.speedup))

    @property
    def tick_max_wall_s(self) -> float:
        """Longest wall time between two ticks [s] (a command waits at most this long):
        25 ms, at most 50 ms simulated."""
        return max(self.tick_wall_s, min(0.025, 0.05 / self.speedup))


class Physics(Protocol):
    """Steps the vehicles of one process: :class:`ScalarPhysics` or
    :class:`~sitl.builtin.fleet.FleetPhysics` (the same behaviour, one by one or all at once)."""

    dt_s: float                                   #: physics step [s, simulated]
    vehicles: list[Vehicle]
    failed: list[tuple[int, BaseException]]       #: vehicles whose code raised (not stepped)

    def activate(self, i: int) -> None: ...       # its clock starts
    def deactivate(self, i: int) -> None: ...     # it died
    def touch(self, i: int) -> None: ...          # changed by a command
    def step(self) -> None: ...                   # every active vehicle by dt_s


class ScalarPhysics:
    """Vehicles stepped one after the other with :meth:`Vehicle.step` (one or a few vehicles:
    there plain floats beat numpy's per-call overhead)."""

    def __init__(self, vehicles: Sequence[Vehicle]) -> None:
        self.vehicles = list(vehicles)
        self.dt_s = self.vehicles[0].cfg.dt_s
        if any(v.cfg.dt_s != self.dt_s for v in self.vehicles):
            raise ValueError("every vehicle of a process must share dt_s")
        self._active = [False] * len(self.vehicles)
        #: (index, exception) of vehicles whose step raised (they are no longer stepped).
        self.failed: list[tuple[int, BaseException]] = []

    def activate(self, i: int) -> None:
        self._active[i] = True

    def deactivate(self, i: int) -> None:
        self._active[i] = False

    def touch(self, i: int) -> None:
        pass

    def step(self) -> None:
        for i, v in enumerate(self.vehicles):
            if self._active[i]:
                try:
                    v.step()
                except Exception as exc:   # one vehicle's bug must not stop the others
                    self._active[i] = False
                    self.failed.append((i, exc))


def make_physics(configs: Sequence[VehicleConfig], params: Sequence[ParamStore],
                 kind: str = "auto") -> tuple[Physics, list[Vehicle]]:
    """(physics, vehicles) for these vehicles: ``vector`` (numpy, all together), ``scalar``
    (one by one), or ``auto`` (vector from :data:`VECTOR_MIN_VEHICLES` vehicles)."""
    if kind not in ("auto", "scalar", "vector"):
        raise ValueError(f"physics {kind!r}: choose auto, scalar or vector")
    if kind == "vector" or (kind == "auto" and len(configs) >= VECTOR_MIN_VEHICLES):
        from sitl.builtin.fleet import FleetPhysics

        fleet = FleetPhysics(configs, params)
        return fleet, fleet.vehicles
    vehicles = [Vehicle(c, p) for c, p in zip(configs, params)]
    return ScalarPhysics(vehicles), vehicles


def ask_weight_of(n_vehicles: int) -> str:
    """Ask the scheduler to weigh this process as ``n_vehicles`` processes; returns one line.

    The kernel shares a saturated CPU per process: one process serving n vehicles would get
    1/n of what n single-vehicle simulators get, and its simulated time would slip first. The
    CFS weight grows ×1.25 per nice step, so the process lowers its nice value (and its
    session's autogroup nice, where autogroups are on) by log₁.₂₅ n (−18 for 50 vehicles).
    That needs CAP_SYS_NICE; without it the process keeps its nice value (and says so).
    """
    if n_vehicles <= 1:
        return ""
    try:
        now = os.getpriority(os.PRIO_PROCESS, 0)
        want = max(-20, now - round(math.log(n_vehicles) / math.log(1.25)))
        os.setpriority(os.PRIO_PROCESS, 0, want)
    except (OSError, AttributeError) as exc:
        why = getattr(exc, "strerror", None) or type(exc).__name__
        return f"scheduling weight of {n_vehicles} vehicles not granted ({why}): nice unchanged"
    # With autogroups (a session each: the backend starts every simulator in its own) the
    # kernel shares the CPU between sessions, weighed by the session's nice value.
    group = ""
    try:
        with open("/proc/self/autogroup", "w") as f:
            f.write(str(want))
        group = f", autogroup nice {want}"
    except OSError:
        pass
    return f"scheduling weight of {n_vehicles} vehicles: nice {now} -> {want}{group}"


def _print_err(line: str) -> None:
    try:
        print(line, file=sys.stderr, flush=True)
    except (OSError, ValueError):
        pass


class SimHost:
    """Serves ``sims`` (one :class:`Simulator` per vehicle of ``physics``) from one loop."""

    def __init__(self, sims: Sequence[Simulator], physics: Physics, cfg: HostConfig,
                 sel: selectors.BaseSelector | None = None,
                 log: Callable[[str], None] = _print_line,
                 err: Callable[[str], None] = _print_err) -> None:
        self.sims = list(sims)
        self.physics = physics
        self.cfg = cfg
        self.sel = sel if sel is not None else (self.sims[0].sel if self.sims else selectors.DefaultSelector())
        if any(s.sel is not self.sel for s in self.sims):
            raise ValueError("every Simulator of a host must use the host's selector")
        self.log = log
        self.err = err
        self.index = {id(s): i for i, s in enumerate(self.sims)}
        for i, s in enumerate(self.sims):
            s.on_start = (lambda i=i: self.physics.activate(i))
        self._ppid = os.getppid()
        self._last_parent_check = 0.0
        self._stdin_buf = b""
        self._last_crashed = False
        self._deaths = 0

    # ------------------------------------------------------------------ lifecycle
    def stop(self, *_args: object) -> None:
        """Signal handler: leave the loop now."""
        raise _Stop()

    def run(self) -> int:
        """Serve until SIGTERM/SIGINT (via :meth:`stop`), parent death, or no vehicle left;
        returns the exit code (0, or 1 if the last vehicle crashed)."""
        if self.cfg.watch_stdin or self.cfg.control_stdin:
            self.sel.register(sys.stdin.fileno(), selectors.EVENT_READ, ("stdin", None, None))
        try:
            self._loop()
        except _Stop:
            pass
        finally:
            for s in self.sims:
                s.close()
            self.sel.close()
        return 1 if self._last_crashed else 0

    def _alive(self) -> list[Simulator]:
        return [s for s in self.sims if s.alive]

    # ------------------------------------------------------------------ the loop
    def _loop(self) -> None:
        physics = self.physics
        dt = physics.dt_s
        speedup = self.cfg.speedup
        tick_min = self.cfg.tick_wall_s
        tick_max = max(tick_min, self.cfg.tick_max_wall_s)
        slack_s = min(tick_min * speedup, 0.02)   # sends due this soon [s sim] go now
        for s in self.sims:
            s._slack_s = slack_s
        # CPU starved: simulated time may lag the wall clock by this much, then it slips.
        max_lag_steps = int((0.25 * speedup + 2 * dt) / dt)
        wall0 = time.monotonic()
        k = 0
        live = self._alive()
        truth = [s for s in live if s._truth is not None]
        deaths_seen = self._deaths
        while True:
            woke = time.monotonic()
            # 1. sockets and the control channel
            for key, mask in self.sel.select(0):
                kind, sim, ch = key.data
                if kind == "stdin":
                    self._read_stdin()
                    continue
                if not sim.alive:
                    continue
                try:
                    if kind == "accept":
                        sim.accept(ch)
                    else:
                        if mask & selectors.EVENT_READ:
                            sim.read(ch)
                        if mask & selectors.EVENT_WRITE and ch.client is not None:
                            sim.flush(ch)
                except Exception as exc:
                    self._crash(sim, exc)
            # 2. physics up to the wall clock
            target = int((time.monotonic() - wall0) * speedup / dt + 1e-9)
            if target - k > max_lag_steps:
                wall0 += (target - k - max_lag_steps) * dt / speedup
                target = k + max_lag_steps
            for _ in range(target - k):
                physics.step()
                for s in truth:
                    s.after_step()
            k = target
            if physics.failed:
                failed, physics.failed = physics.failed, []
                for i, exc in failed:
                    self._crash(self.sims[i], exc)
            # 3. per vehicle: STATUSTEXT, home, telemetry; one send per link
            if self._deaths != deaths_seen:
                deaths_seen = self._deaths
                live = self._alive()
                truth = [s for s in live if s._truth is not None]
                if not live:
                    self.log("no vehicle left: exiting")
                    raise _Stop()
            # (a vehicle is looked at when it had I/O, has something to say, or a message falls
            # due: with 100 vehicles most have nothing to do in most ticks)
            next_wall = woke + tick_max
            for s in live:
                if not s.started:
                    continue
                veh = s.veh
                if (s.io or woke >= s.due_wall or veh.statustexts
                        or (veh.home_set and s._home_sent != veh.home_version)):
                    s.io = False
                    try:
                        s.due_wall = woke + s.tick() / speedup
                        s.flush_all()
                    except Exception as exc:
                        self._crash(s, exc)
                        continue
                if s.due_wall < next_wall:
                    next_wall = s.due_wall
            self._check_parent()
            # 4. sleep until the next message is due, at least tick_min after this wake-up and
            #    at most tick_max (physics and commands wait that long at most). Incoming data
            #    waits in the socket buffers: no wake-up per message.
            now = time.monotonic()
            wake = max(woke + tick_min, next_wall)
            if wake > now:
                time.sleep(wake - now)

    def _check_parent(self) -> None:
        if not self.cfg.watch_parent:
            return
        now = time.monotonic()
        if now - self._last_parent_check < 1.0:
            return
        self._last_parent_check = now
        if os.getppid() != self._ppid:
            self.log("parent process died: exiting")
            raise _Stop()

    # ------------------------------------------------------------------ deaths
    def _exit_line(self, sim: Simulator, code: int, why: str) -> None:
        self.log(f"{EXIT_PREFIX}instance={sim.cfg.instance} code={code} {why}")

    def _crash(self, sim: Simulator, exc: BaseException) -> None:
        """A bug while serving ``sim``: report it, close its ports; the others go on."""
        if not sim.alive:
            return
        tb = "".join(traceback.format_exception(exc)).rstrip()
        for line in tb.splitlines():
            self.err(f"[instance {sim.cfg.instance}] {line}")
        self.physics.deactivate(self.index[id(sim)])
        sim.kill()
        self._deaths += 1
        self._last_crashed = True
        self._exit_line(sim, 1, f"crashed: {type(exc).__name__}: {exc}")

    def kill_instance(self, instance: int) -> bool:
        """``kill INSTANCE``: that vehicle dies as a crashed simulator would (code -9)."""
        for i, sim in enumerate(self.sims):
            if sim.cfg.instance == instance and sim.alive:
                self.physics.deactivate(i)
                sim.kill()
                self._deaths += 1
                self._last_crashed = False
                self._exit_line(sim, -9, "killed on request (control line: kill)")
                return True
        return False

    def _read_stdin(self) -> None:
        fd = sys.stdin.fileno()
        try:
            data = os.read(fd, 4096)
        except OSError:
            data = b""
        if not data:
            try:
                self.sel.unregister(fd)
            except (KeyError, ValueError):
                pass
            if self.cfg.watch_stdin:
                self.log("stdin closed: exiting")
                raise _Stop()
            return
        if not self.cfg.control_stdin:
            return
        self._stdin_buf += data
        *lines, self._stdin_buf = self._stdin_buf.split(b"\n")
        for raw in lines:
            words = raw.decode("ascii", "replace").split()
            if len(words) == 2 and words[0] == "kill" and words[1].isdigit():
                if not self.kill_instance(int(words[1])):
                    self.err(f"control: no live vehicle with instance {words[1]}")
            elif words:
                self.err(f"control: unknown command {raw.decode('ascii', 'replace')!r}")
