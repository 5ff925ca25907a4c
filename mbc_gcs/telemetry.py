"""The telemetry cache: what each vehicle last said, with timestamps (pure: time is passed in).

Feed every decoded message to :meth:`TelemetryCache.feed`; it keeps one
:class:`VehicleTelemetry` per system id (position, velocity, attitude, battery, mode, armed,
landed state, GPS, home and local origin, status texts, command acknowledgements). Messages from
system id 0 and from ground stations (HEARTBEAT type GCS, or our own system id) are ignored.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .frames import Geodetic, geodetic_to_enu, origin_from_home
from .protocol import COPTER_MODE_NAMES, PX4_AUTO_NAMES, PX4_MAIN_AUTO, PX4_MAIN_NAMES, mavlink

__all__ = ("TelemetryCache", "VehicleTelemetry", "mode_name")

ORIGIN_TOLERANCE_M = 1.0
"""Two origins closer than this are the same (a derived origin carries HOME_POSITION's 1e-7 deg
and millimetre rounding)."""



def mode_name(autopilot: int | None, base_mode: int, custom_mode: int) -> str:
    """A readable flight mode from HEARTBEAT fields (PX4 main/sub modes, ArduCopter numbers)."""
    if not base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return "UNKNOWN"
    if autopilot == mavlink.MAV_AUTOPILOT_PX4:
        main = (custom_mode >> 16) & 0xFF
        sub = (custom_mode >> 24) & 0xFF
        if main == PX4_MAIN_AUTO:
            return PX4_AUTO_NAMES.get(sub, f"AUTO.{sub}")
        return PX4_MAIN_NAMES.get(main, f"PX4.{main}")
    if autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
        return COPTER_MODE_NAMES.get(custom_mode, f"MODE{custom_mode}")
    return f"CUSTOM{custom_mode}"


@dataclass
class VehicleTelemetry:
    """The latest state of one vehicle; each ``*_t`` is the receive time [s, monotonic]."""

    sysid: int
    autopilot: int | None = None
    """HEARTBEAT.autopilot (12 PX4, 3 ArduPilot)."""
    base_mode: int = 0
    custom_mode: int = 0
    mode: str = "UNKNOWN"
    armed: bool = False
    system_status: int = 0
    heartbeat_t: float | None = None
    last_heard_t: float | None = None
    pos_ned: tuple[float, float, float] | None = None
    """LOCAL_POSITION_NED position [m, NED from the vehicle's local origin]."""
    vel_ned: tuple[float, float, float] | None = None
    """Velocity [m/s, NED]."""
    pos_t: float | None = None
    lat_deg: float | None = None
    lon_deg: float | None = None
    alt_m: float | None = None
    """Altitude [m AMSL] (GLOBAL_POSITION_INT)."""
    rel_alt_m: float | None = None
    """Altitude above home [m]."""
    global_t: float | None = None
    roll_deg: float | None = None
    pitch_deg: float | None = None
    yaw_deg: float | None = None
    attitude_t: float | None = None
    battery_pct: float | None = None
    voltage_v: float | None = None
    battery_t: float | None = None
    gps_fix: int | None = None
    satellites: int | None = None
    health: int | None = None
    """SYS_STATUS.onboard_control_sensors_health bits."""
    home: Geodetic | None = None
    home_ned: tuple[float, float, float] | None = None
    """Home in the local frame (HOME_POSITION x, y, z)."""
    origin: Geodetic | None = None
    """The local NED origin: the estimator's (GPS_GLOBAL_ORIGIN), or until that comes derived from
    HOME_POSITION's global and local coordinates together (home minus home's x, y, z), never
    from home alone: PX4 moves home where it arms and lands, its local origin stays."""
    origin_source: str | None = None
    """'gps_global_origin' or 'home_position'."""
    origin_changes: list[tuple[float, Geodetic | None, Geodetic, float]] = field(default_factory=list)
    """Changes of the origin by more than ``ORIGIN_TOLERANCE_M``: (time, old, new, moved [m])."""
    landed_state: int | None = None
    """EXTENDED_SYS_STATE.landed_state when sent (1 on ground, 2 in air, 3 take-off, 4 landing)."""
    texts: deque[tuple[float, int, str]] = field(default_factory=lambda: deque(maxlen=50))
    acks: dict[int, tuple[int, float]] = field(default_factory=dict)
    """Last COMMAND_ACK per command id: (result, time)."""
    params: dict[str, float] = field(default_factory=dict)
    """PARAM_VALUE answers heard (name -> value)."""
    mode_changes: list[tuple[float, str]] = field(default_factory=list)
    arm_changes: list[tuple[float, bool]] = field(default_factory=list)

    @property
    def landed(self) -> bool:
        """On the ground: from EXTENDED_SYS_STATE when the vehicle sends it, otherwise disarmed,
        or low and still (ArduPilot sends no landed state unless asked)."""
        if self.landed_state is not None:
            return bool(self.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND)
        if not self.armed:
            return True
        alt = self.rel_alt_m if self.rel_alt_m is not None else (-self.pos_ned[2] if self.pos_ned else None)
        speed = math.hypot(*self.vel_ned) if self.vel_ned else None
        return alt is not None and speed is not None and alt < 0.5 and speed < 0.3

    def age(self, now: float) -> float:
        """Seconds since anything was heard from the vehicle (inf if never)."""
        return math.inf if self.last_heard_t is None else now - self.last_heard_t


class TelemetryCache:
    """Per-vehicle telemetry, fed with decoded MAVLink messages.

    Args:
        gcs_sysid: our own system id (its messages are ignored).
    """

    def __init__(self, gcs_sysid: int = 255) -> None:
        self.gcs_sysid = gcs_sysid
        self.vehicles: dict[int, VehicleTelemetry] = {}

    def feed(self, msg: Any, now: float) -> VehicleTelemetry | None:
        """Update the cache with one message; returns the vehicle it concerned (or None)."""
        sysid = msg.get_srcSystem()
        kind = msg.get_type()
        if sysid == 0 or sysid == self.gcs_sysid:
            return None
        if kind == "HEARTBEAT" and msg.type == mavlink.MAV_TYPE_GCS:
            return None
        if kind == "HEARTBEAT" and msg.get_srcComponent() != mavlink.MAV_COMP_ID_AUTOPILOT1:
            return None  # other components (cameras, gimbals) do not describe the vehicle
        v = self.vehicles.get(sysid)
        if v is None:
            if kind != "HEARTBEAT":
                return None  # a vehicle is discovered by its autopilot's heartbeat
            v = self.vehicles[sysid] = VehicleTelemetry(sysid)
        v.last_heard_t = now
        fn = _HANDLERS.get(kind)
        if fn is not None:
            fn(v, msg, now)
        return v


def _heartbeat(v: VehicleTelemetry, m: Any, now: float) -> None:
    v.autopilot = int(m.autopilot)
    v.base_mode = int(m.base_mode)
    v.custom_mode = int(m.custom_mode)
    v.system_status = int(m.system_status)
    v.heartbeat_t = now
    mode = mode_name(v.autopilot, v.base_mode, v.custom_mode)
    if mode != v.mode:
        v.mode = mode
        v.mode_changes.append((now, mode))
    armed = bool(v.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
    if armed != v.armed or not v.arm_changes:
        v.armed = armed
        v.arm_changes.append((now, armed))


def _local(v: VehicleTelemetry, m: Any, now: float) -> None:
    v.pos_ned = (float(m.x), float(m.y), float(m.z))
    v.vel_ned = (float(m.vx), float(m.vy), float(m.vz))
    v.pos_t = now


def _global(v: VehicleTelemetry, m: Any, now: float) -> None:
    v.lat_deg = m.lat * 1e-7
    v.lon_deg = m.lon * 1e-7
    v.alt_m = m.alt * 1e-3
    v.rel_alt_m = m.relative_alt * 1e-3
    v.global_t = now
    if v.vel_ned is None:
        v.vel_ned = (m.vx * 0.01, m.vy * 0.01, m.vz * 0.01)


def _attitude(v: VehicleTelemetry, m: Any, now: float) -> None:
    v.roll_deg, v.pitch_deg, v.yaw_deg = (math.degrees(m.roll), math.degrees(m.pitch), math.degrees(m.yaw))
    v.attitude_t = now


def _sys_status(v: VehicleTelemetry, m: Any, now: float) -> None:
    v.health = int(m.onboard_control_sensors_health)
    if m.battery_remaining >= 0:
        v.battery_pct = float(m.battery_remaining)
    v.voltage_v = m.voltage_battery * 1e-3
    v.battery_t = now


def _battery(v: VehicleTelemetry, m: Any, now: float) -> None:
    if m.battery_remaining >= 0:
        v.battery_pct = float(m.battery_remaining)
        v.battery_t = now


def _gps(v: VehicleTelemetry, m: Any, now: float) -> None:
    v.gps_fix = int(m.fix_type)
    v.satellites = int(m.satellites_visible)


def _home(v: VehicleTelemetry, m: Any, now: float) -> None:
    home = Geodetic(m.latitude * 1e-7, m.longitude * 1e-7, m.altitude * 1e-3)
    home_ned = (float(m.x), float(m.y), float(m.z))
    if home == v.home and home_ned == v.home_ned:
        return  # the same home again (it repeats at 1 Hz): nothing to derive again
    v.home, v.home_ned = home, home_ned
    if v.origin_source != "gps_global_origin":
        _set_origin(v, origin_from_home(v.home, np.array(v.home_ned)), "home_position", now)


def _origin(v: VehicleTelemetry, m: Any, now: float) -> None:
    _set_origin(v, Geodetic(m.latitude * 1e-7, m.longitude * 1e-7, m.altitude * 1e-3), "gps_global_origin", now)


def _set_origin(v: VehicleTelemetry, new: Geodetic, source: str, now: float) -> None:
    """A new origin: a change beyond the tolerance is recorded, and the position (in the old
    frame) is dropped, so positions are never mixed across frames."""
    old = v.origin
    v.origin_source = source
    if old is None:
        v.origin = new
        return
    moved = float(((geodetic_to_enu(old, new.lat_deg, new.lon_deg, new.alt_m)) ** 2).sum() ** 0.5)
    if moved <= ORIGIN_TOLERANCE_M:
        return  # the same origin (rounding); keep the first, so positions do not jitter
    v.origin = new
    v.origin_changes.append((now, old, new, moved))
    v.pos_ned = None  # pos_t stays: a vehicle with no position in the new frame for long is lost


def _ext_state(v: VehicleTelemetry, m: Any, now: float) -> None:
    v.landed_state = int(m.landed_state)


def _text(v: VehicleTelemetry, m: Any, now: float) -> None:
    text = m.text if isinstance(m.text, str) else m.text.decode(errors="replace")
    v.texts.append((now, int(m.severity), text.rstrip("\x00")))


def _param(v: VehicleTelemetry, m: Any, now: float) -> None:
    name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode(errors="replace")
    if math.isfinite(m.param_value) and len(v.params) < 2000:
        v.params[name.rstrip("\x00")] = float(m.param_value)


def _ack(v: VehicleTelemetry, m: Any, now: float) -> None:
    v.acks[int(m.command)] = (int(m.result), now)


_HANDLERS = {
    "HEARTBEAT": _heartbeat,
    "LOCAL_POSITION_NED": _local,
    "GLOBAL_POSITION_INT": _global,
    "ATTITUDE": _attitude,
    "SYS_STATUS": _sys_status,
    "BATTERY_STATUS": _battery,
    "GPS_RAW_INT": _gps,
    "HOME_POSITION": _home,
    "GPS_GLOBAL_ORIGIN": _origin,
    "EXTENDED_SYS_STATE": _ext_state,
    "STATUSTEXT": _text,
    "COMMAND_ACK": _ack,
    "PARAM_VALUE": _param,
}
