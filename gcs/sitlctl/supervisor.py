"""A background fleet for ``gcs sitl up``: a detached supervisor process owns the vehicles.

``up`` checks everything it can (vehicle count, ports, binary) in the calling process, writes a
plan into a fresh run folder and starts ``python -m gcs.sitlctl.supervisor RUN_DIR`` in its own session.
The supervisor starts the vehicle processes (its children, with PR_SET_PDEATHSIG, so killing the
supervisor kills them), records the fleet in ``STATE_DIR/state.json`` and keeps watching: a
vehicle that dies is recorded there within 1 s (exit code, tail of its output) and appended to
``RUN_DIR/events.jsonl``, while the others keep running. SIGTERM/SIGINT/SIGHUP stop every vehicle
(within 5 s) and remove ``state.json``; the run folder (vehicle output, EEPROM, logs) stays.

``status`` reads state.json and asks each vehicle briefly over MAVLink (pymavlink:
HEARTBEAT + one-shot REQUEST_MESSAGE, so no stream rates are changed for later clients).
``down`` signals the supervisor and waits; if it does not go, it is killed, and any vehicle
still alive is killed by its process group.

Layout (``STATE_DIR`` defaults to ``logs/sitl``)::

    STATE_DIR/state.json                  the fleet that is up (absent when none is)
    STATE_DIR/run-YYYYmmdd-HHMMSS/        one folder per `up`
        plan.json  fleet.toml  supervisor.log  events.jsonl  vehicle-<i>/{stdout,stderr}.log, eeprom.bin ...

``fleet.toml`` is the fleet file (:mod:`gcs.link.fleetfile`) that ``gcs transform --fleet`` and
``gcs mission run --fleet`` fly; ``status`` prints its path.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable


from core.errors import ConfigError, SitlError
from core.formation import ground_homes_enu_m
from gcs.link.fleetfile import write_fleet_file
from core.frames import FleetFrame, GeoPoint, homes_for_formation
from sitl.backend import (
    ArduPilotBackend, BuiltinBackend, VehicleBackend, VehicleExit, VehicleSpec, make_specs,
    select_backend,
)

#: Default fleet origin: ArduPilot SITL's default home (CMAC, Canberra), ground at 584 m AMSL.
DEFAULT_ORIGIN = GeoPoint(-35.363261, 149.165230, 584.0)
DEFAULT_STATE_DIR = Path("logs") / "sitl"
STATE_VERSION = 1


def state_dir_default() -> Path:
    """``$GCS_SITL_DIR`` or ``logs/sitl`` (relative to the working directory)."""
    return Path(os.environ.get("GCS_SITL_DIR") or DEFAULT_STATE_DIR)


# --------------------------------------------------------------------------------------------
# Fleet plan: which vehicles, where
# --------------------------------------------------------------------------------------------
def default_formation_name(n: int) -> str:
    """`M` (the paper's 13-vehicle start set) for 13, else a line (n ≤ 3) or grid, 5 m spacing."""
    if n == 13:
        return "M"
    return "line" if n <= 3 else "grid"


def start_formation(n: int, name: str | None = None):
    """The start formation for ``n`` vehicles (gcs.catalog.resolve_formation)."""
    from gcs.catalog import resolve_formation

    name = name or default_formation_name(n)
    spacing = 5.0 if name in ("line", "grid") else None
    return resolve_formation(name, n, spacing_m=spacing)


@dataclass(frozen=True)
class FleetPlan:
    """Everything the supervisor needs to start a fleet (JSON round-trippable)."""

    backend: str                      # "builtin" | "ardupilot"
    ardupilot_binary: str | None
    origin: GeoPoint
    formation: str
    points_enu_m: tuple[tuple[float, float, float], ...]
    specs: tuple[VehicleSpec, ...]
    homes_note: str = ""

    @property
    def n(self) -> int:
        return len(self.specs)

    def to_dict(self) -> dict:
        return {"backend": self.backend, "ardupilot_binary": self.ardupilot_binary,
                "origin": dataclasses.asdict(self.origin), "formation": self.formation,
                "points_enu_m": [list(p) for p in self.points_enu_m], "homes_note": self.homes_note,
                "specs": [{"index": s.index, "instance": s.instance, "sysid": s.sysid,
                           "home": dataclasses.asdict(s.home), "heading_deg": s.heading_deg,
                           "speedup": s.speedup} for s in self.specs]}

    @classmethod
    def from_dict(cls, d: dict) -> "FleetPlan":
        specs = tuple(VehicleSpec(s["index"], s["instance"], s["sysid"], GeoPoint(**s["home"]),
                                  s["heading_deg"], s["speedup"]) for s in d["specs"])
        return cls(d["backend"], d.get("ardupilot_binary"), GeoPoint(**d["origin"]), d["formation"],
                   tuple(tuple(p) for p in d["points_enu_m"]), specs, d.get("homes_note", ""))

    def make_backend(self) -> VehicleBackend:
        if self.backend == "ardupilot":
            return ArduPilotBackend(self.ardupilot_binary)  # type: ignore[arg-type]
        return BuiltinBackend()

    @property
    def frame(self) -> FleetFrame:
        return FleetFrame(self.origin)


def plan_fleet(n: int, *, formation: str | None = None, backend: str = "auto", speedup: float = 1.0,
               origin: GeoPoint | None = None, ardupilot_path: str | None = None,
               first_instance: int = 0, first_sysid: int = 1) -> tuple[FleetPlan, VehicleBackend, str]:
    """Validate the request and lay out the fleet; returns (plan, backend, backend message).

    Nothing is started. Raises ConfigError/FormationError/SitlError with one line.
    """
    if n < 1:
        raise ConfigError(f"-n must be at least 1, got {n}")
    if not 0.0 < speedup <= 100.0:
        raise ConfigError(f"--speedup must be in (0, 100], got {speedup}")
    be, message = select_backend(backend, ardupilot_path)
    form = start_formation(n, formation)
    origin = origin or DEFAULT_ORIGIN
    frame = FleetFrame(origin)
    ground, note = ground_homes_enu_m(form.points_enu_m[:n])
    homes = homes_for_formation(frame, ground)
    specs = make_specs(homes, speedup=speedup, first_instance=first_instance, first_sysid=first_sysid)
    binary = str(be.binary) if isinstance(be, ArduPilotBackend) else None
    plan = FleetPlan(be.kind, binary, origin, form.name, tuple(tuple(map(float, p)) for p in form.points_enu_m[:n]),
                     tuple(specs), note)
    return plan, be, message


# --------------------------------------------------------------------------------------------
# State file
# --------------------------------------------------------------------------------------------
def proc_start_ticks(pid: int) -> int | None:
    """Process start time (clock ticks since boot, /proc/<pid>/stat field 22): tells PID reuse apart."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            stat = f.read().decode()
    except OSError:
        return None
    return int(stat[stat.rindex(")") + 2:].split()[19])


def same_process_alive(pid: int | None, start_ticks: int | None) -> bool:
    """True if ``pid`` runs and is the process recorded (same start time), not a zombie."""
    if not pid:
        return False
    ticks = proc_start_ticks(pid)
    if ticks is None or (start_ticks is not None and ticks != start_ticks):
        return False
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            stat = f.read().decode()
        return stat[stat.rindex(")") + 2] != "Z"
    except OSError:
        return False


class StateStore:
    """``state.json`` in the state folder: read, atomic write, remove."""

    def __init__(self, state_dir: Path) -> None:
        self.dir = Path(state_dir)
        self.path = self.dir / "state.json"
        self._lock = threading.Lock()

    def read(self) -> dict | None:
        try:
            return json.loads(self.path.read_text())
        except FileNotFoundError:
            return None
        except (OSError, ValueError) as exc:
            raise SitlError(f"cannot read {self.path}: {exc}") from None

    def write(self, state: dict) -> None:
        with self._lock:
            self.dir.mkdir(parents=True, exist_ok=True)
            tmp = self.path.with_suffix(f".tmp{os.getpid()}")
            tmp.write_text(json.dumps(state, indent=2))
            os.replace(tmp, self.path)

    def remove(self, only_if_run_dir: str | None = None) -> None:
        with self._lock:
            if only_if_run_dir is not None:
                cur = self.read()
                if cur is not None and cur.get("run_dir") != only_if_run_dir:
                    return  # another fleet's state
            try:
                self.path.unlink()
            except FileNotFoundError:
                pass

    def live(self) -> dict | None:
        """The state of a fleet whose supervisor still runs, else None (stale state removed)."""
        st = self.read()
        if st is None:
            return None
        if same_process_alive(st.get("supervisor_pid"), st.get("supervisor_start_ticks")):
            return st
        self._kill_leftovers(st)
        self.remove()
        return None

    @staticmethod
    def _kill_leftovers(st: dict) -> None:
        for v in st.get("vehicles", []):
            if same_process_alive(v.get("pid"), v.get("start_ticks")):
                try:
                    os.killpg(v["pid"], signal.SIGKILL)
                except OSError:
                    pass


# --------------------------------------------------------------------------------------------
# up / down
# --------------------------------------------------------------------------------------------
def up(plan: FleetPlan, backend: VehicleBackend, state_dir: Path, *, wait_s: float = 60.0,
       on_progress: Callable[[str], None] | None = None) -> dict:
    """Start ``plan`` in the background; returns the state once every vehicle's port listens.

    Checks before anything starts: no fleet already up (from this state folder), ports free,
    binary executable. If the supervisor fails, its error is raised (one line) and nothing
    stays running.
    """
    store = StateStore(state_dir)
    live = store.live()
    if live is not None:
        raise SitlError(f"a fleet of {len(live.get('vehicles', []))} vehicles is already up "
                        f"(supervisor pid {live['supervisor_pid']}, {live['run_dir']}): run `gcs sitl down` first")
    backend.preflight(plan.specs)
    run_dir = Path(state_dir) / time.strftime("run-%Y%m%d-%H%M%S")
    k = 1
    while run_dir.exists():
        run_dir = Path(state_dir) / (time.strftime("run-%Y%m%d-%H%M%S") + f"-{k}")
        k += 1
    run_dir.mkdir(parents=True)
    (run_dir / "plan.json").write_text(json.dumps(plan.to_dict(), indent=2))
    # the fleet as `gcs transform --fleet` / `gcs mission run --fleet` attach to it
    write_fleet_file(run_dir / "fleet.toml", [f"tcpout://127.0.0.1:{s.port}" for s in plan.specs], plan.origin,
                     comment=f"{plan.n} {plan.backend} vehicles started by `gcs sitl up` ({run_dir.name}); "
                             "fly them with `gcs transform --fleet` this file")
    log = open(run_dir / "supervisor.log", "wb")
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parent.parent)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    try:
        proc = subprocess.Popen([sys.executable, "-m", "gcs.sitlctl.supervisor", str(run_dir.resolve()),
                                 str(Path(state_dir).resolve())],
                                stdin=subprocess.DEVNULL, stdout=log, stderr=log, start_new_session=True,
                                close_fds=True, env=env)
    finally:
        log.close()
    try:
        return _wait_up(proc, store, run_dir, wait_s, on_progress)
    except BaseException:  # Ctrl-C or an error while waiting: nothing may stay behind
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()  # its vehicles die with it (PR_SET_PDEATHSIG)
        store.remove(only_if_run_dir=str(run_dir.resolve()))
        raise


def _wait_up(proc: subprocess.Popen, store: StateStore, run_dir: Path, wait_s: float,
             on_progress: Callable[[str], None] | None) -> dict:
    deadline = time.monotonic() + wait_s
    last_note = ""
    while True:
        st = store.read()
        if st is not None and st.get("run_dir") == str(run_dir.resolve()):
            if st.get("status") == "running":
                return st
            if st.get("status") == "failed":
                proc.wait(timeout=10)
                raise SitlError(st.get("error") or "the supervisor failed")
            note = st.get("note", "")
            if note and note != last_note and on_progress:
                on_progress(note)
                last_note = note
        rc = proc.poll()
        if rc is not None:
            tail = _tail(run_dir / "supervisor.log")
            raise SitlError(f"the fleet supervisor exited with code {rc} before the fleet was up"
                            + (f": {tail}" if tail else ""))
        if time.monotonic() > deadline:
            raise SitlError(f"the fleet was not up within {wait_s:.0f} s (see {run_dir}/supervisor.log)")
        time.sleep(0.05)


def _tail(path: Path, n: int = 2) -> str:
    try:
        lines = [l for l in path.read_text(errors="replace").splitlines() if l.strip()]
    except OSError:
        return ""
    return " | ".join(lines[-n:])


def down(state_dir: Path, timeout_s: float = 5.0) -> dict | None:
    """Stop the fleet that ``up`` started; returns its last state, or None if none was up."""
    store = StateStore(state_dir)
    st = store.read()
    if st is None:
        return None
    pid, ticks = st.get("supervisor_pid"), st.get("supervisor_start_ticks")
    deadline = time.monotonic() + timeout_s
    if same_process_alive(pid, ticks):
        try:
            os.kill(pid, signal.SIGTERM)
        except OSError:
            pass
        while same_process_alive(pid, ticks) and time.monotonic() < deadline - 0.5:
            time.sleep(0.05)
        if same_process_alive(pid, ticks):
            try:
                os.kill(pid, signal.SIGKILL)  # the vehicles die with it (PR_SET_PDEATHSIG)
            except OSError:
                pass
    StateStore._kill_leftovers(st)
    while time.monotonic() < deadline and any(
            same_process_alive(v.get("pid"), v.get("start_ticks")) for v in st.get("vehicles", [])):
        time.sleep(0.05)
    store.remove(only_if_run_dir=st.get("run_dir"))
    return st


async def connect_running_fleet(state_dir: Path | None = None, *, timeout_s: float = 30.0,
                                config=None):
    """Connect MAVSDK links to the fleet ``gcs sitl up`` started; returns (Fleet, state dict).

    Raises SitlError if no fleet is up. For orchestrators; an agent process that owns one vehicle
    reads ``state["vehicles"][i]["port"]`` and ``state["origin"]`` and calls
    ``MavsdkLink.connect(port, GeoPoint(**state["origin"]))`` itself.
    """
    from gcs.link.fleet import Fleet

    st = StateStore(Path(state_dir) if state_dir is not None else state_dir_default()).live()
    if st is None:
        raise SitlError("no fleet is up: start one with `gcs sitl up -n N`")
    alive = [v for v in st["vehicles"] if v.get("process") == "running"]
    if len(alive) != len(st["vehicles"]):
        dead = ", ".join(f"vehicle {v['index']} (exit code {v.get('exit_code')})" for v in st["vehicles"]
                         if v.get("process") != "running")
        raise SitlError(f"some vehicles of the fleet have exited: {dead}; restart with `gcs sitl down` and `up`")
    fleet = await Fleet.connect([v["port"] for v in alive], GeoPoint(**st["origin"]),
                                names=[f"vehicle {v['index']} (sysid {v['sysid']}, port {v['port']})" for v in alive],
                                timeout_s=timeout_s, config=config)
    return fleet, st


# --------------------------------------------------------------------------------------------
# The supervisor process
# --------------------------------------------------------------------------------------------
def _vehicle_state(spec: VehicleSpec, pid: int | None, workdir: str) -> dict:
    return {"index": spec.index, "instance": spec.instance, "sysid": spec.sysid, "port": spec.port,
            "home": dataclasses.asdict(spec.home), "pid": pid,
            "start_ticks": proc_start_ticks(pid) if pid else None, "workdir": workdir,
            "process": "running", "exit_code": None, "tail": ""}


def supervise(run_dir: Path, state_dir: Path) -> int:
    """Body of the detached supervisor: start, record, watch, stop on a signal."""
    run_dir, state_dir = Path(run_dir), Path(state_dir)
    plan = FleetPlan.from_dict(json.loads((run_dir / "plan.json").read_text()))
    store = StateStore(state_dir)
    events = open(run_dir / "events.jsonl", "a", buffering=1)
    stop_event = threading.Event()

    def on_signal(signum, frame) -> None:
        stop_event.set()

    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, on_signal)

    base = {"version": STATE_VERSION, "run_dir": str(run_dir), "supervisor_pid": os.getpid(),
            "supervisor_start_ticks": proc_start_ticks(os.getpid()), "backend": plan.backend,
            "ardupilot_binary": plan.ardupilot_binary, "origin": dataclasses.asdict(plan.origin),
            "formation": plan.formation, "points_enu_m": [list(p) for p in plan.points_enu_m],
            "homes_note": plan.homes_note, "speedup": plan.specs[0].speedup, "started_unix": time.time(),
            "fleet_file": str(run_dir / "fleet.toml")}
    state = dict(base, status="starting", note=f"starting {plan.n} {plan.backend} vehicles",
                 vehicles=[_vehicle_state(s, None, str(run_dir / f"vehicle-{s.index}")) for s in plan.specs])
    store.write(state)

    def event(kind: str, **kw: Any) -> None:
        events.write(json.dumps({"t_unix": time.time(), "event": kind, **kw}) + "\n")

    try:
        backend = plan.make_backend()
        procs = backend.start(plan.specs, run_dir)
    except Exception as exc:  # our errors and OS errors alike: record, exit non-zero
        msg = str(exc) or type(exc).__name__
        event("failed", error=msg)
        store.write(dict(state, status="failed", error=msg))
        print(f"error: {msg}", file=sys.stderr, flush=True)
        return 1
    # (the backend has already given each vehicle its first connection, which boots ArduPilot)
    state["vehicles"] = [_vehicle_state(p.spec, p.pid, str(p.workdir)) for p in procs]
    state.update(status="running", note="", up_unix=time.time())
    store.write(state)
    event("up", vehicles=len(procs), pids=[p.pid for p in procs])
    print(f"fleet up: {len(procs)} vehicles", flush=True)

    def on_exit(ex: VehicleExit) -> None:
        v = state["vehicles"][ex.spec.index]
        v.update(process="exited", exit_code=ex.returncode, tail=ex.tail)
        # the event first: whoever reads the state's "exited" finds the event already written
        event("vehicle-exited", index=ex.spec.index, sysid=ex.spec.sysid, exit_code=ex.returncode,
              message=ex.message())
        store.write(state)
        print(ex.message(), flush=True)

    backend.watch(on_exit, period_s=0.2)
    try:
        while not stop_event.wait(0.5):
            pass
    finally:
        backend.stop()
        event("down")
        store.remove(only_if_run_dir=str(run_dir))
        print("fleet down", flush=True)
    return 0


# --------------------------------------------------------------------------------------------
# status
# --------------------------------------------------------------------------------------------
MAV_SYS_STATUS_PREARM_CHECK = 0x10000000
ARDUCOPTER_MODES = {0: "STABILIZE", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL",
                    9: "LAND", 16: "POSHOLD", 17: "BRAKE", 21: "SMART_RTL"}


def query_vehicle(port: int, sysid: int, frame: FleetFrame, timeout_s: float = 3.0) -> dict:
    """Ask one vehicle over MAVLink: mode, armed, position (fleet ENU), health. Never raises.

    SERIAL0 takes one client at a time (ArduPilot SITL and the embedded simulator alike): when a
    flight holds it, the vehicle is asked on SERIAL1 (port + 2), which opens after the first
    SERIAL0 client. One-shot REQUEST_MESSAGE (512) for GLOBAL_POSITION_INT, SYS_STATUS and
    HOME_POSITION: unlike message intervals, these leave the vehicle's streams as they were.
    """
    first = _query_port(port, sysid, frame, 0.45 * timeout_s)
    if first["link"] == "ok":
        return first
    second = _query_port(port + 2, sysid, frame, 0.55 * timeout_s)
    if second["link"] == "ok":
        second["link_port"] = port + 2
        return second
    return first


def _query_port(port: int, sysid: int, frame: FleetFrame, timeout_s: float) -> dict:
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    out: dict[str, Any] = {"link": "no heartbeat", "link_port": port, "mode": "", "armed": None,
                           "pos_enu_m": None, "prearm_ok": None, "home_set": False, "statustext": ""}
    try:
        conn = mavutil.mavtcp(f"127.0.0.1:{port}", retries=0, source_system=250, source_component=190)
    except (OSError, Exception) as exc:  # connection refused, reset
        out["link"] = f"no connection ({exc.__class__.__name__})"
        return out
    try:
        deadline = time.monotonic() + timeout_s
        requested = False
        want = {"GLOBAL_POSITION_INT", "SYS_STATUS", "HOME_POSITION"}
        got: set[str] = set()
        last_req = 0.0
        while time.monotonic() < deadline and (not requested or not want <= got):
            msg = conn.recv_match(blocking=True, timeout=0.2)
            if requested and time.monotonic() - last_req > 0.7 and not want <= got:
                requested = False  # re-request what is missing
            if msg is None:
                continue
            if msg.get_srcSystem() != sysid:
                continue
            t = msg.get_type()
            if t == "HEARTBEAT" and msg.get_srcComponent() == 1:
                out["link"] = "ok"
                out["mode"] = ARDUCOPTER_MODES.get(msg.custom_mode, f"MODE{msg.custom_mode}")
                out["armed"] = bool(msg.base_mode & 128)
                if not requested:
                    for mid in (33, 1, 242):
                        conn.mav.command_long_send(sysid, 1, 512, 0, mid, 0, 0, 0, 0, 0, 0)
                    requested, last_req = True, time.monotonic()
            elif t == "GLOBAL_POSITION_INT":
                got.add(t)
                if msg.lat or msg.lon:
                    try:
                        p = frame.enu_from_geodetic(GeoPoint(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3))
                        out["pos_enu_m"] = [round(float(x), 2) for x in p]
                    except ConfigError:
                        pass
            elif t == "SYS_STATUS":
                got.add(t)
                present = msg.onboard_control_sensors_present & MAV_SYS_STATUS_PREARM_CHECK
                out["prearm_ok"] = bool(present and msg.onboard_control_sensors_health & MAV_SYS_STATUS_PREARM_CHECK)
            elif t == "HOME_POSITION":
                got.add(t)
                out["home_set"] = True
            elif t == "STATUSTEXT":
                out["statustext"] = msg.text
    finally:
        conn.close()
    return out


def health_word(v: dict) -> str:
    """One word for the status table."""
    if v.get("process") == "exited":
        return f"exited ({v.get('exit_code')})"
    if v.get("link") == "no heartbeat":
        return "no answer (another client connected?)"
    if v.get("link") != "ok":
        return "no link"
    if v.get("prearm_ok") and v.get("home_set"):
        return "ready"
    return "not ready"


def status(state_dir: Path, timeout_s: float = 3.0) -> dict | None:
    """The fleet's state with each vehicle's live MAVLink view, or None if no fleet is up."""
    store = StateStore(state_dir)
    st = store.live()
    if st is None:
        return None
    frame = FleetFrame(GeoPoint(**st["origin"]))
    vehicles = st.get("vehicles", [])
    with concurrent.futures.ThreadPoolExecutor(max_workers=max(1, min(32, len(vehicles)))) as pool:
        futs = [pool.submit(query_vehicle, v["port"], v["sysid"], frame, timeout_s)
                if v.get("process") == "running" else None for v in vehicles]
        for v, f in zip(vehicles, futs):
            if f is not None:
                v.update(f.result())
            if v.get("process") == "running" and not same_process_alive(v.get("pid"), v.get("start_ticks")):
                v["process"] = "exited"
            v["health"] = health_word(v)
    return st


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 2:
        print("usage: python -m gcs.sitlctl.supervisor RUN_DIR STATE_DIR", file=sys.stderr)
        return 2
    return supervise(Path(args[0]), Path(args[1]))


if __name__ == "__main__":
    sys.exit(main())
