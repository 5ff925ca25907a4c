"""The MAVSDK backend: vehicles flown through MAVSDK-Python 4 (native, ``mavsdk.asyncio``).

:class:`MavsdkHub` holds one ``Mavsdk`` instance for the whole flight (it can hold many
systems); :class:`MavsdkVehicle` implements the same vehicle interface as
:class:`~mbc_gcs.vehicle.MavlinkVehicle` (arm, take-off, modes, land, RTL, position set-points)
with the Action and Offboard plugins, and fills the flight's
:class:`~mbc_gcs.telemetry.VehicleTelemetry` from the Telemetry plugin's streams.

So that the flight log stays complete, MAVSDK does not talk to the vehicle directly: each
vehicle URL gets a :class:`Relay`, a pair of UDP endpoints in this process that pass every
datagram through unchanged and write each packet to flight.tlog (vehicle to MAVSDK as incoming,
MAVSDK to vehicle as outgoing). MAVSDK connects to the relay with ``udpout://127.0.0.1:PORT``.

PX4 only: MAVSDK's offboard and mode handling are PX4's (the mission refuses ``backend:
mavsdk`` with ``autopilot: ardupilot``). Signing is not offered by this backend.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections.abc import Iterable
from typing import Any

from sim.udp import UdpSocket

from .frames import Geodetic
from .link import GCS_COMPID, Link, LinkError, MavCodec, create_link, split_frames
from .protocol import mavlink
from .telemetry import VehicleTelemetry
from .tlog import TlogWriter
from .vehicle import Clock, CommandError

__all__ = ("MavsdkHub", "MavsdkVehicle", "Relay")

log = logging.getLogger("mbc_gcs").getChild("mavsdk")

PARAM_TIMEOUT_S = 5.0
"""How long one parameter read through MAVSDK may take [s]."""

_MODES = {"READY": "READY", "TAKEOFF": "TAKEOFF", "HOLD": "HOLD", "MISSION": "MISSION", "RETURN_TO_LAUNCH": "RTL",
          "LAND": "LAND", "OFFBOARD": "OFFBOARD", "FOLLOW_ME": "FOLLOW_ME", "MANUAL": "MANUAL", "ALTCTL": "ALTCTL",
          "POSCTL": "POSCTL", "ACRO": "ACRO", "STABILIZED": "STABILIZED", "RATTITUDE": "RATTITUDE", "UNKNOWN": "UNKNOWN"}


def _route_mavsdk_logs() -> None:
    """MAVSDK's own log lines go to Python logging (debug), not to stdout."""
    try:
        from mavsdk.logging import LogLevel, log_subscribe
    except ImportError:  # pragma: no cover - older bindings
        return

    def handler(level: Any, message: str, file: str | None, line: int) -> bool:
        log.log(logging.WARNING if level >= LogLevel.WARN else logging.DEBUG, "%s", message)
        return True

    log_subscribe(handler)


class Relay:
    """A pass-through between MAVSDK and one vehicle URL that logs every packet to the tlog.

    Args:
        url: the vehicle's URL (any the pymavlink backend takes).
        tlog: where packets go.
    """

    def __init__(self, url: str, tlog: TlogWriter | None) -> None:
        self.url = url
        self.tlog = tlog
        self.port: int | None = None
        self._vehicle: Link | None = None
        self._udp: UdpSocket | None = None
        self._mavsdk_addr: tuple[str, int] | None = None
        self.dropped = 0

    async def open(self) -> None:
        self._vehicle = create_link(self.url, MavCodec(255, GCS_COMPID), lambda msg, now: None, self.tlog)
        self._vehicle.on_raw = self._from_vehicle
        self._vehicle.decode = False  # logged frame by frame; MAVSDK decodes
        await self._vehicle.open()
        udp = UdpSocket(self._from_mavsdk)
        self.port = udp.open("127.0.0.1", 0)
        self._udp = udp

    def _from_mavsdk(self, data: bytes, addr: tuple[str, int]) -> None:
        if self._mavsdk_addr is None:
            self._mavsdk_addr = addr  # MAVSDK's socket, the first to write here; sticky
        elif addr != self._mavsdk_addr:
            self.dropped += 1  # another local program writing to the relay: never passed on
            return
        if self.tlog is not None:
            for raw in split_frames(data):
                self.tlog.write(raw, outgoing=True)
        if self._vehicle is not None:
            with contextlib.suppress(LinkError, OSError):
                self._vehicle._write(data, None)

    def _from_vehicle(self, data: bytes) -> None:
        if self._udp is not None and self._mavsdk_addr is not None:
            with contextlib.suppress(OSError):
                self._udp.sendto(data, self._mavsdk_addr)

    def send(self, spec: Any) -> None:
        """Send one message of our own to the vehicle (logged as outgoing)."""
        if self._vehicle is not None:
            self._vehicle.send(spec)

    @property
    def mavsdk_url(self) -> str:
        return f"udpout://127.0.0.1:{self.port}"

    async def close(self) -> None:
        if self._udp is not None:
            self._udp.close()
            self._udp = None
        if self._vehicle is not None:
            await self._vehicle.close()
            self._vehicle = None


class MavsdkHub:
    """One ``mavsdk.asyncio.Mavsdk`` for the flight, a relay per distinct vehicle URL."""

    def __init__(self, tlog: TlogWriter | None = None) -> None:
        self.tlog = tlog
        self.mavsdk: Any = None
        self.relays: dict[str, Relay] = {}
        self._systems: dict[int, Any] = {}
        self._lookup = asyncio.Lock()
        self._looked = -1e9

    async def open(self) -> None:
        try:
            import mavsdk.asyncio as msdk
        except ImportError as e:  # pragma: no cover - mavsdk is a dependency
            raise LinkError(f"the MAVSDK backend needs the mavsdk package: {e}") from None
        _route_mavsdk_logs()
        cfg = msdk.Configuration.create_with_component_type(msdk.ComponentType.GROUND_STATION)
        self.mavsdk = msdk.Mavsdk(cfg)

    async def add(self, url: str) -> None:
        if url in self.relays:
            return
        relay = Relay(url, self.tlog)
        await relay.open()
        self.relays[url] = relay
        await self.mavsdk.add_any_connection(relay.mavsdk_url)

    async def system(self, sysid: int, timeout_s: float = 30.0) -> Any:
        """The MAVSDK system with this id, once discovered (None after ``timeout_s`` wall s).

        One shared look-up for every vehicle waiting (at most five a second), not one each.
        """
        loop = asyncio.get_running_loop()
        end = loop.time() + timeout_s
        while loop.time() < end:
            if sysid in self._systems:
                return self._systems[sysid]
            async with self._lookup:
                if sysid not in self._systems and loop.time() - self._looked >= 0.2:
                    self._looked = loop.time()
                    for s in await self.mavsdk.get_systems():
                        self._systems.setdefault(await s.get_system_id(), s)
            if sysid not in self._systems:
                await asyncio.sleep(0.05)
        return self._systems.get(sysid)

    async def close(self) -> None:
        for r in self.relays.values():
            await r.close()
        self.relays.clear()
        if self.mavsdk is not None:
            with contextlib.suppress(Exception):
                self.mavsdk.destroy()
            self.mavsdk = None


class MavsdkVehicle:
    """A PX4 vehicle flown through MAVSDK (the vehicle interface of the flight).

    Args:
        sysid: its system id.
        hub: the flight's MAVSDK instance.
        telemetry: its entry in the flight's telemetry cache (filled here).
        clock: mission time.
    """

    backend = "mavsdk"
    is_ardupilot = False
    is_px4 = True

    def __init__(self, sysid: int, hub: MavsdkHub, telemetry: VehicleTelemetry, clock: Clock, url: str | None = None) -> None:
        self.sysid = sysid
        self.hub = hub
        self.relay = hub.relays.get(url) if url else None
        self.tel = telemetry
        self.clock = clock
        self.system: Any = None
        self.action: Any = None
        self.offboard: Any = None
        self.telemetry: Any = None
        self._tasks: list[asyncio.Task[None]] = []
        self._latest: tuple[float, ...] | None = None
        self._sending: asyncio.Task[None] | None = None
        self._yaw_deg: float | None = None
        self._params_task: asyncio.Task[None] | None = None
        self.ready = asyncio.Event()
        self._tasks.append(asyncio.create_task(self._connect(), name=f"mavsdk-{sysid}"))

    # -- telemetry ---------------------------------------------------------------------------
    async def _connect(self) -> None:
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.offboard import OffboardAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        system = None
        while system is None:
            system = await self.hub.system(self.sysid, timeout_s=5.0)
        self.system = system
        self.action, self.offboard, self.telemetry = ActionAsync(system), OffboardAsync(system), TelemetryAsync(system)
        tel = self.telemetry
        self.tel.autopilot = mavlink.MAV_AUTOPILOT_PX4
        # only what the flight reads: every callback crosses from MAVSDK's thread into the loop
        for name, gen, fn in (
            ("pos", tel.subscribe_position_velocity_ned, self._on_pos),
            ("armed", tel.subscribe_armed, self._on_armed),
            ("mode", tel.subscribe_flight_mode, self._on_mode),
            ("landed", tel.subscribe_landed_state, self._on_landed),
            ("battery", tel.subscribe_battery, self._on_battery),
            ("home", tel.subscribe_home, self._on_home),
        ):
            self._tasks.append(asyncio.create_task(self._pump(gen, fn), name=f"mavsdk-{self.sysid}-{name}"))
        self.ready.set()
        # (no Telemetry.set_rate_*: those block a worker thread until the vehicle answers, and one
        # that never answers would hang the process's exit; rates go through the relay instead)

    @staticmethod
    async def _first(gen: Any) -> Any:
        """The first item of a subscription (then unsubscribed)."""
        agen = gen()
        try:
            return await agen.__anext__()
        finally:
            await agen.aclose()

    async def _pump(self, gen: Any, fn: Any) -> None:
        async for item in gen():
            now = self.clock.now()
            self.tel.last_heard_t = now
            if self.tel.heartbeat_t is None:
                self.tel.heartbeat_t = now
            fn(item, now)

    def _on_pos(self, pv: Any, now: float) -> None:
        p, v = pv.position, pv.velocity
        self.tel.pos_ned = (float(p.north_m), float(p.east_m), float(p.down_m))
        self.tel.vel_ned = (float(v.north_m_s), float(v.east_m_s), float(v.down_m_s))
        self.tel.pos_t = now

    def _on_armed(self, armed: Any, now: float) -> None:
        armed = bool(armed)
        if armed != self.tel.armed or not self.tel.arm_changes:
            self.tel.armed = armed
            self.tel.arm_changes.append((now, armed))
        armed_flag = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        self.tel.base_mode = (self.tel.base_mode & ~armed_flag) | (armed_flag if armed else 0) | mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED

    def _on_mode(self, mode: Any, now: float) -> None:
        name = _MODES.get(getattr(mode, "name", str(mode)), str(mode))
        self.tel.heartbeat_t = now
        if name != self.tel.mode:
            self.tel.mode = name
            self.tel.mode_changes.append((now, name))

    def _on_landed(self, state: Any, now: float) -> None:
        self.tel.landed_state = int(state)

    def _on_battery(self, b: Any, now: float) -> None:
        if b.remaining_percent is not None and math.isfinite(b.remaining_percent):
            pct = float(b.remaining_percent)
            self.tel.battery_pct = pct * 100.0 if pct <= 1.0 else pct
        self.tel.voltage_v = float(b.voltage_v)
        self.tel.battery_t = now

    def _on_home(self, h: Any, now: float) -> None:
        self.tel.home = Geodetic(float(h.latitude_deg), float(h.longitude_deg), float(h.absolute_altitude_m))
        if self.tel.origin is None:  # PX4's local origin is where it booted: home, as in telemetry.py
            self.tel.origin = self.tel.home

    def _on_attitude(self, e: Any, now: float) -> None:
        self.tel.roll_deg, self.tel.pitch_deg, self.tel.yaw_deg = float(e.roll_deg), float(e.pitch_deg), float(e.yaw_deg)
        self.tel.attitude_t = now

    # -- commands ----------------------------------------------------------------------------
    async def _call(self, what: str, coro_fn: Any, *args: Any, tries: int = 5) -> None:
        from mavsdk.exceptions import MavsdkError

        if not self.ready.is_set():
            raise CommandError(f"vehicle {self.sysid}: not connected through MAVSDK yet")
        last: Exception | None = None
        for _ in range(tries):
            try:
                await coro_fn(*args)
                return
            except MavsdkError as e:  # e.g. TEMPORARILY_REJECTED while the estimator settles
                last = e
                await self.clock.sleep(0.5)
        raise CommandError(f"vehicle {self.sysid}: {what} failed: {getattr(last, 'result', last)}")

    def request_params(self, names: Iterable[str]) -> None:
        """Read the parameters not read yet into the telemetry's ``params`` (MAVSDK's param
        plugin, in a task of this vehicle; a parameter it cannot read is left out)."""
        want = [n for n in names if n not in self.tel.params]
        if self.system is None or not want or (self._params_task is not None and not self._params_task.done()):
            return
        self._params_task = asyncio.create_task(self._read_params(want), name=f"mavsdk-{self.sysid}-params")
        self._tasks.append(self._params_task)

    async def _read_params(self, names: list[str]) -> None:
        from mavsdk.asyncio.plugins.param import ParamAsync

        param = ParamAsync(self.system)

        async def one(name: str) -> None:
            try:
                value = await asyncio.wait_for(param.get_param_float(name), PARAM_TIMEOUT_S)
            except Exception:  # noqa: BLE001 (MAVSDK's ParamError, a timeout: not read)
                return
            if isinstance(value, (int, float)) and math.isfinite(value):
                self.tel.params[name] = float(value)

        await asyncio.gather(*(one(name) for name in names))

    async def request_streams(self, rates_hz: dict[int, float], wait: bool = True) -> None:
        """SET_MESSAGE_INTERVAL for each message id, sent through the relay (MAVSDK has no
        general rate call; PX4 streams several messages at 50 Hz by default)."""
        if self.relay is None:
            return
        for mid, hz in rates_hz.items():
            with contextlib.suppress(LinkError, OSError):
                self.relay.send(("command_long", {"target_system": self.sysid, "target_component": mavlink.MAV_COMP_ID_AUTOPILOT1,
                                                  "command": mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                                                  "confirmation": 0, "param1": float(mid), "param2": 1e6 / hz,
                                                  "param3": 0.0, "param4": 0.0, "param5": 0.0, "param6": 0.0,
                                                  "param7": 0.0}))

    async def set_mode(self, mode: str) -> None:
        if mode == "OFFBOARD":
            await self._call("offboard start", self.offboard.start)
        elif mode in ("HOLD", "BRAKE", "LOITER"):
            await self._call("hold", self.action.hold)
            mode = "HOLD"
        elif mode == "LAND":
            await self._call("land", self.action.land)
        elif mode == "RTL":
            await self._call("return to launch", self.action.return_to_launch)
        else:
            raise CommandError(f"vehicle {self.sysid}: mode {mode} is not available through MAVSDK (PX4 only)")
        for _ in range(40):  # confirmed from telemetry, as the pymavlink backend does from the heartbeat
            if self.tel.mode == mode:
                return
            await self.clock.sleep(0.1)
        raise CommandError(f"vehicle {self.sysid}: mode {mode} accepted but not entered (still {self.tel.mode})")

    async def arm(self) -> None:
        await self._call("arm", self.action.arm)

    async def disarm(self, force: bool = False) -> None:
        await self._call("kill" if force else "disarm", self.action.kill if force else self.action.disarm)

    async def takeoff(self, alt_m: float) -> None:
        await self._call("set take-off altitude", self.action.set_takeoff_altitude, float(alt_m))
        await self._call("take-off", self.action.takeoff)

    async def land(self) -> None:
        await self._call("land", self.action.land)

    async def rtl(self) -> None:
        await self._call("return to launch", self.action.return_to_launch)

    def send_position_ned(self, north_m: float, east_m: float, down_m: float,
                          velocity_ned: tuple[float, float, float] | None = None) -> None:
        """The latest position set-point, with a velocity feed-forward [m/s] if given; handed to
        MAVSDK's Offboard plugin (which also re-sends it by itself). Non-finite values are refused."""
        vel = velocity_ned if velocity_ned is not None else (0.0, 0.0, 0.0)
        if not all(math.isfinite(v) for v in (north_m, east_m, down_m, *vel)):
            raise ValueError("non-finite position set-point")
        if self.offboard is None:
            return
        self._latest = (north_m, east_m, down_m, *vel) if velocity_ned is not None else (north_m, east_m, down_m)
        if self._sending is None or self._sending.done():
            self._sending = asyncio.create_task(self._send_latest())

    async def _send_latest(self) -> None:
        from mavsdk.asyncio.plugins.offboard import PositionNedYaw, VelocityNedYaw
        from mavsdk.exceptions import MavsdkError

        sent = None
        while self._latest is not None and self._latest != sent:
            sent = self._latest
            if self._yaw_deg is None:  # keep the heading it has
                self._yaw_deg = 0.0
                with contextlib.suppress(Exception):
                    e = await asyncio.wait_for(self._first(self.telemetry.subscribe_attitude_euler), 2.0)
                    self._on_attitude(e, self.clock.now())
                    self._yaw_deg = float(e.yaw_deg)
            with contextlib.suppress(MavsdkError):
                pos = PositionNedYaw(sent[0], sent[1], sent[2], self._yaw_deg)
                if len(sent) == 6:
                    await self.offboard.set_position_velocity_ned(pos, VelocityNedYaw(sent[3], sent[4], sent[5], self._yaw_deg))
                else:
                    await self.offboard.set_position_ned(pos)

    async def close(self) -> None:
        tasks = self._tasks + ([self._sending] if self._sending else [])
        for t in tasks:
            t.cancel()
        for t in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
