"""Coordinate frames of the fleet: the ONLY module that converts between them.

Three frames meet here:

* **Geodetic**: WGS-84 latitude/longitude in [deg], altitude in [m] above mean sea level (AMSL),
  as the vehicles report in GLOBAL_POSITION_INT and as ``--home`` places them.
* **Fleet ENU** (``*_enu_m``, ``*_enu_mps``): one shared local tangent plane about the fleet
  origin (lat, lon, alt): x east, y north, z up, in [m]. Formations, assignment, DMPC and logs
  all live in this frame.
* **Vehicle local NED** (``*_ned_m``, ``*_ned_mps``): each vehicle's own frame about its own EKF
  origin (x north, y east, z down, in [m]), the frame of LOCAL_POSITION_NED and of
  SET_POSITION_TARGET_LOCAL_NED with ``MAV_FRAME_LOCAL_NED``. Every vehicle has a different origin
  (its home), so the same fleet point has a different NED vector on every vehicle.

Models and accuracy
-------------------
Fleet ENU ↔ geodetic is a local tangent plane with WGS-84 radii: north = Δφ·M(φ0) with the
meridional radius M at the origin latitude, east = Δλ·N(φm)·cos φm with the prime-vertical
radius N at the mid latitude φm = (φ0 + φ)/2, up = h − h0. Both directions are exact inverses of
each other (the north equation gives φ first, then φm is known). Against the true ellipsoid the
horizontal error is below 1 cm within 1 km of the origin; "up" ignores the Earth's curvature
(drop d²/2R: 2 mm at 150 m, 8 cm at 1 km). Fleets here span tens to a few hundred metres.

Vehicle NED ↔ geodetic uses ArduPilot's own convention (``Location::get_distance_NE`` in
``libraries/AP_Common/Location.cpp``): a sphere of radius 6 378 100 m, longitude scaled by
cos of the mid latitude, down = −(h − h_origin). Using the vehicle's own model means the NED
vector we send lands exactly on the latitude/longitude we meant, and a NED position read back maps
to the same fleet point as the vehicle's reported latitude/longitude. (Mixing the two models
would put a vehicle 100 m from its origin up to 18 cm off.) Consequence: a vehicle's NED metres
are ArduPilot's sphere metres, not WGS-84 metres: at 47.4° latitude one fleet metre north is
1.00126 NED metres, one metre east 0.99818 (±0.2 % everywhere); offsets from a vehicle's own
origin carry that scale, velocities (an axis swap) ignore it.

Velocities: the vehicle's NED axes and the fleet's ENU axes are parallel to within the meridian
convergence (Δλ·sin φ, 1.6e-5 rad at 1 km): ENU ↔ NED velocity is an axis swap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from core.errors import ConfigError

#: WGS-84 semi-major axis in [m] and first eccentricity squared.
WGS84_A_M = 6_378_137.0
WGS84_E2 = 6.694_379_990_14e-3
#: ArduPilot's RADIUS_OF_EARTH in [m] (libraries/AP_Math/definitions.h), the radius of its
#: local-NED ↔ Location conversions.
ARDUPILOT_EARTH_RADIUS_M = 6_378_100.0


@dataclass(frozen=True)
class GeoPoint:
    """A geodetic point: latitude, longitude in [deg] (WGS-84), altitude in [m] AMSL."""

    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0

    def __post_init__(self) -> None:
        for name in ("lat_deg", "lon_deg", "alt_m"):
            if not math.isfinite(getattr(self, name)):
                raise ConfigError(f"{name} must be a finite number, got {getattr(self, name)!r}")
        if not -89.0 <= self.lat_deg <= 89.0:
            # The tangent-plane model degenerates at the poles (cos φ → 0).
            raise ConfigError(f"latitude must be within ±89°, got {self.lat_deg}")
        if not -180.0 <= self.lon_deg <= 180.0:
            raise ConfigError(f"longitude must be within ±180°, got {self.lon_deg}")
        if not -500.0 <= self.alt_m <= 10_000.0:
            raise ConfigError(f"altitude must be within -500..10000 m AMSL, got {self.alt_m}")

    @classmethod
    def parse(cls, text: str) -> "GeoPoint":
        """Parse ``"LAT,LON[,ALT]"`` (degrees, degrees, metres AMSL); raise ConfigError."""
        parts = [p.strip() for p in text.split(",")]
        if len(parts) not in (2, 3):
            raise ConfigError(f"origin must be LAT,LON[,ALT], got {text!r}")
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise ConfigError(f"origin must be LAT,LON[,ALT] numbers, got {text!r}") from None
        return cls(*values)

    def as_tuple(self) -> tuple[float, float, float]:
        """(lat_deg, lon_deg, alt_m)."""
        return (self.lat_deg, self.lon_deg, self.alt_m)


def _wrap_lon_deg(dlon_deg: float) -> float:
    """Wrap a longitude difference into [-180, 180) [deg] (fleets may straddle the antimeridian)."""
    return (dlon_deg + 180.0) % 360.0 - 180.0


def _wgs84_radii_m(lat_rad: float) -> tuple[float, float]:
    """Meridional radius M and prime-vertical radius N of WGS-84 at a latitude, in [m]."""
    s2 = math.sin(lat_rad) ** 2
    w = math.sqrt(1.0 - WGS84_E2 * s2)
    return WGS84_A_M * (1.0 - WGS84_E2) / w**3, WGS84_A_M / w


def _as_vec3(v, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.shape != (3,):
        raise ConfigError(f"{name} must have 3 components, got shape {np.shape(v)}")
    return a


@dataclass(frozen=True)
class FleetFrame:
    """The fleet's ENU frame about ``origin`` (x east, y north, z up, [m])."""

    origin: GeoPoint

    def enu_from_geodetic(self, point: GeoPoint) -> np.ndarray:
        """Fleet ENU position in [m] of a geodetic point."""
        lat0 = math.radians(self.origin.lat_deg)
        lat = math.radians(point.lat_deg)
        m0, _ = _wgs84_radii_m(lat0)
        lat_mid = 0.5 * (lat0 + lat)
        _, n_mid = _wgs84_radii_m(lat_mid)
        north = (lat - lat0) * m0
        east = math.radians(_wrap_lon_deg(point.lon_deg - self.origin.lon_deg)) * n_mid * math.cos(lat_mid)
        return np.array([east, north, point.alt_m - self.origin.alt_m])

    def geodetic_from_enu(self, pos_enu_m) -> GeoPoint:
        """Geodetic point of a fleet ENU position in [m] (exact inverse of enu_from_geodetic)."""
        e, n, u = _as_vec3(pos_enu_m, "pos_enu_m")
        lat0 = math.radians(self.origin.lat_deg)
        m0, _ = _wgs84_radii_m(lat0)
        lat = lat0 + n / m0
        lat_mid = 0.5 * (lat0 + lat)
        _, n_mid = _wgs84_radii_m(lat_mid)
        lon_deg = self.origin.lon_deg + math.degrees(e / (n_mid * math.cos(lat_mid)))
        return GeoPoint(math.degrees(lat), _wrap_lon_deg(lon_deg), self.origin.alt_m + u)

    def vehicle(self, ekf_origin: GeoPoint) -> "VehicleFrame":
        """The local NED frame of a vehicle whose EKF origin is ``ekf_origin``."""
        return VehicleFrame(fleet=self, ekf_origin=ekf_origin)


def ned_from_geodetic(origin: GeoPoint, point: GeoPoint) -> np.ndarray:
    """Local NED in [m] of ``point`` about ``origin``, in ArduPilot's convention (see module doc)."""
    dlat_rad = math.radians(point.lat_deg - origin.lat_deg)
    lat_mid = math.radians(0.5 * (point.lat_deg + origin.lat_deg))
    north = dlat_rad * ARDUPILOT_EARTH_RADIUS_M
    east = math.radians(_wrap_lon_deg(point.lon_deg - origin.lon_deg)) * ARDUPILOT_EARTH_RADIUS_M * math.cos(lat_mid)
    return np.array([north, east, -(point.alt_m - origin.alt_m)])


def geodetic_from_ned(origin: GeoPoint, pos_ned_m) -> GeoPoint:
    """Geodetic point of a local NED position in [m] about ``origin`` (inverse of ned_from_geodetic)."""
    n, e, d = _as_vec3(pos_ned_m, "pos_ned_m")
    lat_deg = origin.lat_deg + math.degrees(n / ARDUPILOT_EARTH_RADIUS_M)
    lat_mid = math.radians(0.5 * (lat_deg + origin.lat_deg))
    lon_deg = origin.lon_deg + math.degrees(e / (ARDUPILOT_EARTH_RADIUS_M * math.cos(lat_mid)))
    return GeoPoint(lat_deg, _wrap_lon_deg(lon_deg), origin.alt_m - d)


def ned_from_enu_vector(v_enu) -> np.ndarray:
    """Swap the axes of a vector (velocity [m/s], acceleration, offset) from ENU to NED."""
    e, n, u = _as_vec3(v_enu, "vector (ENU)")
    return np.array([n, e, -u])


def enu_from_ned_vector(v_ned) -> np.ndarray:
    """Swap the axes of a vector (velocity [m/s], acceleration, offset) from NED to ENU."""
    n, e, d = _as_vec3(v_ned, "vector (NED)")
    return np.array([e, n, -d])


@dataclass(frozen=True)
class VehicleFrame:
    """One vehicle's local NED frame about its EKF origin, tied to the fleet ENU frame."""

    fleet: FleetFrame
    ekf_origin: GeoPoint

    def ned_from_enu(self, pos_enu_m) -> np.ndarray:
        """Vehicle local NED position in [m] of a fleet ENU position in [m]."""
        return ned_from_geodetic(self.ekf_origin, self.fleet.geodetic_from_enu(pos_enu_m))

    def enu_from_ned(self, pos_ned_m) -> np.ndarray:
        """Fleet ENU position in [m] of a vehicle local NED position in [m]."""
        return self.fleet.enu_from_geodetic(geodetic_from_ned(self.ekf_origin, pos_ned_m))

    @staticmethod
    def vel_ned_from_enu(vel_enu_mps) -> np.ndarray:
        """Velocity [m/s]: fleet ENU → vehicle NED (axes parallel at fleet scale)."""
        return ned_from_enu_vector(vel_enu_mps)

    @staticmethod
    def vel_enu_from_ned(vel_ned_mps) -> np.ndarray:
        """Velocity [m/s]: vehicle NED → fleet ENU (axes parallel at fleet scale)."""
        return enu_from_ned_vector(vel_ned_mps)

    @property
    def origin_enu_m(self) -> np.ndarray:
        """The vehicle's EKF origin in the fleet ENU frame, in [m]."""
        return self.fleet.enu_from_geodetic(self.ekf_origin)


def yaw_ned_deg_from_enu_rad(yaw_enu_rad: float) -> float:
    """Heading: ENU yaw (from east, counter-clockwise) [rad] → NED yaw (from north, clockwise) [deg]."""
    return (90.0 - math.degrees(yaw_enu_rad)) % 360.0


def homes_for_formation(frame: FleetFrame, points_enu_m, heading_deg: float = 0.0) -> list[tuple[GeoPoint, float]]:
    """Ground homes under formation points: each (x, y) on the ground (z = 0, origin altitude).

    The formation's z is the flight altitude; vehicles start on the ground below their slots.
    Returns (GeoPoint, heading [deg]) for ``--home LAT,LON,ALT,HDG``.
    """
    pts = np.asarray(points_enu_m, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ConfigError(f"formation points must be (n, 3) ENU metres, got shape {pts.shape}")
    return [(frame.geodetic_from_enu((x, y, 0.0)), heading_deg) for x, y, _z in pts]
