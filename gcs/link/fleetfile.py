"""Fleet files: the vehicles of a fleet that gcs did not start, and a MAVLink probe of each.

A fleet file (TOML) lists one entry per vehicle, by any MAVSDK connection URL::

    origin = [47.397742, 8.545594, 488.0]   # optional fleet ENU origin (lat, lon, alt AMSL);
                                            # default: the first vehicle's home
    [[vehicle]]
    url = "tcpout://127.0.0.1:5760"         # tcpout://HOST:PORT, udpin://HOST:PORT, serial:///dev/X:BAUD
    # agent = "10.0.0.2"                    # optional: the address of the host whose agent
                                            # flies it (its UDP endpoint for predictions)
    # launch = "ssh pi@10.0.0.2"            # optional: a command prefix that starts a program
                                            # there (else gcs prints the agent's command line
                                            # and waits for it to connect)
    control = "10.0.0.1"                    # with agents elsewhere: this host's address as
                                            # they reach it (HOST or HOST:PORT; default port:
                                            # any free one, printed)

``gcs sitl up`` writes one for the fleet it started (:func:`write_fleet_file`). Before anything
is armed, :func:`probe_fleet` asks every vehicle over MAVLink (pymavlink, one-shot
REQUEST_MESSAGE only, so the vehicle's streams stay as they were): its sysid, home, position,
armed state and last STATUSTEXT. A duplicate sysid, an unreachable URL or a vehicle without a
home gets one line naming the vehicle (:class:`core.errors.VehicleError`).
"""

from __future__ import annotations

import concurrent.futures
import math
import os
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from core.errors import InputError, VehicleError
from core.frames import GeoPoint

URL_SCHEMES = ("tcpout", "tcp", "udpin", "udp", "udpout", "serial")


@dataclass(frozen=True)
class FleetEntry:
    """One vehicle of a fleet file: its MAVSDK URL, optionally the host of its agent."""

    url: str
    agent: str | None = None
    launch: str | None = None  #: command prefix that runs a program on the agent's host


@dataclass(frozen=True)
class FleetFile:
    """A parsed fleet file. ``origin``: the fleet ENU origin, or None (the first vehicle's home)."""

    vehicles: tuple[FleetEntry, ...]
    origin: GeoPoint | None = None
    path: str = ""
    control: str | None = None  #: the orchestrator's control address (HOST or HOST:PORT)

    @property
    def remote_agents(self) -> bool:
        """Some vehicle's agent runs on another host."""
        return any(v.agent for v in self.vehicles)

    def control_address(self) -> tuple[str, int]:
        """(host, port) the orchestrator listens on for agents (port 0: any free one)."""
        if self.control is None:
            return "127.0.0.1", 0
        host, sep, port = self.control.rpartition(":")
        return (host, int(port)) if sep else (self.control, 0)


def check_url(url: str, where: str) -> str:
    """``url`` if it is a MAVSDK connection URL we can probe, else InputError naming ``where``."""
    scheme, sep, rest = url.partition("://")
    if not sep or scheme not in URL_SCHEMES or not rest:
        raise InputError(f"{where}: url {url!r} is not a MAVSDK connection URL "
                         f"(tcpout://HOST:PORT, udpin://HOST:PORT, serial:///dev/X:BAUD)")
    if scheme != "serial":
        host, _, port = rest.rpartition(":")
        if not port.isdigit() or not 0 < int(port) < 65536:
            raise InputError(f"{where}: url {url!r} has no valid port")
    return url


def read_toml(path: str | os.PathLike, what: str, missing_hint: str = "") -> dict:
    """The parsed TOML file ``path``; one-line InputError naming ``what`` it is (a fleet file, a
    mission file) when it is missing, unreadable or not TOML."""
    p = Path(path)
    try:
        return tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise InputError(f"{what} {p} not found{missing_hint}") from None
    except OSError as exc:
        raise InputError(f"cannot read {what} {p}: {exc.strerror or exc}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{what} {p} is not valid TOML: {exc}") from None


def load_fleet_file(path: str | os.PathLike) -> FleetFile:
    """Read and check a fleet file; one-line InputError naming the entry and field."""
    p = Path(path)
    data = read_toml(p, "fleet file")
    unknown = set(data) - {"origin", "vehicle", "control"}
    if unknown:
        raise InputError(f"fleet file {p}: unknown field {sorted(unknown)[0]!r} (known: origin, control, vehicle)")
    control = data.get("control")
    if control is not None:
        host, sep, port = str(control).rpartition(":") if isinstance(control, str) else ("", "", "")
        if not isinstance(control, str) or not control or (sep and not (host and port.isdigit()
                                                                          and 0 < int(port) < 65536)):
            raise InputError(f"fleet file {p}: control must be \"HOST\" or \"HOST:PORT\", got {control!r}")
    origin = None
    if "origin" in data:
        o = data["origin"]
        if not (isinstance(o, list) and len(o) == 3 and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                             and math.isfinite(x) for x in o)):
            raise InputError(f"fleet file {p}: origin must be [lat_deg, lon_deg, alt_m_amsl], got {o!r}")
        try:
            origin = GeoPoint(float(o[0]), float(o[1]), float(o[2]))
        except InputError as exc:
            raise InputError(f"fleet file {p}: origin: {exc}") from None
    raw = data.get("vehicle")
    if not isinstance(raw, list) or not raw:
        raise InputError(f"fleet file {p}: no [[vehicle]] entries")
    entries = []
    seen: dict[str, int] = {}
    for i, v in enumerate(raw):
        where = f"fleet file {p}: vehicle {i}"
        if not isinstance(v, dict):
            raise InputError(f"{where} is not a table")
        bad = set(v) - {"url", "agent", "launch"}
        if bad:
            raise InputError(f"{where}: unknown field {sorted(bad)[0]!r} (known: url, agent, launch)")
        url = v.get("url")
        if not isinstance(url, str):
            raise InputError(f"{where}: field 'url' is missing or not a string")
        check_url(url, where)
        if url in seen:
            raise InputError(f"{where}: url {url} is vehicle {seen[url]}'s too")
        seen[url] = i
        agent = v.get("agent")
        if agent is not None and not (isinstance(agent, str) and agent):
            raise InputError(f"{where}: field 'agent' must be a host name or address")
        launch = v.get("launch")
        if launch is not None and not (isinstance(launch, str) and launch.strip()):
            raise InputError(f"{where}: field 'launch' must be a command prefix")
        if launch is not None and agent is None:
            raise InputError(f"{where}: 'launch' needs 'agent' (the address its agent listens on)")
        if agent is not None and control is None:
            raise InputError(f"{where}: its agent runs on {agent}: the fleet file needs control = "
                             "\"HOST\" (this host's address as the agents reach it)")
        entries.append(FleetEntry(url, agent, launch))
    return FleetFile(tuple(entries), origin, str(p), control)


def fleet_file_text(urls: list[str], origin: GeoPoint | None = None, comment: str = "") -> str:
    """The TOML text of a fleet file for ``urls`` (in vehicle order)."""
    lines = [f"# {line}" for line in comment.splitlines()] if comment else []
    if origin is not None:
        lines.append(f"origin = [{origin.lat_deg:.7f}, {origin.lon_deg:.7f}, {origin.alt_m:.2f}]  "
                     "# fleet ENU origin (lat, lon, alt AMSL)")
    for u in urls:
        lines += ["", "[[vehicle]]", f'url = "{u}"']
    return "\n".join(lines) + "\n"


def write_fleet_file(path: str | os.PathLike, urls: list[str], origin: GeoPoint | None = None,
                     comment: str = "") -> Path:
    """Write a fleet file atomically; returns its path."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_suffix(p.suffix + ".tmp")
    tmp.write_text(fleet_file_text(urls, origin, comment))
    os.replace(tmp, p)
    return p


# -- probe ------------------------------------------------------------------------------------------


@dataclass
class VehicleProbe:
    """What one vehicle said. Geodetic [deg, deg, m AMSL]; ``rel_alt_m`` above its home [m]."""

    index: int
    url: str
    link: str = "no heartbeat"   #: "ok" once an autopilot heartbeat arrived
    sysid: int | None = None
    home: GeoPoint | None = None
    position: GeoPoint | None = None
    rel_alt_m: float | None = None
    armed: bool = False
    mode: int | None = None
    statustexts: list[str] = field(default_factory=list)

    @property
    def last_statustext(self) -> str:
        return self.statustexts[-1] if self.statustexts else ""

    def name(self) -> str:
        return f"vehicle {self.index} ({self.url}" + (f", sysid {self.sysid})" if self.sysid else ")")

    def suffix(self) -> str:
        return f"; last STATUSTEXT: {self.last_statustext!r}" if self.last_statustext else ""


def pymavlink_address(url: str) -> tuple[str, int]:
    """(pymavlink device string, baud) for a MAVSDK connection URL."""
    scheme, _, rest = url.partition("://")
    if scheme in ("tcpout", "tcp"):
        return f"tcp:{rest}", 115200
    if scheme in ("udpin", "udp"):
        host, _, port = rest.rpartition(":")
        return f"udpin:{host or '0.0.0.0'}:{port}", 115200
    if scheme == "udpout":
        return f"udpout:{rest}", 115200
    dev, _, baud = rest.rpartition(":")
    if not baud.isdigit():
        return rest, 57600
    return dev, int(baud)


def probe_vehicle(index: int, url: str, *, heartbeat_timeout_s: float = 5.0, home_timeout_s: float = 30.0,
                  stop: Callable[[], bool] | None = None) -> VehicleProbe:
    """Ask the vehicle at ``url`` for its sysid, home, position and armed state. Never raises."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    out = VehicleProbe(index, url)
    device, baud = pymavlink_address(url)
    try:
        conn = mavutil.mavlink_connection(device, baud=baud, source_system=250, source_component=191,
                                          autoreconnect=False, retries=0)
    except Exception as exc:  # noqa: BLE001 - refused, no such device: said in one line
        out.link = f"cannot connect ({type(exc).__name__}: {exc})"
        return out
    try:
        t0 = time.monotonic()
        last_req = 0.0
        while True:
            now = time.monotonic()
            if stop is not None and stop():
                break
            if out.sysid is None and now - t0 > heartbeat_timeout_s:
                break
            if out.sysid is not None and (out.home is not None and out.position is not None):
                break
            if now - t0 > heartbeat_timeout_s + home_timeout_s:
                break
            if out.sysid is not None and now - last_req > 1.0:
                for mid in (242, 33):  # HOME_POSITION, GLOBAL_POSITION_INT: one-shot
                    conn.mav.command_long_send(out.sysid, 1, 512, 0, mid, 0, 0, 0, 0, 0, 0)
                last_req = now
            try:
                msg = conn.recv_match(blocking=True, timeout=0.2)
            except (OSError, ConnectionError) as exc:
                out.link = f"connection lost ({type(exc).__name__})"
                return out
            if msg is None:
                continue
            t = msg.get_type()
            if t == "HEARTBEAT":
                if msg.get_srcComponent() != 1 or msg.type in (6, 18):  # GCS, onboard controller
                    continue
                if out.sysid is None:
                    out.sysid = msg.get_srcSystem()
                    out.link = "ok"
                if msg.get_srcSystem() == out.sysid:
                    out.armed = bool(msg.base_mode & 128)
                    out.mode = int(msg.custom_mode)
            elif out.sysid is None or msg.get_srcSystem() != out.sysid:
                continue
            elif t == "HOME_POSITION":
                out.home = GeoPoint(msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
            elif t == "GLOBAL_POSITION_INT" and (msg.lat or msg.lon):
                out.position = GeoPoint(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)
                out.rel_alt_m = msg.relative_alt * 1e-3
            elif t == "STATUSTEXT":
                out.statustexts.append(str(msg.text).strip("\x00 "))
    finally:
        try:
            conn.close()
        except Exception:  # noqa: BLE001
            pass
    return out


def probe_fleet(urls: list[str], *, heartbeat_timeout_s: float = 5.0, home_timeout_s: float = 30.0,
                stop: Callable[[], bool] | None = None) -> list[VehicleProbe]:
    """Probe every vehicle in parallel; raise VehicleError (one line, naming the vehicle) for an
    unreachable one, a duplicate sysid or a vehicle without a home or position."""
    with concurrent.futures.ThreadPoolExecutor(max_workers=max(1, min(32, len(urls)))) as pool:
        probes = list(pool.map(lambda a: probe_vehicle(a[0], a[1], heartbeat_timeout_s=heartbeat_timeout_s,
                                                        home_timeout_s=home_timeout_s, stop=stop),
                               enumerate(urls)))
    for p in probes:
        if p.link != "ok":
            raise VehicleError(f"{p.name()}: unreachable: {p.link}"
                               + (f" within {heartbeat_timeout_s:g} s" if p.link == "no heartbeat" else ""))
    by_sysid: dict[int, VehicleProbe] = {}
    for p in probes:
        if p.sysid in by_sysid:
            q = by_sysid[p.sysid]
            raise VehicleError(f"{p.name()}: duplicate sysid {p.sysid}, also vehicle {q.index} ({q.url}); "
                               "give every vehicle its own MAV_SYSID")
        by_sysid[p.sysid] = p
    for p in probes:
        if p.home is None or p.position is None:
            what = "home position" if p.home is None else "position"
            raise VehicleError(f"{p.name()}: no {what} within {home_timeout_s:g} s (not healthy)" + p.suffix())
    return probes


def probes_to_dict(probes: list[VehicleProbe]) -> list[dict[str, Any]]:
    """JSON-able view of probes (for the run's metadata)."""
    return [{"index": p.index, "url": p.url, "sysid": p.sysid, "armed": p.armed, "mode": p.mode,
             "rel_alt_m": p.rel_alt_m, "home": None if p.home is None else list(p.home.as_tuple()),
             "position": None if p.position is None else list(p.position.as_tuple()),
             "last_statustext": p.last_statustext} for p in probes]
