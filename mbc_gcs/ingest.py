"""What may come in: sticky routing by system id, and checks of every decoded message (pure:
time is passed in).

Nothing that arrives on a link is trusted before it is checked. Two gates, in this order:

- :class:`Bindings` (who): a system id is bound to the place (a link, and the UDP address on it)
  it was first heard from with a valid HEARTBEAT of an autopilot component. Frames claiming
  that id from anywhere else are dropped. A binding moves only when the vehicle has been silent
  at its old place for ``rebind_after_s`` and heartbeats come from the new one (a router
  restart, a radio changing ports). System ids outside the mission are unknown and dropped.
- :func:`check_message` (what): non-finite floats, out-of-range fields (latitude beyond 90 deg,
  enum values the dialect does not define, a battery beyond 100 %) and positions no vehicle can
  reach (beyond the envelope, or a jump faster than any quadrotor flies) are rejected.

Every rejection has a reason, so the flight can count them per vehicle and reason.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Hashable
from dataclasses import dataclass, field
from typing import Any

from .protocol import mavlink

__all__ = ("CHECKS", "Bindings", "PositionGate", "check_message", "is_autopilot_heartbeat")

_ENUMS = mavlink.enums


def _defined(enum: str, value: int) -> bool:
    """The dialect defines ``value`` in ``enum`` (its *_ENUM_END sentinel excluded)."""
    entry = _ENUMS.get(enum, {}).get(int(value))
    return entry is not None and not entry.name.endswith("_ENUM_END")


def is_autopilot_heartbeat(msg: Any) -> bool:
    """A HEARTBEAT of a vehicle's autopilot (not a ground station, not another component)."""
    return (msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == mavlink.MAV_COMP_ID_AUTOPILOT1
            and int(msg.type) != mavlink.MAV_TYPE_GCS and int(msg.autopilot) != mavlink.MAV_AUTOPILOT_INVALID
            and _defined("MAV_TYPE", msg.type) and _defined("MAV_AUTOPILOT", msg.autopilot))


@dataclass
class _Bound:
    where: Hashable
    last_t: float


@dataclass
class Bindings:
    """Sticky routing: which place each system id was proven at.

    Args:
        accept: the system ids expected (None: any id 1-254 may bind).
        rebind_after_s: silence at the old place after which a binding may move [s].
        gcs_sysid: our own id (frames claiming it are never a vehicle's).
    """

    accept: frozenset[int] | None = None
    rebind_after_s: float = 3.0
    gcs_sysid: int = 255
    bound: dict[int, _Bound] = field(default_factory=dict)
    on_event: Callable[[str, dict[str, Any]], None] | None = None
    """Called with ('bound' | 'rebound', info) when a binding is made or moves."""

    def admit(self, msg: Any, where: Hashable, now: float) -> str | None:
        """None if ``msg`` received at ``where`` comes from the vehicle it claims; else the reason."""
        sysid = msg.get_srcSystem()
        if sysid == self.gcs_sysid:
            return "own_sysid"
        if not 1 <= sysid <= 254 or (self.accept is not None and sysid not in self.accept):
            return "unknown_sysid"
        b = self.bound.get(sysid)
        if b is None:
            if not is_autopilot_heartbeat(msg):
                return "before_heartbeat"  # a vehicle is proven by its autopilot's heartbeat first
            self.bound[sysid] = _Bound(where, now)
            if self.on_event:
                self.on_event("bound", {"vehicle": sysid, "at": _show(where)})
            return None
        if b.where == where:
            b.last_t = now
            return None
        if is_autopilot_heartbeat(msg) and now - b.last_t >= self.rebind_after_s:
            old = b.where
            self.bound[sysid] = _Bound(where, now)
            if self.on_event:
                self.on_event("rebound", {"vehicle": sysid, "old": _show(old), "new": _show(where)})
            return None
        return "wrong_address"

    def places(self) -> set[Hashable]:
        """Every place some vehicle is bound to."""
        return {b.where for b in self.bound.values()}

    def where(self, sysid: int) -> Hashable | None:
        b = self.bound.get(sysid)
        return None if b is None else b.where


def _show(where: Hashable) -> str:
    if isinstance(where, tuple) and len(where) == 2 and isinstance(where[1], tuple):
        return f"{where[0]} {where[1][0]}:{where[1][1]}"
    return str(where[0] if isinstance(where, tuple) and where else where)


# -- content --------------------------------------------------------------------------------

_RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "GLOBAL_POSITION_INT": {"lat": (-90e7, 90e7), "lon": (-180e7, 180e7), "alt": (-1e6, 1e8),
                            "relative_alt": (-1e7, 1e8)},
    "HOME_POSITION": {"latitude": (-90e7, 90e7), "longitude": (-180e7, 180e7), "altitude": (-1e6, 1e8)},
    "GPS_GLOBAL_ORIGIN": {"latitude": (-90e7, 90e7), "longitude": (-180e7, 180e7), "altitude": (-1e6, 1e8)},
    "ATTITUDE": {"roll": (-3.1416, 3.1416), "pitch": (-3.1416, 3.1416), "yaw": (-6.2832, 6.2832)},
    "SYS_STATUS": {"battery_remaining": (-1, 100)},
    "BATTERY_STATUS": {"battery_remaining": (-1, 100)},
    "GPS_RAW_INT": {"lat": (-90e7, 90e7), "lon": (-180e7, 180e7)},
    "STATUSTEXT": {"severity": (0, 7)},
}
"""Physical or documented ranges of the fields the ground station reads."""

_ENUM_FIELDS: dict[str, dict[str, str]] = {
    "HEARTBEAT": {"type": "MAV_TYPE", "autopilot": "MAV_AUTOPILOT", "system_status": "MAV_STATE"},
    "EXTENDED_SYS_STATE": {"landed_state": "MAV_LANDED_STATE", "vtol_state": "MAV_VTOL_STATE"},
    "COMMAND_ACK": {"result": "MAV_RESULT"},
    "GPS_RAW_INT": {"fix_type": "GPS_FIX_TYPE"},
}

_FINITE: dict[str, tuple[str, ...]] = {
    "LOCAL_POSITION_NED": ("x", "y", "z", "vx", "vy", "vz"),
    "ATTITUDE": ("roll", "pitch", "yaw"),
    "HOME_POSITION": ("x", "y", "z"),
}
"""Float fields that must be finite (the ground station computes with them)."""

CHECKED = frozenset(_RANGES) | frozenset(_ENUM_FIELDS) | frozenset(_FINITE)
"""The message types :func:`check_message` looks into (the ones that change state)."""


def _checker(kind: str) -> Callable[[Any], str | None]:
    """One message type's check, built once (this runs for every frame: a few hundred ns)."""
    finite = _FINITE.get(kind, ())
    ranges = tuple(_RANGES.get(kind, {}).items())
    enums = tuple((name, {k for k, e in _ENUMS.get(enum, {}).items() if not e.name.endswith("_ENUM_END")})
                  for name, enum in _ENUM_FIELDS.get(kind, {}).items())
    isfinite = math.isfinite

    def check(msg: Any) -> str | None:
        # a sum of float32 fields is finite exactly when each one is (no overflow in float64)
        if finite and not isfinite(sum(getattr(msg, n) for n in finite)):
            return "non_finite"
        for name, (lo, hi) in ranges:
            v = getattr(msg, name)
            if not lo <= v <= hi:  # False for NaN too
                return "non_finite" if v != v else "out_of_range"
        for name, allowed in enums:
            if getattr(msg, name) not in allowed:
                return "undefined_enum"
        return None

    return check


CHECKS: dict[str, Callable[[Any], str | None]] = {kind: _checker(kind) for kind in CHECKED}
"""The check of each message type that has one (:func:`check_message` looks it up)."""


def check_message(msg: Any) -> str | None:
    """None if the fields the ground station reads are finite, in range and defined; else the reason."""
    fn = CHECKS.get(msg.get_type())
    return None if fn is None else fn(msg)


@dataclass
class PositionGate:
    """Positions a vehicle can have: within ``envelope_m`` of its local origin, and no jump from
    the last accepted position faster than ``max_speed_m_s`` (plus ``slack_m``).

    A vehicle whose estimate really moved (an estimator reset) keeps reporting the new place:
    after ``reanchor_s`` of consistent rejections the gate accepts it again (an event).
    """

    envelope_m: float = 1.0e4
    max_speed_m_s: float = 40.0
    slack_m: float = 5.0
    reanchor_s: float = 2.0
    last: dict[int, tuple[float, float, float, float]] = field(default_factory=dict)
    """Per vehicle: (t, x, y, z) of the last accepted position."""
    rejecting_since: dict[int, float] = field(default_factory=dict)

    def check(self, sysid: int, xyz: tuple[float, float, float], now: float) -> str | None:
        """None if accepted (and remembered), else the reason."""
        x, y, z = xyz
        if not math.isfinite(x + y + z):
            return "non_finite"
        env = self.envelope_m
        if not (-env <= x <= env and -env <= y <= env and -env <= z <= env):
            return "out_of_range"
        prev = self.last.get(sysid)
        if prev is not None:
            dt = now - prev[0] if now > prev[0] else 0.0
            dx, dy, dz = x - prev[1], y - prev[2], z - prev[3]
            reach = self.max_speed_m_s * dt + self.slack_m
            if dx * dx + dy * dy + dz * dz > reach * reach:
                since = self.rejecting_since.setdefault(sysid, now)
                if now - since < self.reanchor_s:
                    return "implausible_jump"
        if self.rejecting_since:
            self.rejecting_since.pop(sysid, None)
        self.last[sysid] = (now, x, y, z)
        return None

    def forget(self, sysid: int) -> None:
        """Start afresh (a new origin: positions are in another frame)."""
        self.last.pop(sysid, None)
        self.rejecting_since.pop(sysid, None)
