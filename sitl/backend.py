"""Vehicle backends: start N simulated copters as OS processes, watch them, stop them.

One interface, two implementations:

* :class:`BuiltinBackend`: the embedded ArduCopter-compatible simulator,
  ``python -m sitl.builtin --instance I --sysid S --home LAT,LON,ALT,HDG --speedup X``.
* :class:`ArduPilotBackend`: real ``arducopter`` SITL processes (no MAVProxy), argv from
  :func:`sitl.ardupilot.create_args_for_simulator`.

Both serve MAVLink on TCP 5760+10·instance, so the connection code is the same.

Process supervision
-------------------
* Every vehicle gets its own session / process group (``start_new_session``), so a Ctrl-C in
  the terminal reaches only ``gcs``, which then stops the vehicles in order, and :meth:`stop`
  can signal a vehicle's whole group.
* Every vehicle asks the kernel for SIGKILL when its parent dies (``PR_SET_PDEATHSIG``), so
  killing ``gcs`` (even with SIGKILL) leaves no orphans. The kernel ties this to the parent
  *thread*: call :meth:`VehicleBackend.start` from a thread that outlives the vehicles (the main
  thread; never from a short-lived executor thread).
* :meth:`stop` sends SIGTERM to every group, waits, then SIGKILLs what is left: everything is gone
  within ``timeout_s`` (default 4 s).
* :meth:`watch` starts a thread that polls the processes every 0.2 s and reports a vehicle that
  died (exit code and the tail of its output) while the others keep running.
* Before anything starts (:meth:`preflight`): the vehicle count against ports and system ids, every
  port free, the binary present and executable. Each problem is one line (SitlError/ConfigError).

Packed processes (embedded simulator only)
------------------------------------------
:class:`BuiltinBackend` may serve several vehicles from one simulator process
(``python -m sitl.builtin --fleet``; ``vehicles_per_process``; by default one process per
vehicle up to one vehicle per core, beyond that as few processes as keep up). Each vehicle keeps its own ports, sysid and :class:`VehicleProc` in :attr:`procs` (those
of one process share its ``popen`` and ``pid``). When such a process dies, :meth:`poll` reports
every vehicle it carried, each once, naming the process. A vehicle can also die alone inside
its process (:meth:`kill_vehicle`, or a bug while serving it): the process prints
``EXIT instance=I code=C ...``, its ports close, and :meth:`poll` reports that vehicle only.
Use :meth:`vehicle_cpu_s` for CPU per vehicle (a shared process's CPU is split among its
vehicles, not counted once per vehicle).
"""

from __future__ import annotations

import ctypes
import json
import math
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

from core.errors import ConfigError, SitlError
from core.frames import GeoPoint
from sitl import ardupilot as ap

#: prctl(2) option number (linux/prctl.h).
_PR_SET_PDEATHSIG = 1


def _make_child_setup() -> Callable[[], None]:
    """A preexec_fn that sets PR_SET_PDEATHSIG=SIGKILL in the child.

    The libc handle is looked up here, in the parent, so the child only makes one foreign call
    between fork and exec.
    """
    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):  # not Linux: no parent-death signal, process groups only
        prctl = None
    parent_pid = os.getpid()

    def setup() -> None:
        if prctl is not None:
            prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
            # The parent may have died between fork and prctl: then nobody would kill us.
            if os.getppid() != parent_pid:
                os._exit(1)

    return setup


@dataclass(frozen=True)
class VehicleSpec:
    """What to start for one vehicle.

    index : vehicle index in the fleet (0..n-1).
    instance : SITL instance (ports 5760+10·instance).
    sysid : MAVLink system id.
    home : ground position, geodetic (deg, deg, m AMSL).
    heading_deg : initial heading [deg from north].
    speedup : simulated time / wall time.
    """

    index: int
    instance: int
    sysid: int
    home: GeoPoint
    heading_deg: float = 0.0
    speedup: float = 1.0

    def __post_init__(self) -> None:
        if self.index < 0:
            raise ConfigError(f"vehicle index must be >= 0, got {self.index}")
        ap.instance_ports(self.instance)
        if not ap.SYSID_MIN <= self.sysid <= ap.SYSID_MAX or self.sysid == ap.MAVSDK_SYSID:
            raise ConfigError(f"system id must be in 1..255 and not 245 (MAVSDK), got {self.sysid}")
        if not 0.0 < self.speedup <= 100.0:
            raise ConfigError(f"speedup must be in (0, 100], got {self.speedup}")

    @property
    def port(self) -> int:
        """MAVLink TCP port (SERIAL0)."""
        return ap.serial0_port(self.instance)

    @property
    def home_arg(self) -> str:
        """``LAT,LON,ALT,HDG`` for ``--home``."""
        return ap.format_home(self.home.lat_deg, self.home.lon_deg, self.home.alt_m, self.heading_deg)

    @property
    def name(self) -> str:
        """How errors name this vehicle."""
        return f"vehicle {self.index} (sysid {self.sysid}, port {self.port})"


def make_specs(homes: Sequence[tuple[GeoPoint, float]], *, speedup: float = 1.0,
               first_instance: int = 0, first_sysid: int = 1) -> list[VehicleSpec]:
    """Specs for a fleet: instance, sysid and home for each vehicle (validated: ports, ids)."""
    n = len(homes)
    instances = ap.instance_sequence(n, first_instance)
    sysids = ap.sysid_sequence(n, first_sysid)
    return [VehicleSpec(i, instances[i], sysids[i], home, hdg, speedup) for i, (home, hdg) in enumerate(homes)]


#: A line a multi-vehicle simulator prints when one of its vehicles dies inside it
#: (sitl.builtin.host: ``EXIT instance=I code=C why``).
_EXIT_LINE = re.compile(r"^EXIT instance=(\d+) code=(-?\d+) ?(.*)$")


@dataclass
class SimProcess:
    """One simulator process that serves several vehicles (``python -m sitl.builtin --fleet``).

    ``indices``: the fleet indices of its vehicles. Its stdout is read incrementally for the
    ``EXIT instance=I code=C ...`` lines of vehicles that died inside it; its stdin is the
    control channel (``kill INSTANCE``).
    """

    argv: list[str]
    workdir: Path
    stdout_path: Path
    stderr_path: Path
    popen: subprocess.Popen
    indices: list[int]
    instances: dict[int, int]              # instance → fleet index
    started_s: float = field(default_factory=time.monotonic)
    #: fleet index → (exit code, why, seconds after start) of vehicles that died inside it.
    exits: dict[int, tuple[int, str, float]] = field(default_factory=dict)
    _offset: int = 0
    _partial: bytes = b""
    _last_read_s: float = 0.0
    _lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def pid(self) -> int:
        return self.popen.pid

    def refresh(self, min_period_s: float = 0.02) -> None:
        """Read what the process printed since last time and note the vehicles that died."""
        with self._lock:
            now = time.monotonic()
            if now - self._last_read_s < min_period_s:
                return
            self._last_read_s = now
            try:
                with open(self.stdout_path, "rb") as f:
                    f.seek(self._offset)
                    data = f.read()
            except OSError:
                return
            self._offset += len(data)
            *lines, self._partial = (self._partial + data).split(b"\n")
            for raw in lines:
                m = _EXIT_LINE.match(raw.decode("utf-8", "replace").strip())
                if m is not None:
                    index = self.instances.get(int(m.group(1)))
                    if index is not None and index not in self.exits:
                        self.exits[index] = (int(m.group(2)), m.group(3), now - self.started_s)

    def vehicle_exit(self, index: int) -> tuple[int, str, float] | None:
        """(code, why, after_s) if vehicle ``index`` died inside this process, else None."""
        self.refresh()
        return self.exits.get(index)

    def control(self, line: str) -> bool:
        """Send one control line (``kill INSTANCE``); False if the process no longer reads."""
        stdin = self.popen.stdin
        if stdin is None or self.popen.poll() is not None:
            return False
        try:
            stdin.write(line.encode() + b"\n")
            stdin.flush()
            return True
        except (BrokenPipeError, OSError, ValueError):
            return False

    def describe(self) -> str:
        """``simulator process pid N (vehicles a–b)``."""
        idx = sorted(self.indices)
        span = f"{idx[0]}–{idx[-1]}" if idx == list(range(idx[0], idx[-1] + 1)) else ", ".join(map(str, idx))
        return f"simulator process pid {self.pid} (vehicles {span})"


@dataclass
class VehicleProc:
    """A running (or finished) vehicle: its process, or its share of a :class:`SimProcess`."""

    spec: VehicleSpec
    argv: list[str]
    workdir: Path
    stdout_path: Path
    stderr_path: Path
    popen: subprocess.Popen
    started_s: float = field(default_factory=time.monotonic)
    #: The multi-vehicle process serving it, or None when the process is its own.
    host: SimProcess | None = None

    @property
    def pid(self) -> int:
        return self.popen.pid

    @property
    def returncode(self) -> int | None:
        """Exit code (negative: killed by that signal), or None while running. A vehicle that
        died inside its multi-vehicle process has the code that process reported for it."""
        if self.host is not None:
            ex = self.host.vehicle_exit(self.spec.index)
            if ex is not None:
                return ex[0]
        return self.popen.poll()

    def tail(self, n_lines: int = 8) -> str:
        """The last lines of the vehicle's output (stderr first if it has any)."""
        out: list[str] = []
        for p in (self.stderr_path, self.stdout_path):
            out += _tail_lines(p, n_lines)
        return "\n".join(out[-n_lines:])

    def cpu_s(self) -> float | None:
        """CPU time used so far (user + system) in [s], from /proc; None once gone."""
        return proc_cpu_s(self.pid)


@dataclass(frozen=True)
class VehicleExit:
    """A vehicle that ended on its own: its process, or itself inside a shared process.

    ``process``: for a vehicle of a multi-vehicle process, how that process is named
    (:meth:`SimProcess.describe`). ``inside``: the vehicle died alone inside it (the process's
    reason, e.g. ``killed on request``), its other vehicles keep running.
    """

    spec: VehicleSpec
    pid: int
    returncode: int
    after_s: float
    tail: str
    process: str = ""
    inside: str = ""

    def message(self) -> str:
        """One line: who died, how, and its last output line(s)."""
        rc = self.returncode
        try:
            how = f"killed by {signal.Signals(-rc).name}" if rc < 0 else f"exited with code {rc}"
        except ValueError:
            how = f"exited with code {rc}"
        last = " | ".join(line.strip() for line in self.tail.splitlines()[-3:] if line.strip())
        if self.inside:
            text = (f"{self.spec.name} died inside its {self.process} after {self.after_s:.1f} s: "
                    f"{self.inside}; the process's other vehicles keep running")
        elif self.process:
            text = f"{self.spec.name} lost: its {self.process} {how} after {self.after_s:.1f} s"
        else:
            text = f"{self.spec.name} {how} after {self.after_s:.1f} s"
        return text + (f"; last output: {last}" if last else "")


def _tail_lines(path: Path, n_lines: int) -> list[str]:
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - 8192))
            data = f.read().decode("utf-8", "replace")
    except OSError:
        return []
    return [line for line in data.splitlines() if line.strip()][-n_lines:]


def proc_cpu_s(pid: int) -> float | None:
    """utime + stime of a process in [s] (from /proc/<pid>/stat), None if it is gone."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            stat = f.read().decode()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2:].split()
    # fields[0] is field 3 (state); utime, stime are fields 14, 15.
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def listening_tcp_ports() -> set[int]:
    """Local TCP ports in LISTEN state in this network namespace (from /proc/net/tcp{,6})."""
    ports: set[int] = set()
    for name in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            with open(name) as f:
                next(f)
                for line in f:
                    parts = line.split()
                    if len(parts) > 3 and parts[3] == "0A":  # TCP_LISTEN
                        ports.add(int(parts[1].rsplit(":", 1)[1], 16))
        except OSError:
            continue
    return ports


def network_interfaces() -> set[str]:
    """Names of the network interfaces of this process's network namespace (/proc/net/dev)."""
    try:
        with open("/proc/net/dev") as f:
            return {line.split(":", 1)[0].strip() for line in f.readlines()[2:] if ":" in line}
    except OSError:
        return set()


def port_free(port: int, kind: int = socket.SOCK_STREAM) -> bool:
    """True if ``port`` can be bound on loopback (TCP: no listener; UDP: no socket)."""
    if kind == socket.SOCK_STREAM and port in listening_tcp_ports():
        return False
    s = socket.socket(socket.AF_INET, kind)
    try:
        if kind == socket.SOCK_STREAM:
            # Like the simulators: a TIME_WAIT left by a previous run does not block a listener.
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", port))
        return True
    except OSError:
        return False
    finally:
        s.close()


class VehicleBackend(ABC):
    """Starts, watches and stops the vehicle processes of one fleet."""

    #: "builtin" or "ardupilot".
    kind: str = ""
    #: Seconds to wait for every vehicle's MAVLink port to listen after start.
    start_timeout_s: float = 20.0

    def __init__(self) -> None:
        self.procs: list[VehicleProc] = []
        self._lock = threading.Lock()
        self._reported: set[int] = set()
        self._stopping = False
        self._watcher: threading.Thread | None = None
        self._watch_stop = threading.Event()

    # -- what differs between backends ------------------------------------------------------
    @abstractmethod
    def argv(self, spec: VehicleSpec, workdir: Path) -> list[str]:
        """The command line of one vehicle (may write files into ``workdir``)."""

    def ports_used(self, spec: VehicleSpec) -> list[tuple[int, int]]:
        """(port, socket type) pairs the vehicle will bind."""
        return [(spec.port, socket.SOCK_STREAM)]

    def process_groups(self, specs: Sequence[VehicleSpec]) -> list[list[VehicleSpec]]:
        """Which vehicles share a process: one process per vehicle unless a backend packs."""
        return [[s] for s in specs]

    def packed_argv(self, specs: Sequence[VehicleSpec], workdir: Path,
                    vehicle_dirs: Sequence[Path]) -> list[str]:
        """The command line of one process serving ``specs`` (backends that pack)."""
        raise NotImplementedError(f"the {self.kind} backend runs one process per vehicle")

    def describe(self) -> str:
        return self.kind

    # -- lifecycle ----------------------------------------------------------------------------
    def preflight(self, specs: Sequence[VehicleSpec]) -> None:
        """Check everything that can be checked before a process starts; one-line errors."""
        if not specs:
            raise ConfigError("need at least 1 vehicle")
        for attr in ("instance", "sysid"):
            values = [getattr(s, attr) for s in specs]
            if len(set(values)) != len(values):
                raise ConfigError(f"two vehicles share a {attr}: {sorted(values)}")
        for spec in specs:
            for port, kind in self.ports_used(spec):
                if not port_free(port, kind):
                    proto = "TCP" if kind == socket.SOCK_STREAM else "UDP"
                    raise SitlError(
                        f"{proto} port {port} needed by {spec.name} is already in use "
                        f"(another fleet running? try `gcs sitl down`)"
                    )

    def start(self, specs: Sequence[VehicleSpec], run_dir: Path, *, wait: bool = True,
              should_stop: Callable[[], bool] | None = None) -> list[VehicleProc]:
        """Start one process per spec, each in ``run_dir/vehicle-<index>/``.

        With ``wait``, returns once every vehicle's MAVLink port listens; if a vehicle dies or
        times out first, everything is stopped and SitlError names the vehicle. ``should_stop``
        is asked before each process: once it says so, no more are started (a stop signal while
        a large fleet starts on a saturated machine, where each start takes a while).
        """
        self.preflight(specs)
        # Absolute: each vehicle runs with its own working directory as cwd, so a relative run
        # folder (logs/...) would not resolve from inside it.
        run_dir = Path(run_dir).resolve()
        run_dir.mkdir(parents=True, exist_ok=True)
        setup = _make_child_setup()
        try:
            for group in self.process_groups(specs):
                if should_stop is not None and should_stop():
                    break
                if len(group) == 1:
                    self._start_one(group[0], run_dir, setup)
                else:
                    self._start_packed(group, run_dir, setup)
            if wait:
                self.wait_listening(self.start_timeout_s)
        except BaseException:
            self.stop()
            raise
        return list(self.procs)

    def _popen(self, argv: list[str], workdir: Path, what: str, setup: Callable[[], None],
               stdin: int) -> tuple[subprocess.Popen, Path, Path]:
        out_p, err_p = workdir / "stdout.log", workdir / "stderr.log"
        with open(out_p, "wb") as out, open(err_p, "wb") as err:
            try:
                popen = subprocess.Popen(
                    argv, cwd=workdir, stdin=stdin, stdout=out, stderr=err,
                    start_new_session=True, preexec_fn=setup, close_fds=True,
                    env=self.child_env(),
                )
            except OSError as exc:
                raise SitlError(f"cannot start {what}: {argv[0]}: {exc.strerror}") from None
        return popen, out_p, err_p

    def _start_one(self, spec: VehicleSpec, run_dir: Path, setup: Callable[[], None]) -> None:
        workdir = run_dir / f"vehicle-{spec.index}"
        workdir.mkdir(parents=True, exist_ok=True)
        argv = self.argv(spec, workdir)
        popen, out_p, err_p = self._popen(argv, workdir, spec.name, setup, subprocess.DEVNULL)
        with self._lock:
            self.procs.append(VehicleProc(spec, argv, workdir, out_p, err_p, popen))

    def _start_packed(self, group: list[VehicleSpec], run_dir: Path, setup: Callable[[], None]) -> None:
        vehicle_dirs = [run_dir / f"vehicle-{s.index}" for s in group]
        for d in vehicle_dirs:
            d.mkdir(parents=True, exist_ok=True)
        workdir = run_dir / f"simulator-{group[0].index}-{group[-1].index}"
        workdir.mkdir(parents=True, exist_ok=True)
        argv = self.packed_argv(group, workdir, vehicle_dirs)
        what = f"the simulator of vehicles {group[0].index}–{group[-1].index}"
        popen, out_p, err_p = self._popen(argv, workdir, what, setup, subprocess.PIPE)
        host = SimProcess(argv, workdir, out_p, err_p, popen, [s.index for s in group],
                          {s.instance: s.index for s in group})
        with self._lock:
            for s, d in zip(group, vehicle_dirs):
                self.procs.append(VehicleProc(s, argv, d, out_p, err_p, popen, host.started_s, host))

    def processes(self) -> list[VehicleProc]:
        """One :class:`VehicleProc` per OS process (the first vehicle of a shared one)."""
        seen: set[int] = set()
        out = []
        for p in self.procs:
            if p.pid not in seen:
                seen.add(p.pid)
                out.append(p)
        return out

    def vehicle_cpu_s(self) -> list[float | None]:
        """Per vehicle, in :attr:`procs` order: its simulator's CPU time so far in [s] (user +
        system), a shared process's split evenly among the vehicles it carries (so the sum is
        the simulators' total, counted once); None where the process is gone."""
        share: dict[int, int] = {}
        for p in self.procs:
            share[p.pid] = share.get(p.pid, 0) + 1
        cpu = {pid: proc_cpu_s(pid) for pid in share}
        return [None if cpu[p.pid] is None else cpu[p.pid] / share[p.pid] for p in self.procs]

    def kill_vehicle(self, index: int) -> None:
        """Make vehicle ``index`` die as a crashed simulator would (fault injection).

        Its own process: SIGKILL to its process group. A multi-vehicle process: ``kill
        INSTANCE`` on its control channel closes that vehicle's ports and connection and stops
        its physics, the others keep running; :meth:`poll` then reports it, once.
        """
        proc = self.procs[index]
        if proc.host is None:
            _killpg(proc.pid, signal.SIGKILL)
        else:
            proc.host.control(f"kill {proc.spec.instance}")

    def child_env(self) -> dict[str, str]:
        return dict(os.environ)

    def wait_listening(self, timeout_s: float, kick: bool = True) -> None:
        """Wait until every vehicle's MAVLink TCP port listens; SitlError if one dies first.

        With ``kick``, each vehicle gets a brief connection as soon as its port listens (see
        :func:`kick_vehicle`), so its clock and EKF start while the others are still starting.
        """
        deadline = time.monotonic() + timeout_s
        pending = {p.spec.port: p for p in self.procs}
        while pending:
            listening = listening_tcp_ports()
            for port in [p for p in pending if p in listening]:
                del pending[port]
                if kick:
                    kick_vehicle(port)
            for proc in pending.values():
                rc = proc.returncode
                if rc is not None:
                    ex = VehicleExit(proc.spec, proc.pid, rc, time.monotonic() - proc.started_s, proc.tail())
                    raise SitlError(f"{ex.message()} (before its port listened)")
            if not pending:
                break
            if time.monotonic() > deadline:
                names = ", ".join(p.spec.name for p in list(pending.values())[:3])
                raise SitlError(f"no MAVLink port listening after {timeout_s:.0f} s: {names}")
            time.sleep(0.05)

    def poll(self) -> list[VehicleExit]:
        """Vehicles that ended on their own since the last poll (not those :meth:`stop` ended),
        each reported once: every vehicle of a multi-vehicle process that died, and a vehicle
        that died alone inside one."""
        exits = []
        with self._lock:
            if self._stopping:
                return []
            procs = list(self.procs)
        for proc in procs:
            index = proc.spec.index
            if index in self._reported:
                continue
            rc = proc.popen.poll()
            host = proc.host
            inside = host.vehicle_exit(index) if host is not None else None
            if rc is None and inside is None:
                continue
            with self._lock:
                if self._stopping or index in self._reported:
                    continue
                self._reported.add(index)
            tail = proc.tail()
            if inside is not None:
                code, why, after = inside
                exits.append(VehicleExit(proc.spec, proc.pid, code, after, tail, host.describe(), why or "its simulator died"))
            else:
                after = time.monotonic() - proc.started_s
                exits.append(VehicleExit(proc.spec, proc.pid, rc, after, tail,
                                         host.describe() if host is not None else ""))
        return exits

    def alive(self) -> list[VehicleProc]:
        return [p for p in self.procs if p.returncode is None]

    def watch(self, on_exit: Callable[[VehicleExit], None], period_s: float = 0.2) -> None:
        """Call ``on_exit`` (from a daemon thread) within ``period_s`` of a vehicle dying."""
        if self._watcher is not None:
            return

        def loop() -> None:
            while not self._watch_stop.wait(period_s):
                for ex in self.poll():
                    try:
                        on_exit(ex)
                    except Exception:  # a reporting bug must not stop the watching
                        pass

        self._watcher = threading.Thread(target=loop, name="vehicle-watcher", daemon=True)
        self._watcher.start()

    def stop(self, timeout_s: float = 4.0) -> None:
        """Stop every vehicle: SIGTERM to each group, then SIGKILL; all gone within ``timeout_s``."""
        with self._lock:
            self._stopping = True
            procs = self.processes()
        self._watch_stop.set()
        for p in procs:
            if p.popen.poll() is None:
                _killpg(p.pid, signal.SIGTERM)
        deadline = time.monotonic() + max(0.5, timeout_s - 1.0)
        while time.monotonic() < deadline and any(p.popen.poll() is None for p in procs):
            time.sleep(0.05)
        for p in procs:
            if p.popen.poll() is None:
                _killpg(p.pid, signal.SIGKILL)
        # one deadline for all (waiting up to a second for each, in turn, took 35 s at 100
        # vehicles on a saturated machine, where a killed process needs CPU to finish exiting)
        deadline = time.monotonic() + 1.0
        for p in procs:
            try:
                p.popen.wait(timeout=max(0.01, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
            # The group may hold children of the vehicle (none expected): make sure.
            _killpg(p.pid, signal.SIGKILL)
            if p.popen.stdin is not None:
                try:
                    p.popen.stdin.close()
                except OSError:
                    pass

    def __enter__(self) -> "VehicleBackend":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def kick_vehicle(port: int) -> None:
    """Connect to a vehicle's SERIAL0 once and hang up.

    ArduPilot SITL does nothing until its first SERIAL0 client ("Waiting for connection"): no
    clock, no EKF; the embedded simulator imitates that. A brief connection lets it boot and
    converge while the GCS is still setting up; it accepts its real client after this one has
    gone.
    """
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=2.0):
            time.sleep(0.02)
    except OSError:
        pass


def _killpg(pgid: int, sig: int) -> None:
    try:
        os.killpg(pgid, sig)
    except (ProcessLookupError, PermissionError):
        pass


#: Environment variable that sets :class:`BuiltinBackend`'s vehicles per process where the
#: backend is made for you (``gcs transform``, ``gcs sitl up``): ``1`` = one process per vehicle.
VEHICLES_PER_PROCESS_ENV = "GCS_SIM_VEHICLES_PER_PROCESS"
#: Most vehicle × speedup one simulator process is given (100 vehicles at speedup 1, 25 at 4):
#: a packed process is single-threaded; at 100 vehicles hovering at speedup 1 it used a quarter
#: of a core on the 2-core VM (gcs bench sitl-packing).
MAX_VEHICLE_SPEEDUP_PER_PROCESS = 100.0


def auto_vehicles_per_process(n: int, speedup: float, cores: int) -> int:
    """Vehicles per simulator process when not told.

    Up to one vehicle per core: one process each (as ``arducopter``). More: as few processes as
    keep up, at most :data:`MAX_VEHICLE_SPEEDUP_PER_PROCESS` / speedup vehicles in one. A packed
    process's costs are mostly per tick, not per vehicle (one vectorised physics step, one
    loop), so fewer processes use less CPU: 100 vehicles hovering took 0.24 % of a core each in
    one process and 0.32 % in two (one per core) on the 2-core VM, and the one process was far
    from needing a core of its own.
    """
    if n <= max(cores, 1):
        return 1
    cap = max(1, int(MAX_VEHICLE_SPEEDUP_PER_PROCESS / max(speedup, 1e-9)))
    return max(1, min(n, cap))


def pack(n: int, per_process: int) -> list[range]:
    """Split vehicles 0..n-1 into consecutive groups of at most ``per_process``, sizes as even
    as they can be (13 by 7 → 7 + 6)."""
    if per_process < 1:
        raise ConfigError(f"vehicles per process must be >= 1, got {per_process}")
    k = math.ceil(n / per_process)
    base, extra = divmod(n, k) if k else (0, 0)
    out, start = [], 0
    for g in range(k):
        size = base + (1 if g < extra else 0)
        out.append(range(start, start + size))
        start += size
    return out


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


class BuiltinBackend(VehicleBackend):
    """The embedded ArduCopter-compatible simulator, several vehicles per Python process.

    ``vehicles_per_process``: 1 runs one process per vehicle (as ``arducopter``); None (default)
    takes ``$GCS_SIM_VEHICLES_PER_PROCESS``, else :func:`auto_vehicles_per_process` (one process
    per vehicle up to one vehicle per core, beyond that as few processes as keep up). A group of
    one vehicle runs the single-vehicle command line.

    It gets the same defaults chain as ArduPilot (our params file + the per-vehicle overlay), so
    parameters the simulator models (WP_YAW_BEHAVIOR, GUID_TIMEOUT, ...) match.
    """

    kind = "builtin"

    def __init__(self, python: str | None = None, extra_args: Sequence[str] = (),
                 gcs_params: str | os.PathLike = ap.GCS_PARAMS_FILE,
                 vehicles_per_process: int | None = None) -> None:
        super().__init__()
        self.python = python or sys.executable
        self.extra_args = list(extra_args)
        self.gcs_params = Path(gcs_params)
        if vehicles_per_process is None and os.environ.get(VEHICLES_PER_PROCESS_ENV):
            text = os.environ[VEHICLES_PER_PROCESS_ENV]
            try:
                vehicles_per_process = int(text)
            except ValueError:
                raise ConfigError(f"${VEHICLES_PER_PROCESS_ENV}={text!r} is not a whole number") from None
        if vehicles_per_process is not None and vehicles_per_process < 1:
            raise ConfigError(f"vehicles per process must be >= 1, got {vehicles_per_process}")
        self.vehicles_per_process = vehicles_per_process

    def ports_used(self, spec: VehicleSpec) -> list[tuple[int, int]]:
        # Like arducopter it opens SERIAL1/2 (5762/5763+10·i) after the first client.
        return [(p, socket.SOCK_STREAM) for p in ap.instance_ports(spec.instance).tcp]

    def per_process(self, specs: Sequence[VehicleSpec]) -> int:
        """Vehicles per process for this fleet."""
        if self.vehicles_per_process is not None:
            return self.vehicles_per_process
        return auto_vehicles_per_process(len(specs), max(s.speedup for s in specs), _cores())

    def process_groups(self, specs: Sequence[VehicleSpec]) -> list[list[VehicleSpec]]:
        specs = list(specs)
        groups: list[list[VehicleSpec]] = []
        start = 0
        while start < len(specs):   # runs of one speedup (a process has one clock rate)
            end = start
            while end < len(specs) and specs[end].speedup == specs[start].speedup:
                end += 1
            run = specs[start:end]
            groups += [[run[i] for i in r] for r in pack(len(run), self.per_process(run))]
            start = end
        return groups

    def _defaults(self, spec: VehicleSpec, workdir: Path) -> str:
        overlay = workdir / "vehicle.parm"
        overlay.write_text(ap.param_overlay_text(spec.sysid))
        return ",".join(str(p) for p in (self.gcs_params, overlay))

    def argv(self, spec: VehicleSpec, workdir: Path) -> list[str]:
        defaults = self._defaults(spec, workdir)
        return [self.python, "-m", "sitl.builtin", "--instance", str(spec.instance),
                "--sysid", str(spec.sysid), f"--home={spec.home_arg}",  # "=": argparse takes "-35.3,..." for an option
                "--speedup", f"{spec.speedup:g}", "--defaults", defaults, *self.extra_args]

    def packed_argv(self, specs: Sequence[VehicleSpec], workdir: Path,
                    vehicle_dirs: Sequence[Path]) -> list[str]:
        fleet = {"vehicles": [{"index": s.index, "instance": s.instance, "sysid": s.sysid,
                               "home": s.home_arg, "defaults": self._defaults(s, d)}
                              for s, d in zip(specs, vehicle_dirs)]}
        path = workdir / "fleet.json"
        path.write_text(json.dumps(fleet, indent=1))
        return [self.python, "-m", "sitl.builtin", "--fleet", str(path),
                "--speedup", f"{specs[0].speedup:g}", "--control-stdin", *self.extra_args]

    def child_env(self) -> dict[str, str]:
        env = dict(os.environ)
        # The vehicles run with their own working directory: make sure they import this checkout.
        root = str(Path(__file__).resolve().parent.parent)
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        env.setdefault("PYTHONUNBUFFERED", "1")
        return env

    def describe(self) -> str:
        per = "one process per vehicle" if self.vehicles_per_process == 1 else (
            f"up to {self.vehicles_per_process} vehicles per process" if self.vehicles_per_process
            else "vehicles packed into as few processes as keep up")
        return f"builtin (embedded ArduCopter-compatible simulator, {per})"


class ArduPilotBackend(VehicleBackend):
    """Real ArduPilot SITL: one ``arducopter`` process per vehicle, no MAVProxy."""

    kind = "ardupilot"

    def __init__(self, binary: str | os.PathLike, *, model: str = "+",
                 gcs_params: str | os.PathLike = ap.GCS_PARAMS_FILE,
                 extra_params: dict[str, float] | None = None) -> None:
        super().__init__()
        self.binary = ap.check_binary(binary)
        self.model = model
        self.gcs_params = Path(gcs_params)
        self.extra_params = dict(extra_params or {})
        self.tree_defaults = ap.tree_defaults_for(self.binary)

    def ports_used(self, spec: VehicleSpec) -> list[tuple[int, int]]:
        ports = ap.instance_ports(spec.instance)
        return [(p, socket.SOCK_STREAM) for p in ports.tcp] + [(ports.rc_in_udp, socket.SOCK_DGRAM)]

    def preflight(self, specs: Sequence[VehicleSpec]) -> None:
        ap.check_binary(self.binary)
        if not self.gcs_params.is_file():
            raise SitlError(f"parameter file missing: {self.gcs_params}")
        super().preflight(specs)

    def argv(self, spec: VehicleSpec, workdir: Path) -> list[str]:
        overlay = workdir / "vehicle.parm"
        overlay.write_text(ap.param_overlay_text(spec.sysid, self.extra_params))
        chain = ap.defaults_chain(self.binary, overlay, self.gcs_params)
        return ap.create_args_for_simulator(self.binary, instance=spec.instance, sysid=spec.sysid,
                                            home=spec.home_arg, speedup=spec.speedup, model=self.model,
                                            defaults=chain)

    def describe(self) -> str:
        src = f"defaults {self.tree_defaults}" if self.tree_defaults else "no copter.parm found next to it"
        text = f"ardupilot ({self.binary}; {src})"
        others = sorted(network_interfaces() - {"lo"})
        if others:
            # arducopter binds 0.0.0.0 with no option for loopback only.
            text += (f"; warning: SITL listens on every address and this namespace has {', '.join(others)}: "
                     "run inside `unshare -n` for loopback only")
        return text


def select_backend(kind: str = "auto", ardupilot_path: str | os.PathLike | None = None,
                   env: dict[str, str] | None = None) -> tuple[VehicleBackend, str]:
    """Pick a backend; returns it and one line saying which and why.

    ``auto``: ArduPilot if ``--ardupilot PATH``, ``$ARDUPILOT_SITL`` or ``arducopter`` on PATH is
    found, else the embedded simulator. ``ardupilot`` without any binary is an error.
    """
    if kind not in ("auto", "builtin", "ardupilot"):
        raise ConfigError(f"unknown backend {kind!r}: choose auto, builtin or ardupilot")
    if kind == "builtin":
        return BuiltinBackend(), "backend: builtin (embedded simulator)"
    binary = ap.resolve_binary(ardupilot_path, env)
    if binary is None:
        if kind == "ardupilot":
            raise SitlError("no ArduPilot SITL binary: pass --ardupilot PATH, set $ARDUPILOT_SITL, "
                            "or put arducopter on PATH")
        return BuiltinBackend(), ("backend: builtin (no ArduPilot SITL found: no --ardupilot, "
                                  "$ARDUPILOT_SITL or arducopter on PATH)")
    backend = ArduPilotBackend(binary)
    return backend, f"backend: {backend.describe()}"
