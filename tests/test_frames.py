"""Fleet ENU ↔ geodetic ↔ vehicle NED against hand cases (gcs/frames.py)."""

import math

import numpy as np
import pytest

from core.errors import ConfigError
from core.frames import (
    ARDUPILOT_EARTH_RADIUS_M, FleetFrame, GeoPoint, enu_from_ned_vector, geodetic_from_ned,
    homes_for_formation, ned_from_enu_vector, ned_from_geodetic, yaw_ned_deg_from_enu_rad,
)

ORIGIN = GeoPoint(47.397742, 8.545594, 488.0)  # a fleet origin (Zurich)
FRAME = FleetFrame(ORIGIN)


def test_origin_maps_to_zero():
    assert np.allclose(FRAME.enu_from_geodetic(ORIGIN), 0.0, atol=1e-9)


def test_one_arcsecond_of_latitude_north_at_equator():
    # Hand case: at the equator the WGS-84 meridional radius is a(1-e²) = 6 335 439.327 m,
    # so 0.001° of latitude is 6335439.327·π/180·0.001 = 110.574 m north, nothing east.
    frame = FleetFrame(GeoPoint(0.0, 0.0, 0.0))
    enu = frame.enu_from_geodetic(GeoPoint(0.001, 0.0, 0.0))
    assert enu[1] == pytest.approx(110.5743, abs=1e-3)
    assert enu[0] == pytest.approx(0.0, abs=1e-9)


def test_longitude_east_scale_at_60_degrees():
    # At φ = 60°, N = a/sqrt(1-e² sin²φ) = 6 394 209.2 m; east per 0.001° = N·cos60°·π/180·0.001.
    frame = FleetFrame(GeoPoint(60.0, 10.0, 0.0))
    n_rad = 6378137.0 / math.sqrt(1 - 6.69437999014e-3 * math.sin(math.radians(60)) ** 2)
    enu = frame.enu_from_geodetic(GeoPoint(60.0, 10.001, 0.0))
    assert enu[0] == pytest.approx(n_rad * 0.5 * math.radians(0.001), rel=1e-9)
    assert enu[0] == pytest.approx(55.80, abs=0.01)
    assert abs(enu[1]) < 1e-9


def test_altitude_is_up():
    enu = FRAME.enu_from_geodetic(GeoPoint(ORIGIN.lat_deg, ORIGIN.lon_deg, ORIGIN.alt_m + 12.5))
    assert np.allclose(enu, [0, 0, 12.5])


@pytest.mark.parametrize("pos", [(0, 0, 0), (10, 0, 0), (0, -25, 3), (312.5, -480.25, 55.0), (-900, 900, -20)])
def test_enu_geodetic_round_trip(pos):
    back = FRAME.enu_from_geodetic(FRAME.geodetic_from_enu(pos))
    assert np.allclose(back, pos, atol=1e-9)


def test_ned_about_own_origin_matches_ardupilot_formula():
    # ArduPilot: north = Δlat·1e7·LOCATION_SCALING_FACTOR, LOCATION_SCALING_FACTOR = 0.011131884502145034
    origin = GeoPoint(-35.363261, 149.165230, 584.0)
    p = GeoPoint(-35.363261 + 1e-4, 149.165230 + 2e-4, 590.0)
    ned = ned_from_geodetic(origin, p)
    assert ned[0] == pytest.approx(1e-4 * 1e7 * 0.011131884502145034, rel=1e-9)
    lat_mid = math.radians(-35.363261 + 0.5e-4)
    assert ned[1] == pytest.approx(2e-4 * 1e7 * 0.011131884502145034 * math.cos(lat_mid), rel=1e-9)
    assert ned[2] == pytest.approx(-6.0)
    assert ARDUPILOT_EARTH_RADIUS_M == 6378100.0


@pytest.mark.parametrize("ned", [(0, 0, 0), (5, -3, -10), (-150.0, 220.0, -40.0)])
def test_geodetic_ned_round_trip(ned):
    origin = GeoPoint(47.4, 8.5, 500.0)
    assert np.allclose(ned_from_geodetic(origin, geodetic_from_ned(origin, ned)), ned, atol=1e-9)


def _scales(lat_deg):
    """(north, east) ratio of ArduPilot-sphere metres to WGS-84 metres at a latitude."""
    e2 = 6.69437999014e-3
    s2 = math.sin(math.radians(lat_deg)) ** 2
    m = 6378137.0 * (1 - e2) / (1 - e2 * s2) ** 1.5
    n = 6378137.0 / math.sqrt(1 - e2 * s2)
    return ARDUPILOT_EARTH_RADIUS_M / m, ARDUPILOT_EARTH_RADIUS_M / n


def test_known_offset_between_two_origins():
    # Vehicle B's EKF origin stands 20 m east and 5 m north of the fleet origin (its home, on the
    # ground at the fleet altitude). The fleet point 10 m above the fleet origin is, for B,
    # 5 m south, 20 m west and 10 m up, in B's NED metres, which are ArduPilot's sphere metres:
    # at 47.4° a WGS-84 metre is 1.00126 of them north and 0.99818 east.
    home_b = FRAME.geodetic_from_enu((20.0, 5.0, 0.0))
    vf = FRAME.vehicle(home_b)
    ned = vf.ned_from_enu((0.0, 0.0, 10.0))
    kn, ke = _scales(ORIGIN.lat_deg)
    assert kn == pytest.approx(1.00126, abs=1e-5) and ke == pytest.approx(0.99818, abs=1e-5)
    assert np.allclose(ned, [-5.0 * kn, -20.0 * ke, -10.0], atol=1e-4)
    # and B's own origin is NED zero / ENU (20, 5, 0)
    assert np.allclose(vf.ned_from_enu((20.0, 5.0, 0.0)), 0.0, atol=1e-9)
    assert np.allclose(vf.origin_enu_m, [20.0, 5.0, 0.0], atol=1e-9)


def test_vehicle_frame_round_trip_and_two_vehicles_agree():
    a = FRAME.vehicle(FRAME.geodetic_from_enu((-30.0, 12.0, 0.0)))
    b = FRAME.vehicle(FRAME.geodetic_from_enu((45.0, -8.0, 1.5)))
    target = np.array([7.0, 3.0, 15.0])
    for vf in (a, b):
        assert np.allclose(vf.enu_from_ned(vf.ned_from_enu(target)), target, atol=1e-9)
    # The same fleet point is a different NED vector on each vehicle, offset by their origins:
    # b's origin is 20 m south, 75 m east and 1.5 m above a's.
    kn, ke = _scales(ORIGIN.lat_deg)
    diff_ned = a.ned_from_enu(target) - b.ned_from_enu(target)
    assert np.allclose(diff_ned, [-20.0 * kn, 75.0 * ke, -1.5], atol=1e-3)


def test_velocity_axis_swap():
    assert np.allclose(ned_from_enu_vector((1.0, 2.0, 3.0)), (2.0, 1.0, -3.0))
    assert np.allclose(enu_from_ned_vector(ned_from_enu_vector((1.5, -2.0, 0.25))), (1.5, -2.0, 0.25))


def test_yaw_conversion():
    assert yaw_ned_deg_from_enu_rad(math.pi / 2) == pytest.approx(0.0)  # ENU north → NED 0
    assert yaw_ned_deg_from_enu_rad(0.0) == pytest.approx(90.0)  # east


def test_homes_on_the_ground_under_the_formation():
    pts = np.array([[0.0, 0.0, 10.0], [5.0, 0.0, 10.0], [0.0, 5.0, 12.0]])
    homes = homes_for_formation(FRAME, pts, heading_deg=0.0)
    for (home, hdg), p in zip(homes, pts):
        assert hdg == 0.0
        assert home.alt_m == pytest.approx(ORIGIN.alt_m)
        assert np.allclose(FRAME.enu_from_geodetic(home), [p[0], p[1], 0.0], atol=1e-9)


def test_antimeridian():
    frame = FleetFrame(GeoPoint(10.0, 179.9999, 0.0))
    p = frame.geodetic_from_enu((50.0, 0.0, 0.0))
    assert p.lon_deg < 0  # wrapped past 180
    assert np.allclose(frame.enu_from_geodetic(p), [50.0, 0.0, 0.0], atol=1e-6)


@pytest.mark.parametrize("text", ["", "1", "a,b", "1,2,3,4", "95,0", "0,200", "nan,0"])
def test_bad_origins_rejected(text):
    with pytest.raises(ConfigError):
        GeoPoint.parse(text)


def test_parse_origin():
    assert GeoPoint.parse("47.1, 8.2, 400") == GeoPoint(47.1, 8.2, 400.0)
    assert GeoPoint.parse("47.1,8.2") == GeoPoint(47.1, 8.2, 0.0)
