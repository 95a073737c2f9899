"""Embedded ArduCopter-compatible MAVLink 2 simulator: one vehicle, or many, per OS process.

Start it like ``arducopter``::

    python -m sitl.builtin --instance I --sysid S --home LAT,LON,ALT,HDG --speedup X
    python -m sitl.builtin --fleet FLEET.json --speedup X      # many vehicles, one process

Each vehicle serves MAVLink 2 on TCP 127.0.0.1:5760+10·I (SERIAL0); the process prints a
``READY ...`` line per vehicle once listening, then ``Waiting for connection ....``; each
vehicle's clock starts at its first client. Modules: :mod:`.vehicle` (physics + ArduCopter-like
controller, no I/O), :mod:`.fleet` (the same for many vehicles at once, numpy), :mod:`.params`
(parameter table), :mod:`.mavlink_server` (the MAVLink face of one vehicle), :mod:`.wire` (fast
MAVLink framing), :mod:`.host` (the process's loop), :mod:`.__main__` (CLI).
"""

from core.config import PORTS
from sitl.builtin.mavlink_server import ServerConfig, Simulator
from sitl.builtin.params import ParamStore
from sitl.builtin.vehicle import Vehicle, VehicleConfig

#: Prefix of the line printed on stdout once SERIAL0 listens (a launcher waits for it).
READY_PREFIX = "READY "

__all__ = ["READY_PREFIX", "ParamStore", "ServerConfig", "Simulator", "Vehicle",
           "VehicleConfig", "serial0_port"]


def serial0_port(instance: int) -> int:
    """TCP port of SERIAL0 for ``instance`` (ArduPilot SITL: 5760 + 10·instance)."""
    return PORTS.serial0(instance)
