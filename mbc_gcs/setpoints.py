"""Position set-point messages as data (pure builders; encoded in one place, the link's codec).

A message spec is ``(name, fields)`` with the lower-case pymavlink message name. The builders
refuse non-finite or absurd values: a ground station must never send them (mavlink.md section 7:
ArduPilot SITL aborted on NaN set-points).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum, IntFlag

from .protocol import MessageSpec, mavlink

__all__ = (
    "FEEDFORWARD_TAPER",
    "MavFrame",
    "MessageSpec",
    "PositionTargetTypemask",
    "POSITION_ONLY",
    "POSITION_VELOCITY",
    "POSITION_YAW",
    "Ramp",
    "position_target_global_int",
    "position_target_local_ned",
)

MAX_LOCAL_M = 10_000.0
"""Largest local set-point accepted [m from the local origin]."""


class PositionTargetTypemask(IntFlag):
    """POSITION_TARGET_TYPEMASK (common.xml, values from pymavlink): set bits are fields to ignore."""

    X_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE
    Y_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
    Z_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE
    VX_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE
    VY_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
    VZ_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE
    AX_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
    AY_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
    AZ_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    FORCE_SET = mavlink.POSITION_TARGET_TYPEMASK_FORCE_SET
    YAW_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
    YAW_RATE_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE


class MavFrame(IntEnum):
    """MAV_FRAME values used for set-points (from pymavlink)."""

    GLOBAL = mavlink.MAV_FRAME_GLOBAL
    LOCAL_NED = mavlink.MAV_FRAME_LOCAL_NED
    GLOBAL_RELATIVE_ALT = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT
    GLOBAL_INT = mavlink.MAV_FRAME_GLOBAL_INT
    GLOBAL_RELATIVE_ALT_INT = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT


_T = PositionTargetTypemask
POSITION_ONLY = _T.VX_IGNORE | _T.VY_IGNORE | _T.VZ_IGNORE | _T.AX_IGNORE | _T.AY_IGNORE | _T.AZ_IGNORE | _T.YAW_IGNORE | _T.YAW_RATE_IGNORE
"""Position, no yaw: 0x0DF8 = 3576 (the ArduPilot wiki's 'Position' preset)."""
POSITION_YAW = _T.VX_IGNORE | _T.VY_IGNORE | _T.VZ_IGNORE | _T.AX_IGNORE | _T.AY_IGNORE | _T.AZ_IGNORE | _T.YAW_RATE_IGNORE
"""Position and yaw: 0x09F8 = 2552 (what MAVSDK sends for PositionNedYaw)."""
POSITION_VELOCITY = _T.AX_IGNORE | _T.AY_IGNORE | _T.AZ_IGNORE | _T.YAW_IGNORE | _T.YAW_RATE_IGNORE
"""Position with a velocity feed-forward, no yaw: 0x0DC0 = 3520 (the ArduPilot wiki's 'Position
& Velocity' preset; PX4 offboard takes the velocity as feed-forward)."""
MAX_FEEDFORWARD_M_S = 50.0
"""The largest velocity feed-forward a set-point may carry [m/s]."""


def _check(values: dict[str, float], limit: float | None = None) -> None:
    for name, v in values.items():
        if not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"set-point {name} is not a finite number: {v!r}")
        if limit is not None and abs(v) > limit:
            raise ValueError(f"set-point {name} = {v} m is beyond {limit:g} m")


def position_target_local_ned(
    target_system: int,
    north_m: float,
    east_m: float,
    down_m: float,
    yaw_deg: float | None = None,
    *,
    velocity_ned: tuple[float, float, float] | None = None,
    target_component: int = mavlink.MAV_COMP_ID_AUTOPILOT1,
    time_boot_ms: int = 0,
) -> MessageSpec:
    """SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED (PX4 offboard and ArduPilot guided).

    Args:
        target_system: the vehicle's system id.
        north_m, east_m, down_m: the position [m, NED from the vehicle's local origin].
        yaw_deg: heading [deg, 0 north, clockwise]; None leaves yaw alone.
        velocity_ned: a velocity feed-forward [m/s, NED] (no yaw then); None: position only.

    Raises:
        ValueError: a value is not finite or beyond :data:`MAX_LOCAL_M` (a velocity beyond
            :data:`MAX_FEEDFORWARD_M_S`), or both a yaw and a velocity.
    """
    _check({"north_m": north_m, "east_m": east_m, "down_m": down_m}, MAX_LOCAL_M)
    if yaw_deg is not None:
        _check({"yaw_deg": yaw_deg})
    vel = (0.0, 0.0, 0.0)
    if velocity_ned is not None:
        if yaw_deg is not None:
            raise ValueError("a set-point with a velocity feed-forward carries no yaw")
        _check(dict(zip(("vn_m_s", "ve_m_s", "vd_m_s"), velocity_ned)), MAX_FEEDFORWARD_M_S)
        vel = (float(velocity_ned[0]), float(velocity_ned[1]), float(velocity_ned[2]))
    mask = POSITION_ONLY if yaw_deg is None else POSITION_YAW
    if velocity_ned is not None:
        mask = POSITION_VELOCITY
    return (
        "set_position_target_local_ned",
        {
            "time_boot_ms": time_boot_ms, "target_system": target_system, "target_component": target_component,
            "coordinate_frame": int(MavFrame.LOCAL_NED), "type_mask": int(mask),
            "x": float(north_m), "y": float(east_m), "z": float(down_m), "vx": vel[0], "vy": vel[1], "vz": vel[2],
            "afx": 0.0, "afy": 0.0, "afz": 0.0, "yaw": math.radians(yaw_deg) if yaw_deg is not None else 0.0, "yaw_rate": 0.0,
        },
    )


def position_target_global_int(
    target_system: int,
    lat_deg: float,
    lon_deg: float,
    alt_m: float,
    *,
    relative_alt: bool,
    yaw_deg: float | None = None,
    target_component: int = mavlink.MAV_COMP_ID_AUTOPILOT1,
    time_boot_ms: int = 0,
) -> MessageSpec:
    """SET_POSITION_TARGET_GLOBAL_INT.

    Args:
        lat_deg, lon_deg: the position [deg].
        alt_m: altitude [m]: AMSL (frame GLOBAL, what PX4 accepts) or, with ``relative_alt``,
            above home (frame GLOBAL_RELATIVE_ALT, for ArduPilot).
    """
    _check({"lat_deg": lat_deg, "lon_deg": lon_deg, "alt_m": alt_m})
    if not (-90.0 <= lat_deg <= 90.0 and -180.0 <= lon_deg <= 180.0):
        raise ValueError(f"set-point latitude/longitude out of range: {lat_deg}, {lon_deg}")
    if abs(alt_m) > 20_000:
        raise ValueError(f"set-point altitude {alt_m} m is out of range")
    if yaw_deg is not None:
        _check({"yaw_deg": yaw_deg})
    mask = POSITION_ONLY if yaw_deg is None else POSITION_YAW
    frame = MavFrame.GLOBAL_RELATIVE_ALT if relative_alt else MavFrame.GLOBAL
    return (
        "set_position_target_global_int",
        {
            "time_boot_ms": time_boot_ms, "target_system": target_system, "target_component": target_component,
            "coordinate_frame": int(frame), "type_mask": int(mask),
            "lat_int": int(round(lat_deg * 1e7)), "lon_int": int(round(lon_deg * 1e7)), "alt": float(alt_m),
            "vx": 0.0, "vy": 0.0, "vz": 0.0, "afx": 0.0, "afy": 0.0, "afz": 0.0,
            "yaw": math.radians(yaw_deg) if yaw_deg is not None else 0.0, "yaw_rate": 0.0,
        },
    )


FEEDFORWARD_TAPER = 0.3
"""Over the last this share of a ramp its horizontal feed-forward falls linearly to zero, so a
vehicle slows before the target instead of overshooting it (the next step may turn, a neighbour
may be a separation beyond the target): it arrives on the position term, closing from behind.
The vertical feed-forward stays to the end: a climb goes on from step to step (the altitude
regulator's steps shrink near the target altitude, and with them the feed-forward)."""


@dataclass(frozen=True)
class Ramp:
    """A set-point that moves: from ``start`` to ``end`` [m, NED] between mission times ``t0``
    and ``t0 + period_s``, with the ramp's velocity as a feed-forward, then ``end``."""

    start: tuple[float, float, float]
    end: tuple[float, float, float]
    t0: float
    period_s: float

    def at(self, now: float) -> tuple[tuple[float, float, float], tuple[float, float, float] | None]:
        """The set-point and its feed-forward [m/s] at ``now`` (None once the ramp is done)."""
        f = (now - self.t0) / self.period_s
        if f >= 1.0:
            return self.end, None
        f = max(f, 0.0)
        s, e = self.start, self.end
        pos = (s[0] + f * (e[0] - s[0]), s[1] + f * (e[1] - s[1]), s[2] + f * (e[2] - s[2]))
        k = 1.0 / self.period_s
        kh = min(1.0, (1.0 - f) / FEEDFORWARD_TAPER) * k
        return pos, ((e[0] - s[0]) * kh, (e[1] - s[1]) * kh, (e[2] - s[2]) * k)
