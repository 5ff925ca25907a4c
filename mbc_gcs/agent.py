"""The broadcast-mode agent (``mbc-gcs agent``): beside one vehicle's autopilot, between it and the radio.

Meant for a companion computer; in a broadcast-mode dry run one runs in the flight's process per
simulated vehicle. It

- relays: every byte from the autopilot goes to the radio (the ground station sees all the
  telemetry, as without an agent); from the radio, every frame for this vehicle or for every
  system goes to the autopilot (commands, land-all, the end action, a watcher's frames), except
  the broadcasts it consumes and frames of the mission's other vehicles heard on a shared radio;
- computes: each complete, current broadcast (:class:`~mbc_gcs.broadcast.Assembler`) and its
  own position (its autopilot's LOCAL_POSITION_NED, checked, in mission ENU) give its step
  (:class:`~mbc_gcs.agentcore.AgentCore`); it reports the iteration and what it commanded
  (one TUNNEL frame, docs/broadcast.md);
- commands: streams its target to the autopilot at the mission's set-point rate while the
  autopilot is armed in its control mode (PX4 OFFBOARD, ArduPilot GUIDED); any other mode (a
  land command, a pilot, a failsafe) is left alone;
- holds: with no valid broadcast for two iteration periods, or a position older than a second,
  it brakes (its target becomes where it is) and says so in a report each period, until the
  broadcasts come back; with no ground-station heartbeat for 10 s it stops streaming, and the
  autopilot's own offboard / guided-loss failsafe acts, as if the ground station had streamed and
  died.

IO only: the computation is :mod:`mbc_gcs.agentcore`, the bytes :mod:`mbc_gcs.broadcast`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections import Counter
from collections.abc import Callable
from typing import Any

import numpy as np

from .agentcore import AgentCore
from .broadcast import BROADCAST_PAYLOAD_TYPE, REPORT_APPLIED, REPORT_HOLDING, REPORT_PAYLOAD_TYPE, Assembler, Report, report_message
from .frames import Geodetic, mission_to_vehicle_ned, vehicle_ned_to_mission
from .ingest import CHECKS, Bindings, PositionGate
from .link import Link, LinkError, MavCodec, create_link, frame_header
from .mission import Mission
from .protocol import mavlink
from .setpoints import Ramp
from .states import CONTROL_MODES
from .telemetry import TelemetryCache, VehicleTelemetry
from .vehicle import Clock, MavlinkVehicle

__all__ = ("AGENT_COMPID", "Agent")

log = logging.getLogger("mbc_gcs").getChild("agent")

AGENT_COMPID = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER
"""The agent's component id (191): it speaks for its vehicle's system id as its companion computer."""
GCS_SYSID = 255
"""Where reports go (the ground station's system id, :data:`mbc_gcs.flight.options.GCS_SYSID`)."""
HOLD_AFTER_PERIODS = 2.0
"""No valid broadcast for this many iteration periods: brake and hold."""
GCS_LOST_S = 10.0
"""No ground-station heartbeat on the radio for this long [mission s]: the agent stops streaming, so
the autopilot's own failsafe (offboard / guided loss) decides, as it would if the ground station
streamed and died. Longer than a cut the agent holds through (two periods) and a short outage."""
POSITION_MAX_AGE_S = 1.0
"""A position older than this [mission s] is not flown from: the agent holds."""
AGENT_HEARTBEAT = ("heartbeat", {"type": mavlink.MAV_TYPE_ONBOARD_CONTROLLER, "autopilot": mavlink.MAV_AUTOPILOT_INVALID,
                                  "base_mode": 0, "custom_mode": 0, "system_status": mavlink.MAV_STATE_ACTIVE})
_m = mavlink
_READS = frozenset({_m.MAVLINK_MSG_ID_HEARTBEAT, _m.MAVLINK_MSG_ID_LOCAL_POSITION_NED, _m.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
                    _m.MAVLINK_MSG_ID_HOME_POSITION, _m.MAVLINK_MSG_ID_COMMAND_ACK, _m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE})
"""What the agent reads of its autopilot's traffic (position, origin, mode and arming, answers)."""
_STREAMS_HZ = {mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 20.0, mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: 1.0}


class Agent:
    """One vehicle's broadcast-mode agent.

    Args:
        mission: the mission (the ground station's file).
        agent_id: this vehicle's id (its MAVLink system id).
        autopilot_url: the link to the autopilot (serial, UDP, TCP).
        radio_url: the link to the radio (the ground station's side).
        clock: mission time (a dry run shares the simulator's).
        signing_key: MAVLink 2 signing (the ground station's key).
        say: lines for the operator (default: the log).
        seed: the run's seed (default the mission's).
    """

    def __init__(self, mission: Mission, agent_id: int, autopilot_url: str, radio_url: str, clock: Clock | None = None,
                 signing_key: bytes | None = None, say: Callable[[str], Any] | None = None, seed: int | None = None,
                 feedforward: bool = True) -> None:
        self.core = AgentCore(mission, agent_id, seed)
        self.feedforward = feedforward
        """Stream each step as a ramp with a velocity feed-forward, as the ground station does."""
        self.ramp: Ramp | None = None
        """The step being flown [m, mission ENU], while there is one."""
        self.m = mission
        self.id = agent_id
        self.clock = clock or Clock(1.0)
        self._say = say
        self.period_s = mission.timing.iteration_period_s
        self.rate_hz = mission.timing.setpoint_rate_hz
        self.origin = Geodetic(mission.origin.lat_deg, mission.origin.lon_deg, mission.origin.alt_m)
        self.others = frozenset(a.id for a in mission.agent_list()) - {agent_id}
        self.codec = MavCodec(agent_id, AGENT_COMPID, signing_key)
        self.cache = TelemetryCache(gcs_sysid=GCS_SYSID)
        self.gate = PositionGate()
        self.assembler = Assembler()
        self.autopilot: Link = create_link(autopilot_url, self.codec, self._from_autopilot,
                                           bindings=Bindings(accept=frozenset({agent_id}), gcs_sysid=GCS_SYSID))
        self.autopilot.screen = self._screen
        self.autopilot.on_raw = self._up
        self.autopilot.wants = lambda f: frame_header(f)[1] in _READS  # the rest is only relayed
        self.radio: Link = create_link(radio_url, self.codec, self._from_radio)
        self.radio.on_raw_admitted = self._keep_raw
        self.radio.wants = self._for_us
        self.vehicle: MavlinkVehicle | None = None
        self.target_enu: np.ndarray | None = None
        """What it streams [m, mission ENU] (None: nothing yet)."""
        self.holding = False
        self.last_broadcast_t: float | None = None
        """Mission time of the last valid broadcast."""
        self.last_iteration = -1
        self.gcs_heard_t: float | None = None
        """Mission time of the last ground-station heartbeat heard on the radio."""
        self.counts: Counter[str] = Counter()
        """applied, holding_reports, holds, refused_targets, no_position, relayed_up, relayed_down, ..."""
        self._raw: bytes | None = None
        self._lost_said = False
        self._tasks: list[asyncio.Task[None]] = []

    def say(self, line: str) -> None:
        if self._say is not None:
            self._say(f"agent {self.id}: {line}")
        else:
            log.info("agent %d: %s", self.id, line)

    # -- lifetime ------------------------------------------------------------------------------
    async def start(self) -> None:
        """Open both links and start the set-point stream and the hold watch.

        Raises:
            LinkError: a link cannot be opened.
        """
        await self.autopilot.open()
        try:
            await self.radio.open()
        except LinkError:
            await self.autopilot.close()
            raise
        self.say(f"autopilot {self.autopilot.url}: {self.autopilot.describe()}; radio {self.radio.url}: {self.radio.describe()}")
        self._tasks = [asyncio.create_task(self._stream(), name=f"agent{self.id}-setpoints"),
                       asyncio.create_task(self._watch(), name=f"agent{self.id}-watch"),
                       asyncio.create_task(self._heartbeat(), name=f"agent{self.id}-heartbeat")]

    async def stop(self) -> None:
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await t
        self._tasks = []
        await self.autopilot.close()
        await self.radio.close()

    async def run(self) -> None:
        """Start and run until cancelled (Ctrl-C)."""
        await self.start()
        try:
            await asyncio.Event().wait()
        finally:
            await self.stop()

    def stats(self) -> dict[str, Any]:
        return {"id": self.id, **dict(sorted(self.counts.items())), "refused_broadcasts": dict(self.assembler.refused),
                "last_iteration": self.last_iteration, "holding": self.holding}

    # -- the autopilot side ----------------------------------------------------------------------
    def _screen(self, msg: Any, now: float) -> str | None:
        if msg.get_type() == "LOCAL_POSITION_NED":
            return self.gate.check(msg.get_srcSystem(), (msg.x, msg.y, msg.z), self.clock.to_mission(now))
        fn = CHECKS.get(msg.get_type())
        return None if fn is None else fn(msg)

    def _up(self, data: bytes) -> None:
        """Everything from the autopilot, to the radio."""
        with contextlib.suppress(LinkError, OSError):
            self.radio.send_raw(data)
            self.counts["relayed_up"] += 1

    def _from_autopilot(self, msg: Any, now: float) -> None:
        v = self.cache.feed(msg, self.clock.to_mission(now))
        if v is None:
            return
        if self.vehicle is None:
            self.vehicle = MavlinkVehicle(self.id, self.autopilot, v, self.clock)
        self.vehicle.on_message(msg)

    @property
    def tel(self) -> VehicleTelemetry | None:
        return self.cache.vehicles.get(self.id)

    def position_enu(self) -> np.ndarray | None:
        """Its own position [m, mission ENU] when fresh, else None."""
        v = self.tel
        if v is None or v.pos_ned is None or v.origin is None or v.pos_t is None:
            return None
        if self.clock.now() - v.pos_t > POSITION_MAX_AGE_S:
            return None
        return vehicle_ned_to_mission(self.origin, v.origin, np.array(v.pos_ned))

    def controlling(self) -> bool:
        """The autopilot is armed in its control mode: set-points steer it."""
        v = self.tel
        return v is not None and bool(v.armed) and v.mode in CONTROL_MODES

    def ground_alive(self) -> bool:
        """A ground-station heartbeat came within :data:`GCS_LOST_S`."""
        return self.gcs_heard_t is not None and self.clock.now() - self.gcs_heard_t <= GCS_LOST_S

    async def _stream(self) -> None:
        asked = -1e9
        async for now in self.clock.every(1.0 / self.rate_hz):
            v = self.tel
            if self.vehicle is not None and v is not None and (v.pos_ned is None or v.origin is None) and now - asked > 2.0:
                asked = now  # its own position does not wait for the ground station to ask for it
                with contextlib.suppress(LinkError, OSError):
                    await self.vehicle.request_streams(_STREAMS_HZ, wait=False)
            alive = self.ground_alive()
            if self.target_enu is not None and not alive and not self._lost_said:
                self._lost_said = True
                self.counts["ground_lost"] += 1
                self.say(f"no ground-station heartbeat for {GCS_LOST_S:g} s: set-points stop, the autopilot's failsafe decides")
            if self.target_enu is not None and self.vehicle is not None and v is not None and v.origin is not None \
                    and alive and self.controlling():
                where, ff = self.target_enu, None
                if self.ramp is not None:  # the step as a ramp, with its velocity as feed-forward
                    at, ff_enu = self.ramp.at(now)
                    where = np.array(at)
                    ff = None if ff_enu is None else (ff_enu[1], ff_enu[0], -ff_enu[2])  # ENU -> NED
                n = mission_to_vehicle_ned(self.origin, v.origin, where)
                with contextlib.suppress(LinkError, OSError, ValueError):
                    self.vehicle.send_position_ned(float(n[0]), float(n[1]), float(n[2]), velocity_ned=ff)
                    self.counts["setpoints"] += 1

    async def _heartbeat(self) -> None:
        """Its own 1 Hz HEARTBEAT (an onboard controller) on both links: a MAVLink component says it
        is there, and a UDP peer that answers only those who spoke first (a simulator, a router)
        starts talking."""
        while True:
            for link in (self.autopilot, self.radio):
                with contextlib.suppress(LinkError, OSError):
                    link.send(AGENT_HEARTBEAT)
            await self.clock.sleep(1.0)

    async def _watch(self) -> None:
        """Brake and hold when the broadcasts stop; a holding report each period meanwhile."""
        last_report = -1e9
        while True:
            now = self.clock.now()
            if self.last_broadcast_t is not None and now - self.last_broadcast_t > HOLD_AFTER_PERIODS * self.period_s:
                if not self.holding:
                    self._hold(f"no valid broadcast for {now - self.last_broadcast_t:.1f} s: braking, holding")
                if now - last_report >= self.period_s:
                    last_report = now
                    self._report_holding()
            await self.clock.sleep(0.25 * self.period_s)

    def _hold(self, why: str) -> None:
        self.holding = True
        self.counts["holds"] += 1
        p = self.position_enu()
        self.ramp = None
        if p is not None:
            self.target_enu = p
        self.say(why)

    def _report_holding(self) -> None:
        p = self.position_enu()
        t = self.target_enu
        if p is None or t is None:
            return
        velocity, goal = self.core.state()
        self._send_report(Report(max(self.last_iteration, 0), self.id, REPORT_HOLDING, _t3(p), _t3(t), (0.0, 0.0, 0.0),
                                 velocity, goal))
        self.counts["holding_reports"] += 1

    # -- the radio side ------------------------------------------------------------------------
    def _for_us(self, frame: bytes) -> bool:
        """A frame from the radio worth decoding: a TUNNEL (a broadcast, perhaps), or one from the
        ground side for this vehicle or for every system; other vehicles' traffic on a shared
        radio (their set-points, their telemetry) is skipped unread."""
        src, mid, target = frame_header(frame)
        if mid == mavlink.MAVLINK_MSG_ID_TUNNEL:
            return True
        return src not in self.others and target in (None, 0, self.id)

    def _keep_raw(self, raw: bytes) -> None:
        self._raw = raw  # the frame on_message gets next (the link calls the two in turn)

    def _from_radio(self, msg: Any, now: float) -> None:
        raw, self._raw = self._raw, None
        kind = msg.get_type()
        if kind == "HEARTBEAT" and int(msg.type) == mavlink.MAV_TYPE_GCS and msg.get_srcSystem() == GCS_SYSID:
            self.gcs_heard_t = self.clock.now()
            self._lost_said = False
        if kind == "TUNNEL" and int(msg.payload_type) in (BROADCAST_PAYLOAD_TYPE, REPORT_PAYLOAD_TYPE):
            if int(msg.payload_type) == BROADCAST_PAYLOAD_TYPE:
                n = max(0, min(int(msg.payload_length), len(msg.payload)))
                b = self.assembler.feed(BROADCAST_PAYLOAD_TYPE, bytes(msg.payload[:n]))
                if b is not None:
                    self._apply(b)
            return  # broadcasts are consumed, other agents' reports are not for the autopilot
        if kind == "TUNNEL":
            return
        if msg.get_srcSystem() in self.others:
            return  # another vehicle heard on a shared radio
        target = getattr(msg, "target_system", 0)
        if target not in (0, self.id) or raw is None:
            return
        with contextlib.suppress(LinkError, OSError):
            self.autopilot.send_raw(raw)
            self.counts["relayed_down"] += 1

    def _apply(self, b: Any) -> None:
        p = self.position_enu()
        if p is None:
            self.counts["no_position"] += 1
            if not self.holding and self.target_enu is not None:
                self._hold("no fresh position of its own: holding")
            return
        velocity, goal = self.core.state()
        try:
            s = self.core.step(b, p)
        except ValueError as e:  # a broadcast of another mission (K differs): never flown
            self.counts["foreign_broadcasts"] += 1
            if self.counts["foreign_broadcasts"] == 1:
                self.say(f"broadcast refused: {e}")
            return
        self.last_broadcast_t = self.clock.now()
        self.last_iteration = b.iteration
        if self.holding and s.active:
            self.say(f"broadcasts back at iteration {b.iteration}: flying")
        self.holding = not s.active  # not in the active set (the end of the mission): held by the ground station
        if s.refused:
            self.counts["refused_targets"] += 1
        self.target_enu = s.target
        moving = self.feedforward and s.active and not s.refused
        self.ramp = Ramp(_t3(p), _t3(s.target), self.clock.now(), self.period_s) if moving else None
        status = REPORT_APPLIED if s.active else REPORT_HOLDING
        self.counts["applied" if s.active else "inactive"] += 1
        self._send_report(Report(b.iteration, self.id, status, _t3(p), _t3(s.target), _t3(s.step), velocity, goal))

    def _send_report(self, r: Report) -> None:
        with contextlib.suppress(LinkError, OSError):
            self.radio.send(report_message(r, GCS_SYSID))


def _t3(a: np.ndarray) -> tuple[float, float, float]:
    return (float(a[0]), float(a[1]), float(a[2]))
