"""The small, typed state the flight's parts share.

- :class:`Events`: the flight's event list (what summary.json and the dashboard show), stamped
  with mission time.
- :class:`Fleet`: the vehicles as every part sees them: ids and agents, the telemetry cache, the
  vehicle interfaces and their links, the MBC set (``active``), the lost ones, and the one
  conversion between mission ENU and each vehicle's NED (:mod:`mbc_gcs.frames`).
- :class:`Targets`: the set-point each streamed vehicle is sent, and which vehicles are streamed.
- :class:`Outcome`: how the flight is ending: the stop request (Ctrl-C, SIGTERM), who stopped
  it, why it aborted, the end action taken.
- :class:`FlightContext`: the mission, the options, the clock and the four above, handed to
  every part as one argument.

The parts (bring-up, streams, supervisor, MBC loop, end action, flight log) each take the pieces
they read and write; none reaches into another part.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..frames import Geodetic, mission_to_vehicle_ned, vehicle_ned_to_mission
from ..limits import SpeedLimits
from ..link import Link
from ..mission import AgentSpec, Mission
from ..setpoints import Ramp
from ..telemetry import TelemetryCache
from ..vehicle import Clock
from .options import GCS_SYSID, FlightOptions

__all__ = ("Events", "Fleet", "FlightContext", "Outcome", "Targets")

log = logging.getLogger("mbc_gcs").getChild("flight")


class Events:
    """The flight's events, each a dict with mission time ``t`` and ``event``."""

    def __init__(self, clock: Clock) -> None:
        self.clock = clock
        self.items: list[dict[str, Any]] = []

    def __call__(self, kind: str, **info: Any) -> None:
        self.items.append({"t": round(self.clock.now(), 3), "event": kind, **info})
        log.info("%s %s", kind, " ".join(f"{k}={v}" for k, v in info.items()))

    def vehicles(self, kind: str) -> list[int]:
        """The vehicles named in events of ``kind``, sorted."""
        return sorted({e["vehicle"] for e in self.items if e["event"] == kind})


class Fleet:
    """The mission's vehicles: identity, telemetry, interfaces, the MBC set and the frames."""

    def __init__(self, mission: Mission) -> None:
        self.origin = Geodetic(mission.origin.lat_deg, mission.origin.lon_deg, mission.origin.alt_m)
        self.agents: list[AgentSpec] = mission.agent_list()
        self.ids = [a.id for a in self.agents]
        self.cache = TelemetryCache(gcs_sysid=GCS_SYSID)
        self.vehicles: dict[int, Any] = {}
        """The vehicle interface per agent: MavlinkVehicle or mavsdk_backend.MavsdkVehicle."""
        self.link_of: dict[int, Link] = {}
        self.lost: set[int] = set()
        self.active = np.zeros(len(self.ids), dtype=bool)
        """The MBC set: which vehicles the engine moves (by index in ``ids``)."""
        self.last_active = np.ones(len(self.ids), dtype=bool)
        """The MBC set of the last iteration that had one."""

    def index(self, aid: int) -> int:
        return self.ids.index(aid)

    def start(self, aid: int) -> tuple[float, float, float]:
        s = self.agents[self.index(aid)].start
        return (float(s[0]), float(s[1]), float(s[2]))

    def starts(self) -> np.ndarray:
        return np.array([a.start for a in self.agents], dtype=float)

    def enu(self, aid: int) -> np.ndarray | None:
        """Vehicle ``aid``'s measured position in mission ENU [m], None until it has one."""
        v = self.cache.vehicles.get(aid)
        if v is None or v.pos_ned is None or v.origin is None:
            return None
        return vehicle_ned_to_mission(self.origin, v.origin, np.array(v.pos_ned))

    def ned(self, aid: int, enu: np.ndarray) -> tuple[float, float, float]:
        """A mission ENU point in vehicle ``aid``'s local NED frame [m]."""
        v = self.cache.vehicles[aid]
        assert v.origin is not None
        n = mission_to_vehicle_ned(self.origin, v.origin, enu)
        return (float(n[0]), float(n[1]), float(n[2]))

    def on_ground(self, aid: int) -> bool:
        v = self.cache.vehicles.get(aid)
        return v is not None and v.landed and not v.armed

    def reachable(self) -> list[int]:
        """The vehicles with an interface that are not lost."""
        return [a for a in self.ids if a in self.vehicles and a not in self.lost]


@dataclass
class Targets:
    """What the set-point stream sends, to the vehicles in ``streaming``: a NED target per
    vehicle, or a ramp towards it (:class:`Ramp`: the MBC steps, so the vehicle flies each step
    in its iteration instead of closing on it)."""

    ned: dict[int, tuple[float, float, float]] = field(default_factory=dict)
    streaming: set[int] = field(default_factory=set)
    ramps: dict[int, Ramp] = field(default_factory=dict)

    def hold(self, aid: int, ned: tuple[float, float, float]) -> None:
        """Vehicle ``aid`` holds at ``ned`` (its ramp, if any, ends)."""
        self.ramps.pop(aid, None)
        self.ned[aid] = ned

    def ramp(self, aid: int, start: tuple[float, float, float], end: tuple[float, float, float], t0: float,
             period_s: float) -> None:
        """Vehicle ``aid`` flies from ``start`` to ``end`` in ``period_s`` from ``t0``."""
        self.ned[aid] = end
        self.ramps[aid] = Ramp(start, end, t0, period_s)

    def setpoint(self, aid: int, now: float) -> tuple[tuple[float, float, float], tuple[float, float, float] | None] | None:
        """What to send vehicle ``aid`` at ``now``: a position and a feed-forward (or None)."""
        r = self.ramps.get(aid)
        if r is not None:
            return r.at(now)
        t = self.ned.get(aid)
        return None if t is None else (t, None)

    def stop(self, aid: int) -> None:
        self.streaming.discard(aid)


@dataclass
class Outcome:
    """How the flight ends."""

    stop: asyncio.Event = field(default_factory=asyncio.Event)
    """Set by Ctrl-C / SIGTERM: the loop ends and every vehicle lands."""
    stopped_by: str | None = None
    """SIGINT / SIGTERM, or 'operator' when every vehicle was taken from outside."""
    stop_detail: str | None = None
    """How the operator stopped the flight (with ``stopped_by``)."""
    abort: str | None = None
    """Why the flight ended early without an operator (every vehicle lost, failed safe)."""
    final_action: str | None = None
    phase: str = "starting"
    """starting, preflight, takeoff, mbc, landing / holding, done."""


@dataclass
class FlightContext:
    """What every part of a flight reads or writes: the mission, the options, the mission clock,
    and the shared state (events, fleet, targets, outcome). The parts get this and, where they
    need one, another part; they never reach into each other's attributes otherwise."""

    mission: Mission
    opts: FlightOptions
    clock: Clock
    events: Events
    fleet: Fleet
    targets: Targets
    outcome: Outcome
    say: Callable[[str], None]
    """Lines for the operator (links, what each vehicle waits for)."""
    speed: FlightSpeed | None = None
    """The speed limits the flight steps by (set at the end of the preflight)."""


@dataclass(frozen=True)
class FlightSpeed:
    """A flight's speed limits (the mission's, lowered to its vehicles'), where each axis came
    from, and a note per vehicle whose parameters could not all be read."""

    limits: SpeedLimits
    source: dict[str, str]
    notes: tuple[str, ...] = ()
