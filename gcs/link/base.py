"""What every vehicle link is: the :class:`VehicleLink` interface, its :class:`Telemetry`
snapshot and :class:`LinkConfig`. Fleet ENU frame ([m], [m/s]) throughout; implementations:
:mod:`gcs.link.mavsdk` (MAVLink through MAVSDK) and :mod:`gcs.link.fake` (tests)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from core.errors import ConfigError

# --------------------------------------------------------------------------------------------
# Telemetry snapshot and link configuration
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Telemetry:
    """Latest state of one vehicle, as cached by its link.

    pos_enu_m / vel_enu_mps : fleet ENU position [m] / velocity [m/s] (NaN until known).
    lat_deg, lon_deg, alt_amsl_m, rel_alt_m : geodetic position [deg, deg, m AMSL, m above home].
    mode : ArduCopter mode name ("GUIDED", "LAND", ...), "" until known.
    t_s : time.monotonic() of the last position update [s] (0 = never).
    health_* : MAVSDK health flags (position estimates, home, pre-arm checks).
    """

    name: str
    sysid: int
    pos_enu_m: np.ndarray
    vel_enu_mps: np.ndarray
    lat_deg: float = math.nan
    lon_deg: float = math.nan
    alt_amsl_m: float = math.nan
    rel_alt_m: float = math.nan
    mode: str = ""
    armed: bool = False
    in_air: bool = False
    health_local_ok: bool = False
    health_global_ok: bool = False
    health_home_ok: bool = False
    armable: bool = False
    last_statustext: str = ""
    t_s: float = 0.0

    @property
    def healthy(self) -> bool:
        """Position estimate ready and home set (what GUIDED flight needs)."""
        return self.health_local_ok and self.health_global_ok and self.health_home_ok

    @property
    def age_s(self) -> float:
        """Seconds since the last position update (inf if never)."""
        return time.monotonic() - self.t_s if self.t_s else math.inf

    def to_dict(self) -> dict:
        return {"name": self.name, "sysid": self.sysid, "pos_enu_m": [float(x) for x in self.pos_enu_m],
                "vel_enu_mps": [float(x) for x in self.vel_enu_mps], "lat_deg": self.lat_deg,
                "lon_deg": self.lon_deg, "alt_amsl_m": self.alt_amsl_m, "rel_alt_m": self.rel_alt_m,
                "mode": self.mode, "armed": self.armed, "in_air": self.in_air, "healthy": self.healthy,
                "armable": self.armable, "last_statustext": self.last_statustext, "age_s": self.age_s}


@dataclass(frozen=True)
class LinkConfig:
    """Telemetry rates [Hz] requested from the vehicle and operation tolerances.

    ArduCopter streams nothing until asked: these are sent as SET_MESSAGE_INTERVAL through
    MAVSDK's ``set_rate_*``.
    """

    rate_local_hz: float = 10.0      # LOCAL_POSITION_NED: pos/vel for control
    rate_global_hz: float = 5.0      # GLOBAL_POSITION_INT
    rate_health_hz: float = 2.0      # SYS_STATUS
    rate_home_hz: float = 1.0        # HOME_POSITION
    rate_landed_hz: float = 2.0      # EXTENDED_SYS_STATE
    rate_gps_hz: float = 1.0         # GPS_RAW_INT
    takeoff_tolerance_m: float = 0.5  # takeoff done within this of the target altitude
    landed_alt_m: float = 0.3        # below this relative altitude and disarmed = landed
    yaw_deg: float = 0.0             # heading held by setpoints [deg from north]

    def __post_init__(self) -> None:
        for name in ("rate_local_hz", "rate_global_hz", "rate_health_hz", "rate_home_hz",
                     "rate_landed_hz", "rate_gps_hz"):
            if not 0.0 < getattr(self, name) <= 100.0:
                raise ConfigError(f"{name} must be in (0, 100] Hz, got {getattr(self, name)}")


# --------------------------------------------------------------------------------------------
# The interface
# --------------------------------------------------------------------------------------------
@runtime_checkable
class VehicleLink(Protocol):
    """One vehicle, positions in the fleet ENU frame. All operations raise VehicleError."""

    name: str
    sysid: int

    async def wait_healthy(self, timeout_s: float = 60.0) -> None: ...
    async def set_guided(self, timeout_s: float = 5.0) -> None: ...
    async def arm(self, timeout_s: float = 30.0) -> None: ...
    async def takeoff(self, alt_m: float, timeout_s: float = 30.0) -> None: ...
    async def set_position_velocity_enu(self, pos_enu_m, vel_enu_mps=(0.0, 0.0, 0.0),
                                        yaw_deg: float | None = None, accel_enu_mps2=None) -> None: ...
    async def hold(self) -> None: ...
    async def land(self, timeout_s: float = 60.0) -> None: ...
    async def disarm(self, timeout_s: float = 5.0) -> None: ...
    def telemetry(self) -> Telemetry: ...
    async def close(self) -> None: ...


def statustext_suffix(link: VehicleLink) -> str:
    try:
        text = link.telemetry().last_statustext
    except Exception:
        text = ""
    return f"; last STATUSTEXT: {text!r}" if text else "; no STATUSTEXT received"


def vec3(v, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ConfigError(f"{name} must be 3 finite numbers, got {v!r}")
    return a
