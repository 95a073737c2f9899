"""Pure builders for ArduPilot SITL: ports, system ids, the `arducopter` argv, parameter overlays.

Nothing here starts a process: :mod:`sitl.backend` does that. Every function is deterministic and
unit-tested (tests/test_ardupilot_args.py).

Hard-won SITL facts (see /work/shared/ardupilot-sitl-facts.md) that the code below relies on:

* ``-I i`` shifts every port of the instance by +10·i: SERIAL0 (MAVLink) is TCP 5760+10·i,
  SERIAL1/2 TCP 5762/5763+10·i (opened only after a client connects to SERIAL0), RC input UDP
  5501+10·i. All listeners bind 0.0.0.0: run real SITL in a loopback-only network namespace.
* ``--sysid N`` sets ``MAV_SYSID`` (ArduPilot 4.7+); older releases call it ``SYSID_THISMAV``.
  We pass ``--sysid`` AND write both names into a per-vehicle defaults overlay (unknown names in
  a defaults file are ignored by ``AP_Param::read_param_defaults_file``).
* ``--defaults`` takes a comma-separated list of files; later files override earlier ones.
* ``-S`` is obsolete (ignored with a warning): never pass it.
* ``-w`` wipes the EEPROM so the defaults files apply even in a reused working directory.
"""

from __future__ import annotations

import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

from core.config import PORTS
from core.errors import ConfigError, SitlError

#: SERIAL0 TCP port of instance 0; each instance adds PORT_STRIDE (core.config.PORTS).
BASE_PORT = PORTS.mavlink_base
#: RC-input UDP port of instance 0.
RC_IN_PORT = 5501
PORT_STRIDE = PORTS.instance_stride
MAX_PORT = 65535
#: MAVSDK identifies itself as system 245 (compid 190): no vehicle may use it.
MAVSDK_SYSID = 245
#: Valid MAVLink system ids for vehicles (0 is broadcast).
SYSID_MIN, SYSID_MAX = 1, 255

#: Our shipped defaults file (copter frame, GUIDED-friendly settings).
GCS_PARAMS_FILE = Path(__file__).resolve().parent / "params" / "copter-gcs.parm"


@dataclass(frozen=True)
class InstancePorts:
    """The ports one SITL instance uses (TCP serials, UDP RC input)."""

    instance: int
    serial0_tcp: int
    serial1_tcp: int
    serial2_tcp: int
    rc_in_udp: int

    @property
    def tcp(self) -> tuple[int, ...]:
        return (self.serial0_tcp, self.serial1_tcp, self.serial2_tcp)


def serial0_port(instance: int) -> int:
    """MAVLink TCP port (SERIAL0) of SITL instance ``instance``: 5760 + 10·instance."""
    if instance < 0:
        raise ConfigError(f"instance must be >= 0, got {instance}")
    return PORTS.serial0(instance)


def instance_ports(instance: int) -> InstancePorts:
    """All ports of SITL instance ``instance`` (every port shifts by +10 per instance)."""
    base = serial0_port(instance)
    ports = InstancePorts(instance, base, base + 2, base + 3, RC_IN_PORT + PORT_STRIDE * instance)
    if max(ports.tcp) > MAX_PORT:
        raise ConfigError(f"instance {instance} would use TCP port {max(ports.tcp)} > {MAX_PORT}")
    return ports


def max_instances(first_instance: int = 0) -> int:
    """How many instances fit from ``first_instance`` before a port passes 65535."""
    last = (MAX_PORT - 3 - BASE_PORT) // PORT_STRIDE
    return max(0, last - first_instance + 1)


def sysid_sequence(n: int, first_sysid: int = 1) -> list[int]:
    """``n`` vehicle system ids from ``first_sysid`` upwards, skipping MAVSDK's own (245).

    Raises ConfigError when they do not fit in 1..255.
    """
    if n < 1:
        raise ConfigError(f"need at least 1 vehicle, got {n}")
    if not SYSID_MIN <= first_sysid <= SYSID_MAX:
        raise ConfigError(f"first system id must be in {SYSID_MIN}..{SYSID_MAX}, got {first_sysid}")
    ids = [s for s in range(first_sysid, SYSID_MAX + 1) if s != MAVSDK_SYSID][:n]
    if len(ids) < n:
        raise ConfigError(
            f"{n} vehicles need {n} MAVLink system ids but only {len(ids)} are free from "
            f"{first_sysid} to {SYSID_MAX} (245 is MAVSDK's own)"
        )
    return ids


def instance_sequence(n: int, first_instance: int = 0) -> list[int]:
    """``n`` consecutive instance numbers from ``first_instance``; ConfigError when ports run out."""
    if n < 1:
        raise ConfigError(f"need at least 1 vehicle, got {n}")
    if first_instance < 0:
        raise ConfigError(f"first instance must be >= 0, got {first_instance}")
    room = max_instances(first_instance)
    if n > room:
        raise ConfigError(
            f"{n} vehicles from instance {first_instance} need TCP ports up to "
            f"{serial0_port(first_instance + n - 1) + 3}, beyond {MAX_PORT} (room for {room})"
        )
    return list(range(first_instance, first_instance + n))


def format_home(lat_deg: float, lon_deg: float, alt_m: float, heading_deg: float) -> str:
    """``--home`` value ``LAT,LON,ALT,HDG`` (deg, deg, m AMSL, deg from north)."""
    for name, v in (("lat", lat_deg), ("lon", lon_deg), ("alt", alt_m), ("heading", heading_deg)):
        if not math.isfinite(v):
            raise ConfigError(f"home {name} must be finite, got {v!r}")
    # 1e-8 deg is ~1 mm: enough digits for a formation.
    return f"{lat_deg:.8f},{lon_deg:.8f},{alt_m:.3f},{heading_deg % 360.0:.1f}"


def create_args_for_simulator(
    binary: str | os.PathLike,
    *,
    instance: int,
    sysid: int,
    home: str,
    speedup: float = 1.0,
    model: str = "+",
    defaults: Sequence[str | os.PathLike] = (),
    wipe: bool = True,
) -> list[str]:
    """The argv of one ``arducopter`` SITL process (no MAVProxy).

    Parameters
    ----------
    binary : path to ``arducopter``.
    instance : SITL instance ``-I``; each increase shifts all the drone's ports by +10.
    sysid : MAVLink system id (``--sysid``, sets MAV_SYSID), 1..255 except 245.
    home : ``LAT,LON,ALT,HDG`` from :func:`format_home`.
    speedup : simulated time / wall time, > 0.
    model : SITL physics model (``+`` = plus quad).
    defaults : parameter files, later ones override earlier (``--defaults a,b,c``).
    wipe : pass ``-w`` so the defaults apply even over an old eeprom.bin.
    """
    if instance < 0:
        raise ConfigError(f"instance must be >= 0, got {instance}")
    instance_ports(instance)  # validates the port range
    if not SYSID_MIN <= sysid <= SYSID_MAX or sysid == MAVSDK_SYSID:
        raise ConfigError(f"system id must be in 1..255 and not 245 (MAVSDK), got {sysid}")
    if not (math.isfinite(speedup) and 0.0 < speedup <= 100.0):
        raise ConfigError(f"speedup must be in (0, 100], got {speedup}")
    if len(home.split(",")) != 4:
        raise ConfigError(f"home must be LAT,LON,ALT,HDG, got {home!r}")
    if not model:
        raise ConfigError("model must not be empty")
    args = [str(binary)]
    if wipe:
        args.append("-w")
    args += ["-I", str(instance), "--sysid", str(sysid), "--home", home,
             "--speedup", f"{speedup:g}", "--model", model]
    files = [str(p) for p in defaults]
    for f in files:
        if "," in f:
            raise ConfigError(f"defaults file path must not contain a comma: {f}")
    if files:
        args += ["--defaults", ",".join(files)]
    return args


def tree_defaults_for(binary: str | os.PathLike) -> Path | None:
    """The source tree's ``copter.parm`` for a binary built in that tree, or None.

    A waf build puts the binary at ``<tree>/build/sitl/bin/arducopter``; the autotest defaults
    are at ``<tree>/Tools/autotest/default_params/copter.parm``. The binary may be a symlink
    into the tree (e.g. on PATH), so both the given and the resolved path are tried.
    """
    candidates = []
    p = Path(binary)
    for b in (p, p.resolve()):
        # <tree>/build/<board>/bin/arducopter → parents[3] is <tree>
        if len(b.parents) >= 4:
            candidates.append(b.parents[3] / "Tools" / "autotest" / "default_params" / "copter.parm")
    for c in candidates:
        if c.is_file():
            return c
    return None


def param_overlay_text(sysid: int, extra: Mapping[str, float] | None = None) -> str:
    """Per-vehicle defaults overlay: the system id under both of its names, plus ``extra``.

    MAV_SYSID is the name from ArduPilot 4.7 on, SYSID_THISMAV before it; a defaults file with the
    other release's name is ignored silently, so writing both is safe on every release.
    """
    if not SYSID_MIN <= sysid <= SYSID_MAX or sysid == MAVSDK_SYSID:
        raise ConfigError(f"system id must be in 1..255 and not 245 (MAVSDK), got {sysid}")
    lines = ["# per-vehicle overlay written by formation-gcs", f"MAV_SYSID {sysid}", f"SYSID_THISMAV {sysid}"]
    for name, value in (extra or {}).items():
        if not name or not name.replace("_", "").isalnum() or not name.isupper():
            raise ConfigError(f"bad parameter name {name!r}")
        if not math.isfinite(float(value)):
            raise ConfigError(f"parameter {name} must be finite, got {value!r}")
        lines.append(f"{name} {float(value):g}")
    return "\n".join(lines) + "\n"


def defaults_chain(binary: str | os.PathLike, overlay_path: str | os.PathLike,
                   gcs_params: str | os.PathLike = GCS_PARAMS_FILE) -> list[Path]:
    """Defaults files in load order: tree copter.parm (if found), our params, the overlay."""
    chain: list[Path] = []
    tree = tree_defaults_for(binary)
    if tree is not None:
        chain.append(tree)
    chain += [Path(gcs_params), Path(overlay_path)]
    return chain


def resolve_binary(path: str | os.PathLike | None = None, env: Mapping[str, str] | None = None) -> Path | None:
    """The ``arducopter`` to use: ``path``, else ``$ARDUPILOT_SITL``, else ``arducopter`` on PATH.

    Returns None when none is given or found. A path given explicitly (argument or env) that is
    missing or not executable raises SitlError with one line naming it.
    """
    env = os.environ if env is None else env
    if path:
        return check_binary(path, "--ardupilot")
    if env.get("ARDUPILOT_SITL"):
        return check_binary(env["ARDUPILOT_SITL"], "$ARDUPILOT_SITL")
    found = shutil.which("arducopter", path=env.get("PATH"))
    return Path(found) if found else None


def check_binary(path: str | os.PathLike, source: str = "binary") -> Path:
    """Check that ``path`` is an executable file; SitlError otherwise (before anything starts)."""
    p = Path(path).expanduser()
    if p.is_dir():
        candidate = p / "build" / "sitl" / "bin" / "arducopter"
        if candidate.is_file():
            p = candidate  # a source tree was given
        else:
            raise SitlError(f"{source}: {p} is a directory, not the arducopter binary")
    if not p.exists():
        raise SitlError(f"{source}: ArduPilot SITL binary not found: {p}")
    if not p.is_file() or not os.access(p, os.X_OK):
        raise SitlError(f"{source}: {p} is not an executable file")
    return p
