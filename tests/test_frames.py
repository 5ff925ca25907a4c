"""Frames: WGS-84 round trips, ENU/NED, mission to vehicle and back."""

from __future__ import annotations

import numpy as np
import pytest

from mbc_gcs.frames import (
    Geodetic,
    ecef_to_geodetic,
    enu_to_geodetic,
    enu_to_ned,
    geodetic_to_ecef,
    geodetic_to_enu,
    mission_to_vehicle_ned,
    ned_to_enu,
    vehicle_ned_to_mission,
)

ZURICH = Geodetic(47.397742, 8.545594, 488.0)


def test_ecef_round_trip() -> None:
    rng = np.random.default_rng(0)
    lat = rng.uniform(-89, 89, 200)
    lon = rng.uniform(-180, 180, 200)
    alt = rng.uniform(-100, 10_000, 200)
    la, lo, al = ecef_to_geodetic(geodetic_to_ecef(lat, lon, alt))
    np.testing.assert_allclose(la, lat, atol=1e-9)
    np.testing.assert_allclose(lo, lon, atol=1e-9)
    np.testing.assert_allclose(al, alt, atol=1e-4)


def test_known_ecef_point() -> None:
    # the equator at the prime meridian is one semi-major axis from the centre
    np.testing.assert_allclose(geodetic_to_ecef(0.0, 0.0, 0.0), [6378137.0, 0.0, 0.0])


def test_enu_directions_and_round_trip() -> None:
    east = enu_to_geodetic(ZURICH, np.array([100.0, 0.0, 0.0]))
    north = enu_to_geodetic(ZURICH, np.array([0.0, 100.0, 0.0]))
    up = enu_to_geodetic(ZURICH, np.array([0.0, 0.0, 100.0]))
    assert east[1] > ZURICH.lon_deg and abs(east[0] - ZURICH.lat_deg) < 1e-6
    assert north[0] > ZURICH.lat_deg and abs(north[1] - ZURICH.lon_deg) < 1e-9
    assert up[2] == pytest.approx(588.0, abs=1e-6)
    # 100 m north is about 0.0009 degrees of latitude
    assert (north[0] - ZURICH.lat_deg) * 111_200 == pytest.approx(100, rel=2e-3)
    pts = np.random.default_rng(1).uniform(-500, 500, (50, 3))
    back = geodetic_to_enu(ZURICH, *enu_to_geodetic(ZURICH, pts))
    np.testing.assert_allclose(back, pts, atol=1e-6)


def test_enu_ned_swap() -> None:
    p = np.array([[1.0, 2.0, 3.0]])
    np.testing.assert_array_equal(enu_to_ned(p), [[2.0, 1.0, -3.0]])
    np.testing.assert_array_equal(ned_to_enu(enu_to_ned(p)), p)


def test_mission_point_in_a_vehicle_frame() -> None:
    # a vehicle whose local origin is 125 m east of the mission origin, on the ground
    vo = Geodetic(*[float(v) for v in enu_to_geodetic(ZURICH, np.array([125.0, 0.0, 0.0]))])
    target = np.array([125.0, 200.0, 50.0])  # mission ENU: 200 m north of the vehicle, 50 m up
    ned = mission_to_vehicle_ned(ZURICH, vo, target)
    np.testing.assert_allclose(ned, [200.0, 0.0, -50.0], atol=0.05)  # curvature: a few cm at 125 m
    np.testing.assert_allclose(vehicle_ned_to_mission(ZURICH, vo, ned), target, atol=1e-6)


@pytest.mark.parametrize("offset_m", [[125.0, 0.0, 0.0], [-3000.0, 4000.0, 12.0], [40_000.0, -25_000.0, 300.0]])
def test_the_cached_plane_to_plane_map_equals_the_geodetic_route(offset_m: list[float]) -> None:
    vo = Geodetic(*[float(v) for v in enu_to_geodetic(ZURICH, np.array(offset_m))])
    rng = np.random.default_rng(3)
    ned = rng.uniform([-500, -500, -120], [500, 500, 0], size=(50, 3))
    via_geodetic = geodetic_to_enu(ZURICH, *enu_to_geodetic(vo, ned_to_enu(ned)))
    np.testing.assert_allclose(vehicle_ned_to_mission(ZURICH, vo, ned), via_geodetic, atol=1e-6)
    enu = rng.uniform([-500, -500, 0], [500, 500, 120], size=(50, 3))
    np.testing.assert_allclose(mission_to_vehicle_ned(ZURICH, vo, enu), enu_to_ned(geodetic_to_enu(vo, *enu_to_geodetic(ZURICH, enu))), atol=1e-6)
    np.testing.assert_allclose(vehicle_ned_to_mission(ZURICH, vo, mission_to_vehicle_ned(ZURICH, vo, enu)), enu, atol=1e-9)
