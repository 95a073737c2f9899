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
"""

from __future__ import annotations

import ctypes
import os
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


@dataclass
class VehicleProc:
    """A running (or finished) vehicle process."""

    spec: VehicleSpec
    argv: list[str]
    workdir: Path
    stdout_path: Path
    stderr_path: Path
    popen: subprocess.Popen
    started_s: float = field(default_factory=time.monotonic)

    @property
    def pid(self) -> int:
        return self.popen.pid

    @property
    def returncode(self) -> int | None:
        """Exit code (negative: killed by that signal), or None while running."""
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
    """A vehicle process that ended on its own."""

    spec: VehicleSpec
    pid: int
    returncode: int
    after_s: float
    tail: str

    def message(self) -> str:
        """One line: who died, how, and its last output line(s)."""
        how = (f"killed by {signal.Signals(-self.returncode).name}" if self.returncode < 0
               else f"exited with code {self.returncode}")
        last = " | ".join(line.strip() for line in self.tail.splitlines()[-3:] if line.strip())
        return f"{self.spec.name} {how} after {self.after_s:.1f} s" + (f"; last output: {last}" if last else "")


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
            for spec in specs:
                if should_stop is not None and should_stop():
                    break
                workdir = run_dir / f"vehicle-{spec.index}"
                workdir.mkdir(parents=True, exist_ok=True)
                argv = self.argv(spec, workdir)
                out_p, err_p = workdir / "stdout.log", workdir / "stderr.log"
                with open(out_p, "wb") as out, open(err_p, "wb") as err:
                    try:
                        popen = subprocess.Popen(
                            argv, cwd=workdir, stdin=subprocess.DEVNULL, stdout=out, stderr=err,
                            start_new_session=True, preexec_fn=setup, close_fds=True,
                            env=self.child_env(),
                        )
                    except OSError as exc:
                        raise SitlError(f"cannot start {spec.name}: {argv[0]}: {exc.strerror}") from None
                with self._lock:
                    self.procs.append(VehicleProc(spec, argv, workdir, out_p, err_p, popen))
            if wait:
                self.wait_listening(self.start_timeout_s)
        except BaseException:
            self.stop()
            raise
        return list(self.procs)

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
        """Vehicles that ended on their own since the last poll (not those :meth:`stop` ended)."""
        exits = []
        with self._lock:
            if self._stopping:
                return []
            for proc in self.procs:
                rc = proc.returncode
                if rc is not None and proc.pid not in self._reported:
                    self._reported.add(proc.pid)
                    exits.append(VehicleExit(proc.spec, proc.pid, rc, time.monotonic() - proc.started_s, proc.tail()))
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
            procs = list(self.procs)
        self._watch_stop.set()
        for p in procs:
            if p.returncode is None:
                _killpg(p.pid, signal.SIGTERM)
        deadline = time.monotonic() + max(0.5, timeout_s - 1.0)
        while time.monotonic() < deadline and any(p.returncode is None for p in procs):
            time.sleep(0.05)
        for p in procs:
            if p.returncode is None:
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


class BuiltinBackend(VehicleBackend):
    """The embedded ArduCopter-compatible simulator, one Python process per vehicle.

    It gets the same defaults chain as ArduPilot (our params file + the per-vehicle overlay), so
    parameters the simulator models (WP_YAW_BEHAVIOR, GUID_TIMEOUT, ...) match.
    """

    kind = "builtin"

    def __init__(self, python: str | None = None, extra_args: Sequence[str] = (),
                 gcs_params: str | os.PathLike = ap.GCS_PARAMS_FILE) -> None:
        super().__init__()
        self.python = python or sys.executable
        self.extra_args = list(extra_args)
        self.gcs_params = Path(gcs_params)

    def ports_used(self, spec: VehicleSpec) -> list[tuple[int, int]]:
        # Like arducopter it opens SERIAL1/2 (5762/5763+10·i) after the first client.
        return [(p, socket.SOCK_STREAM) for p in ap.instance_ports(spec.instance).tcp]

    def argv(self, spec: VehicleSpec, workdir: Path) -> list[str]:
        overlay = workdir / "vehicle.parm"
        overlay.write_text(ap.param_overlay_text(spec.sysid))
        defaults = ",".join(str(p) for p in (self.gcs_params, overlay))
        return [self.python, "-m", "sitl.builtin", "--instance", str(spec.instance),
                "--sysid", str(spec.sysid), f"--home={spec.home_arg}",  # "=": argparse takes "-35.3,..." for an option
                "--speedup", f"{spec.speedup:g}", "--defaults", defaults, *self.extra_args]

    def child_env(self) -> dict[str, str]:
        env = dict(os.environ)
        # The vehicles run with their own working directory: make sure they import this checkout.
        root = str(Path(__file__).resolve().parent.parent)
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        env.setdefault("PYTHONUNBUFFERED", "1")
        return env

    def describe(self) -> str:
        return "builtin (embedded ArduCopter-compatible simulator)"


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
