"""Frames: mission ENU metres, geodetic coordinates and each vehicle's local NED frame.

The one module that converts between them. Mission coordinates are ENU (x east, y north, z up)
metres from the mission origin; a vehicle reports and takes LOCAL_NED positions (x north, y east,
z down) from its own local origin (PX4: the position of the first good estimate; ArduPilot: the
EKF origin, GPS_GLOBAL_ORIGIN), and global positions in degrees and metres (AMSL, or relative to
home). Conversions go through WGS-84 Earth-centred coordinates, so they are exact (to
floating-point rounding) whatever the distance between origins.

Pure numpy; arrays of points have shape (..., 3).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = (
    "Geodetic",
    "ecef_to_geodetic",
    "enu_to_ned",
    "geodetic_to_ecef",
    "geodetic_to_enu",
    "enu_to_geodetic",
    "mission_to_vehicle_ned",
    "origin_from_home",
    "ned_to_enu",
    "vehicle_ned_to_mission",
)

FloatArray = NDArray[np.float64]

WGS84_A = 6378137.0
"""WGS-84 semi-major axis [m]."""
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)


@dataclass(frozen=True)
class Geodetic:
    """A point on Earth: latitude and longitude [deg], altitude [m] (AMSL in MAVLink messages;
    treated as height above the ellipsoid here, which cancels in local differences)."""

    lat_deg: float
    lon_deg: float
    alt_m: float


def geodetic_to_ecef(lat_deg: FloatArray | float, lon_deg: FloatArray | float, alt_m: FloatArray | float) -> FloatArray:
    """Earth-centred, Earth-fixed coordinates [m], shape (..., 3)."""
    lat = np.radians(lat_deg)
    lon = np.radians(lon_deg)
    s = np.sin(lat)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * s * s)
    h = np.asarray(alt_m, dtype=float)
    x = (n + h) * np.cos(lat) * np.cos(lon)
    y = (n + h) * np.cos(lat) * np.sin(lon)
    z = (n * (1.0 - WGS84_E2) + h) * s
    return np.stack(np.broadcast_arrays(x, y, z), axis=-1)


def ecef_to_geodetic(ecef: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Latitude, longitude [deg] and altitude [m] of ECEF points (Bowring's method, then two
    Newton refinements; sub-millimetre for any altitude a quadrotor reaches)."""
    p = np.asarray(ecef, dtype=float)
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    lon = np.arctan2(y, x)
    r = np.hypot(x, y)
    b = WGS84_A * (1.0 - WGS84_F)
    ep2 = (WGS84_A**2 - b**2) / b**2
    theta = np.arctan2(z * WGS84_A, r * b)
    lat = np.arctan2(z + ep2 * b * np.sin(theta) ** 3, r - WGS84_E2 * WGS84_A * np.cos(theta) ** 3)
    for _ in range(2):
        s = np.sin(lat)
        n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * s * s)
        h = r / np.cos(lat) - n
        lat = np.arctan2(z, r * (1.0 - WGS84_E2 * n / (n + h)))
    s = np.sin(lat)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * s * s)
    h = r / np.cos(lat) - n
    return np.degrees(lat), np.degrees(lon), h


def _enu_basis(origin: Geodetic) -> FloatArray:
    lat = np.radians(origin.lat_deg)
    lon = np.radians(origin.lon_deg)
    sl, cl = np.sin(lat), np.cos(lat)
    so, co = np.sin(lon), np.cos(lon)
    # rows: east, north, up unit vectors in ECEF
    return np.array([[-so, co, 0.0], [-sl * co, -sl * so, cl], [cl * co, cl * so, sl]])


def geodetic_to_enu(origin: Geodetic, lat_deg: FloatArray | float, lon_deg: FloatArray | float, alt_m: FloatArray | float) -> FloatArray:
    """ENU metres of geodetic points from ``origin``, shape (..., 3)."""
    d = geodetic_to_ecef(lat_deg, lon_deg, alt_m) - geodetic_to_ecef(origin.lat_deg, origin.lon_deg, origin.alt_m)
    return d @ _enu_basis(origin).T


def enu_to_geodetic(origin: Geodetic, enu: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Latitude, longitude [deg] and altitude [m] of ENU points from ``origin``."""
    e = np.asarray(enu, dtype=float)
    ecef = geodetic_to_ecef(origin.lat_deg, origin.lon_deg, origin.alt_m) + e @ _enu_basis(origin)
    return ecef_to_geodetic(ecef)


def enu_to_ned(enu: FloatArray) -> FloatArray:
    """(east, north, up) -> (north, east, down), shape (..., 3)."""
    e = np.asarray(enu, dtype=float)
    return np.stack([e[..., 1], e[..., 0], -e[..., 2]], axis=-1)


def ned_to_enu(ned: FloatArray) -> FloatArray:
    """(north, east, down) -> (east, north, up), shape (..., 3)."""
    n = np.asarray(ned, dtype=float)
    return np.stack([n[..., 1], n[..., 0], -n[..., 2]], axis=-1)


@functools.lru_cache(maxsize=4096)
def _plane_to_plane(src: Geodetic, dst: Geodetic) -> tuple[FloatArray, FloatArray]:
    """The map from ENU at ``src`` to ENU at ``dst``: ``enu_dst = enu_src @ r + t``.

    Exact (to rounding), since both are the same ECEF point: ecef = O_src + enu_src @ B_src and
    enu_dst = (ecef - O_dst) @ B_dst.T, so r = B_src @ B_dst.T and t = (O_src - O_dst) @ B_dst.T.
    Cached per pair of origins: a flight converts every vehicle's position many times a second.
    """
    b_src, b_dst = _enu_basis(src), _enu_basis(dst)
    d = geodetic_to_ecef(src.lat_deg, src.lon_deg, src.alt_m) - geodetic_to_ecef(dst.lat_deg, dst.lon_deg, dst.alt_m)
    r, t = b_src @ b_dst.T, d @ b_dst.T
    r.setflags(write=False)
    t.setflags(write=False)
    return r, t


def mission_to_vehicle_ned(mission_origin: Geodetic, vehicle_origin: Geodetic, enu: FloatArray) -> FloatArray:
    """Mission ENU points [m] as a vehicle's LOCAL_NED set-points [m] (from its local origin)."""
    r, t = _plane_to_plane(mission_origin, vehicle_origin)
    return enu_to_ned(np.asarray(enu, dtype=float) @ r + t)


def vehicle_ned_to_mission(mission_origin: Geodetic, vehicle_origin: Geodetic, ned: FloatArray) -> FloatArray:
    """A vehicle's LOCAL_POSITION_NED [m] as mission ENU [m]."""
    r, t = _plane_to_plane(vehicle_origin, mission_origin)
    return ned_to_enu(ned) @ r + t


def origin_from_home(home: Geodetic, home_ned: FloatArray) -> Geodetic:
    """The local NED origin from home's global position and its local position together (as
    HOME_POSITION gives both): the point from which home lies at ``home_ned``."""
    ned = np.asarray(home_ned, dtype=float)
    lat, lon, alt = enu_to_geodetic(home, ned_to_enu(-ned))
    origin = Geodetic(float(lat), float(lon), float(alt))
    for _ in range(2):  # refine: the offset is expressed in the origin's tangent plane, not home's
        err = ned - enu_to_ned(geodetic_to_enu(origin, home.lat_deg, home.lon_deg, home.alt_m))
        lat, lon, alt = enu_to_geodetic(origin, ned_to_enu(-err))
        origin = Geodetic(float(lat), float(lon), float(alt))
    return origin
