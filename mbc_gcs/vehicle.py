"""One vehicle seen from the ground station: telemetry, commands with acknowledgement, dialects.

:class:`MavlinkVehicle` wraps a :class:`~mbc_gcs.link.Link` (shared by several vehicles or its
own) and a :class:`~mbc_gcs.telemetry.VehicleTelemetry`. Commands follow the MAVLink command
protocol (mavlink.md section 2.3): COMMAND_LONG, wait for the matching COMMAND_ACK, resend with
confirmation + 1 on time-out, a longer wait after IN_PROGRESS. The PX4 and ArduPilot dialects
(modes, take-off) are chosen from HEARTBEAT.autopilot. Times come from a :class:`Clock`, so a
dry run can run on the simulator's accelerated clock.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import AsyncIterator, Iterable
from dataclasses import dataclass
from typing import Any

from .link import Link
from .protocol import COPTER_MODE_NAMES, COPTER_MODES, FORCE_MAGIC, PX4_MODES, RESULT_NAMES, mavlink
from .setpoints import MessageSpec, position_target_local_ned
from .telemetry import VehicleTelemetry

__all__ = ("Clock", "CommandError", "MavlinkVehicle")

log = logging.getLogger("mbc_gcs").getChild("vehicle")

_m = mavlink
AUTOPILOT = _m.MAV_COMP_ID_AUTOPILOT1


class Clock:
    """Mission time: wall time times a speed-up (1 for real vehicles).

    ``follow``: another clock (with ``now()`` in mission seconds) this one reads instead of its
    own. A dry run follows the simulator's clock, which stands still while the machine cannot
    keep up, so the mission slows down with it instead of every message arriving whole mission
    seconds late.
    """

    def __init__(self, speedup: float = 1.0, follow: Any = None) -> None:
        self.speedup = speedup
        self._t0 = time.monotonic()
        self._follow = follow

    def follow(self, other: Any) -> None:
        """From now on read ``other``'s time (a dry run's simulator clock, once it runs)."""
        self._follow = other

    def now(self) -> float:
        """Mission seconds since the clock started (never decreasing)."""
        if self._follow is not None:
            return float(self._follow.now())
        return (time.monotonic() - self._t0) * self.speedup

    def to_mission(self, monotonic_s: float) -> float:
        """A (recent) monotonic timestamp as mission seconds."""
        if self._follow is not None:
            return self.now() - (time.monotonic() - monotonic_s) * self.speedup
        return (monotonic_s - self._t0) * self.speedup

    async def every(self, period_s: float) -> AsyncIterator[float]:
        """Yield the mission time every ``period_s`` on an absolute schedule (no drift); after a
        stall longer than a period it resynchronises instead of bursting to catch up."""
        t_next = self.now()
        while True:
            yield self.now()
            t_next += period_s
            now = self.now()
            if t_next < now - period_s:
                t_next = now
            await self.sleep(t_next - now)

    async def sleep(self, seconds: float) -> None:
        """Sleep for mission seconds (longer in wall time while a followed clock stands still)."""
        until = self.now() + max(0.0, seconds)
        await asyncio.sleep(max(0.0, seconds) / self.speedup)
        # the followed clock stood still: wait out the rest, polling no faster than every 2 ms
        # (spinning sleepers would keep the simulator from running, and so the clock stopped)
        while self._follow is not None and (left := until - self.now()) > 1e-4:
            await asyncio.sleep(max(left / self.speedup, 0.002))


class CommandError(Exception):
    """A command the vehicle refused or never acknowledged."""


@dataclass
class _Pending:
    command: int
    future: asyncio.Future[int]
    in_progress: bool = False


class MavlinkVehicle:
    """A vehicle reached over MAVLink (the ``mavlink`` backend; ``mavsdk_backend.MavsdkVehicle``
    has the same interface: ``request_streams``, ``set_mode``, ``arm``, ``disarm``, ``takeoff``,
    ``land``, ``rtl``, ``send_position_ned``, ``close``, ``tel``, ``sysid``, ``backend``).

    Args:
        sysid: its system id.
        link: the link it is reached through.
        telemetry: its entry in the telemetry cache.
        clock: mission time.
    """

    def __init__(self, sysid: int, link: Link, telemetry: VehicleTelemetry, clock: Clock,
                 command_timeout_s: float = 0.5) -> None:
        self.sysid = sysid
        self.command_timeout_s = command_timeout_s
        """Wait per command try [s, wall]: covers a radio link's round trip; a dry run on
        127.0.0.1 uses less, so a lost packet does not cost many accelerated seconds."""
        self.link = link
        self.tel = telemetry
        self.clock = clock
        self._pending: dict[int, _Pending] = {}

    # -- incoming ----------------------------------------------------------------------------
    def on_message(self, msg: Any) -> None:
        """Called by the owner for every message from this vehicle (after the cache saw it)."""
        if msg.get_type() == "COMMAND_ACK":
            p = self._pending.get(int(msg.command))
            if p is None or p.future.done():
                return
            if int(msg.result) == _m.MAV_RESULT_IN_PROGRESS:
                p.in_progress = True  # keep waiting, longer
                return
            p.future.set_result(int(msg.result))

    # -- sending -----------------------------------------------------------------------------
    def send(self, spec: MessageSpec) -> None:
        """Send one message to this vehicle."""
        self.link.send(spec, sysid=self.sysid)

    async def command(self, command: int, *params: float, timeout_s: float | None = None, retries: int = 5,
                      in_progress_timeout_s: float = 3.0, check: bool = True) -> int:
        """COMMAND_LONG with acknowledgement and resends.

        Args:
            command: MAV_CMD id.
            params: up to 7 parameters (missing ones are 0).
            timeout_s: wait per try [s, wall clock: it covers the link's latency, which a dry
                run's speed-up does not shorten]; default ``command_timeout_s``.
            retries: tries in all.
            in_progress_timeout_s: wait after an IN_PROGRESS answer [s, wall clock].
            check: raise :class:`CommandError` unless the result is ACCEPTED.

        Returns:
            The MAV_RESULT.
        """
        p = list(params) + [0.0] * (7 - len(params))
        if not all(math.isfinite(v) or math.isnan(v) for v in p):
            raise CommandError(f"command {command}: non-finite parameter")
        loop = asyncio.get_running_loop()
        result: int | None = None
        for attempt in range(retries):
            fut: asyncio.Future[int] = loop.create_future()
            pending = self._pending[command] = _Pending(command, fut)
            self.send(("command_long", {"target_system": self.sysid, "target_component": AUTOPILOT, "command": command,
                                        "confirmation": attempt, "param1": p[0], "param2": p[1], "param3": p[2],
                                        "param4": p[3], "param5": p[4], "param6": p[5], "param7": p[6]}))
            wait = self.command_timeout_s if timeout_s is None else timeout_s
            while True:
                try:
                    result = await asyncio.wait_for(asyncio.shield(fut), wait)
                    break
                except TimeoutError:
                    if pending.in_progress:
                        pending.in_progress = False
                        wait = in_progress_timeout_s
                        continue
                    result = None
                    break
            if result is not None:
                break
        self._pending.pop(command, None)
        if result is None:
            if check:
                raise CommandError(f"vehicle {self.sysid}: command {command} not acknowledged after {retries} tries")
            return -1
        if check and result != _m.MAV_RESULT_ACCEPTED:
            raise CommandError(f"vehicle {self.sysid}: command {command} {RESULT_NAMES.get(result, result)}")
        return result

    async def request_streams(self, rates_hz: dict[int, float], wait: bool = True) -> None:
        """SET_MESSAGE_INTERVAL for each message id [Hz] (ArduPilot streams nothing unasked).

        ``wait=False`` sends them all at once without waiting for the acknowledgements (every
        answer is COMMAND_ACK for command 511, so they cannot be told apart anyway); the caller
        checks that the streams arrive and asks again if not.
        """
        for mid, hz in rates_hz.items():
            if wait:
                await self.command(_m.MAV_CMD_SET_MESSAGE_INTERVAL, mid, 1e6 / hz, check=False)
            else:
                self.send(("command_long", {"target_system": self.sysid, "target_component": AUTOPILOT,
                                            "command": _m.MAV_CMD_SET_MESSAGE_INTERVAL, "confirmation": 0, "param1": float(mid),
                                            "param2": 1e6 / hz, "param3": 0.0, "param4": 0.0, "param5": 0.0,
                                            "param6": 0.0, "param7": 0.0}))

    def request_message(self, message_id: int) -> None:
        """REQUEST_MESSAGE once, without waiting (the message itself shows up in the telemetry)."""
        self.send(("command_long", {"target_system": self.sysid, "target_component": AUTOPILOT, "command": _m.MAV_CMD_REQUEST_MESSAGE,
                                    "confirmation": 0, "param1": float(message_id), "param2": 0.0, "param3": 0.0,
                                    "param4": 0.0, "param5": 0.0, "param6": 0.0, "param7": 0.0}))

    def request_params(self, names: Iterable[str]) -> None:
        """PARAM_REQUEST_READ for each parameter not read yet, without waiting (the values show
        up in the telemetry's ``params``)."""
        for name in names:
            if name not in self.tel.params:
                self.send(("param_request_read", {"target_system": self.sysid, "target_component": AUTOPILOT,
                                                  "param_id": name.encode(), "param_index": -1}))

    # -- dialects ----------------------------------------------------------------------------
    @property
    def is_px4(self) -> bool:
        return bool(self.tel.autopilot == _m.MAV_AUTOPILOT_PX4)

    @property
    def is_ardupilot(self) -> bool:
        return bool(self.tel.autopilot == _m.MAV_AUTOPILOT_ARDUPILOTMEGA)

    async def set_mode(self, mode: str) -> None:
        """Switch mode (OFFBOARD/GUIDED, HOLD, LAND, RTL) and confirm it from the heartbeat."""
        if self.is_px4:
            main, sub = PX4_MODES[mode]
            flags = _m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (_m.MAV_MODE_FLAG_SAFETY_ARMED if self.tel.armed else 0)
            await self.command(_m.MAV_CMD_DO_SET_MODE, flags, main, sub)
            want = mode
        else:
            number = COPTER_MODES[mode]
            await self.command(_m.MAV_CMD_DO_SET_MODE, _m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, number)
            want = COPTER_MODE_NAMES[number]
        # a mode command can be acknowledged while the vehicle stays in its old mode: confirm it
        for _ in range(40):
            if self.tel.mode == want:
                return
            await self.clock.sleep(0.1)
        raise CommandError(f"vehicle {self.sysid}: mode {want} acknowledged but not entered (still {self.tel.mode})")

    backend = "mavlink"

    async def close(self) -> None:
        """Nothing to release (the link belongs to the flight)."""

    async def rtl(self) -> None:
        """Return to launch and land there."""
        await self.command(_m.MAV_CMD_NAV_RETURN_TO_LAUNCH)

    async def arm(self) -> None:
        await self.command(_m.MAV_CMD_COMPONENT_ARM_DISARM, 1)

    async def disarm(self, force: bool = False) -> None:
        await self.command(_m.MAV_CMD_COMPONENT_ARM_DISARM, 0, FORCE_MAGIC if force else 0)

    async def land(self) -> None:
        """Land in place (PX4: NAV_LAND; ArduPilot: LAND mode)."""
        if self.is_px4:
            await self.command(_m.MAV_CMD_NAV_LAND)
        else:
            await self.set_mode("LAND")

    async def takeoff(self, alt_m: float) -> None:
        """Take off to ``alt_m`` above home (PX4 reads MIS_TAKEOFF_ALT: it is set first)."""
        if self.is_px4:
            for _ in range(3):  # idempotent: sent three times so a lossy link still delivers it
                self.send(("param_set", {"target_system": self.sysid, "target_component": AUTOPILOT, "param_id": b"MIS_TAKEOFF_ALT",
                                         "param_value": float(alt_m), "param_type": _m.MAV_PARAM_TYPE_REAL32}))
                await self.clock.sleep(0.1)
            await self.command(_m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)
        else:
            await self.command(_m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt_m)

    def send_position_ned(self, north_m: float, east_m: float, down_m: float,
                          velocity_ned: tuple[float, float, float] | None = None) -> None:
        """One position set-point in the vehicle's local NED frame, with a velocity feed-forward
        [m/s] if given (refuses non-finite values)."""
        self.send(position_target_local_ned(self.sysid, north_m, east_m, down_m, velocity_ned=velocity_ned))
