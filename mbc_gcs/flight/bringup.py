"""Bring-up: the dry run's simulator, the preflight wait, and the take-off.

- :func:`start_simulator`: a dry run's simulated fleet (:mod:`sim`), homes from the mission, in a
  process of its own (or in this one); the mission clock then follows the simulator's.
- :class:`Preflight`: waits (wall time, ``preflight_timeout_s``) until every vehicle has a
  heartbeat, a GPS fix, an origin, a position, a battery and a place inside the geofence; asks for
  the telemetry streams and the estimator's origin meanwhile, says per vehicle what it waits for,
  and warns when an ArduPilot's ground-station id is not ours.
- :func:`take_off`: per vehicle and per dialect, mode + arm + take-off (retried as a unit while
  estimators settle), the climb, a second of set-points, then OFFBOARD / GUIDED.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import time
from typing import Any

import numpy as np

from ..frames import enu_to_geodetic
from ..ingest import Bindings
from ..limits import AXES, fleet_limits, from_params, param_names, speed_limits
from ..protocol import mavlink
from ..vehicle import Clock, CommandError
from .context import Fleet, FlightContext, FlightSpeed
from .ingress import Links
from .options import GCS_SYSID, GCS_SYSID_PARAMS, STREAMS_HZ, FlightError, FlightOptions

__all__ = ("Preflight", "start_simulator", "take_off")


async def start_simulator(fleet: Fleet, clock: Clock, opts: FlightOptions) -> tuple[Any, dict[int, str]]:
    """A dry run's simulated fleet: the server and each agent's URL to it."""
    from sim.autopilots import VehicleConfig
    from sim.fleet import FleetConfig
    from sim.quad import Wind
    from sim.server import Faults, FleetServer

    cfgs = []
    for a in fleet.agents:
        lat, lon, alt = enu_to_geodetic(fleet.origin, np.array(a.start, dtype=float))
        cfgs.append(VehicleConfig(sysid=a.id, autopilot=a.autopilot, home_lat_deg=float(lat), home_lon_deg=float(lon),
                                  home_alt_m=float(alt), ekf_delay_s=2.0 if a.autopilot == "ardupilot" else 1.0,
                                  params={"GF_MAX_HOR_DIST": 5000.0, "FENCE_RADIUS": 5000.0,
                                          # a sped-up clock turns wall-time jitter into long
                                          # mission-time gaps: allow 100 ms of wall time, 250 ms
                                          # through MAVSDK (its threads and the relay add gaps
                                          # of up to 136 ms, measured; 100 ms tripped it in CI)
                                          "COM_OF_LOSS_T": max(1.0, (0.25 if a.backend == "mavsdk" else 0.1)
                                                               * clock.speedup), **opts.sim_params},
                                  position_noise_m=opts.sim_noise_m))
    faults = dict(opts.sim_faults)
    if opts.sim_packet_loss:
        for i in range(len(cfgs)):
            faults[i] = dataclasses.replace(faults.get(i) or Faults(), packet_loss=opts.sim_packet_loss)
    wind = Wind(mean_ned=opts.sim_wind_ned, gust_m_s=opts.sim_gusts_m_s)
    server: dict[str, Any] = {"layout": "udp-server", "speedup": clock.speedup, "signing_key": opts.signing_key, "faults": faults}
    sim: Any
    if opts.sim_process:
        from sim.process import FleetProcess

        level = logging.getLogger("sim").getEffectiveLevel()
        sim = FleetProcess(FleetConfig(cfgs, wind=wind), log_level=level, follower_lag_s=opts.sim_lag_s, **server)
    else:
        sim = FleetServer(FleetConfig(cfgs, wind=wind), **server)
    await sim.start()
    clock.follow(sim.clock)  # mission time = simulated time
    return sim, {a.id: f"udpout://127.0.0.1:{port}" for a, port in zip(fleet.agents, sim.ports)}


class Preflight:
    """The wait for ready vehicles before take-off."""

    def __init__(self, ctx: FlightContext, links: Links) -> None:
        self.m, self.opts, self.fleet, self.clock, self.events = ctx.mission, ctx.opts, ctx.fleet, ctx.clock, ctx.events
        self.outcome, self.say = ctx.outcome, ctx.say
        self.links = links
        self.waiting: dict[int, str] = {}
        """What each vehicle not yet ready waits for (the dashboard shows it)."""
        self.deadline: float | None = None
        """When the wait ends [monotonic s], while it runs."""
        self._warned_gcs: set[int] = set()
        self._autopilot = {a.id: a.autopilot for a in self.fleet.agents}

    def waiting_for(self, aid: int) -> str | None:
        """What vehicle ``aid`` still lacks before it can fly (None: ready)."""
        v = self.fleet.cache.vehicles.get(aid)
        if v is None or v.heartbeat_t is None:
            return "heartbeat"
        if v.gps_fix is not None and v.gps_fix < mavlink.GPS_FIX_TYPE_3D_FIX:
            return f"GPS fix (fix type {v.gps_fix}, {v.satellites or 0} satellites)"
        if v.origin is None:
            return "home / local origin"
        if v.pos_ned is None:
            return "position estimate (LOCAL_POSITION_NED)"
        if v.battery_pct is None:
            return "battery state"
        if v.battery_pct < 30:
            return f"battery ({v.battery_pct:.0f} %, 30 % needed)"
        fence = self.m.geofence_box()
        p = self.fleet.enu(aid)
        # the floor gets a metre of slack: a vehicle on the ground reads z about 0
        lo = [fence.min[0], fence.min[1], fence.min[2] - 1.0]
        if p is None or not all(lo[k] <= p[k] <= fence.max[k] for k in range(3)):
            return f"a position inside the geofence (at {None if p is None else np.round(p, 1).tolist()})"
        return None

    def _speed_read(self, aid: int) -> bool:
        """Every speed limit of vehicle ``aid`` is in its parameters."""
        v = self.fleet.cache.vehicles.get(aid)
        return v is not None and len(from_params(self._autopilot[aid], v.params)[0]) == len(AXES)

    def speed(self, ok: list[int]) -> FlightSpeed:
        """The flight's speed limits: the mission's, lowered axis by axis to the lowest of the
        vehicles in ``ok`` (said to the operator and logged as an event).

        Raises:
            FlightError: broadcast mode with a vehicle slower than the mission: the agents step
                by the mission's limits, so the mission must give the lower ones.
        """
        read = [(aid, self._autopilot[aid], dict(self.fleet.cache.vehicles[aid].params)) for aid in ok
                if aid in self.fleet.cache.vehicles]
        lim, src, notes = fleet_limits(self.m, read)
        mission_lim, mission_src = speed_limits(self.m)
        for line in notes:
            self.say(line)
        mode = self.opts.mode or self.m.controller.mode
        if mode == "broadcast" and lim != mission_lim:
            slower = [axis for axis in AXES if getattr(lim, axis) < getattr(mission_lim, axis)]
            lower = [f"{axis} {getattr(lim, axis):g} m/s ({src[axis]}), below the mission's {getattr(mission_lim, axis):g} "
                     f"({mission_src[axis]})" for axis in slower]
            fix = ", ".join(f"{axis}: {getattr(lim, axis):g}" for axis in slower)
            raise FlightError(["broadcast mode: the vehicles fly slower than the mission's speed limits, and every agent "
                               "steps by the mission's: " + "; ".join(lower),
                               f"set controller.speed_limits {{{fix}}} in the mission"])
        caps = {axis: getattr(lim, axis) * self.m.timing.iteration_period_s for axis in AXES}
        self.say(f"speed limits: horizontal {lim.horizontal_m_s:g} m/s ({src['horizontal_m_s']}), up {lim.up_m_s:g} m/s "
                 f"({src['up_m_s']}), down {lim.down_m_s:g} m/s ({src['down_m_s']}): steps of at most "
                 f"{self.m.controller.step_cap_m:g} m, {caps['horizontal_m_s']:g} m horizontally, {caps['up_m_s']:g} m up, "
                 f"{caps['down_m_s']:g} m down per iteration")
        extra = {"notes": "; ".join(notes)} if notes else {}
        self.events("speed_limits", **lim.as_dict(), source=", ".join(f"{axis} {src[axis]}" for axis in AXES), **extra)
        return FlightSpeed(lim, src, tuple(notes))

    async def run(self) -> list[int]:
        """Wait up to ``preflight_timeout_s`` (wall) for every vehicle to be ready: a line per
        vehicle says what it waits for, again whenever that changes. Returns the ready ones.

        Raises:
            FlightError: fewer than ``min_agents`` (default: all) are ready in time.
        """
        fleet = self.fleet
        t0 = time.monotonic()
        deadline = t0 + self.opts.preflight_timeout_s
        self.deadline = deadline
        asked: dict[int, float] = {}
        origin_asks: dict[int, int] = {}
        shown: dict[int, str | None] = {}
        problems: dict[int, str] = {}
        last_note = t0
        while True:
            now = self.clock.now()
            problems = {}
            for aid in fleet.ids:
                why = self.waiting_for(aid)
                v = fleet.cache.vehicles.get(aid)
                if v is not None and v.heartbeat_t is not None and aid in fleet.vehicles:
                    # ask for the streams at once, then again every 2 s while something is missing
                    missing = (v.pos_ned is None or v.origin is None or v.landed_state is None or v.battery_pct is None
                               or not self._speed_read(aid))
                    if aid not in asked or (missing and now - asked[aid] > 2.0):
                        asked[aid] = now
                        await self._ask(aid, v, origin_asks)
                if why is not None:
                    problems[aid] = why
                if shown.get(aid, "") != why:
                    shown[aid] = why
                    waited = time.monotonic() - t0
                    self.say(f"vehicle {aid}: ready" if why is None else f"vehicle {aid}: waiting for {why} ({waited:.0f} s)")
                    if why is None:
                        p = fleet.enu(aid)
                        self.check_gcs_sysid(aid)
                        self.events("ready", vehicle=aid, waited_s=round(waited, 1),
                                    pos_enu=None if p is None else [round(float(c), 3) for c in p],
                                    origin_source=fleet.cache.vehicles[aid].origin_source)
            self.waiting = dict(problems)
            if self.outcome.stop.is_set():
                raise FlightError([f"stopped by {self.outcome.stopped_by} before take-off"])
            if not problems or time.monotonic() >= deadline:
                break
            if time.monotonic() - last_note >= 10.0:
                last_note = time.monotonic()
                left = deadline - last_note
                self.say(f"waiting for {len(problems)} of {len(fleet.ids)} vehicles ({left:.0f} s left): "
                         + "; ".join(f"{aid}: {why}" for aid, why in sorted(problems.items())))
            await self.clock.sleep(0.2)
        self.waiting = {}
        self.deadline = None
        for aid in fleet.ids:
            self.check_gcs_sysid(aid)
        ok = [aid for aid in fleet.ids if aid not in problems]
        need = self.opts.min_agents or len(fleet.ids)
        if problems:
            lines = [f"vehicle {aid}: {self._never_ready(aid, why)}" for aid, why in sorted(problems.items())]
            if len(ok) < need:
                raise FlightError([f"preflight checks failed after {self.opts.preflight_timeout_s:g} s:"] + lines)
            for line in lines:
                self.events("excluded", detail=line)
        return ok

    async def _ask(self, aid: int, v: Any, origin_asks: dict[int, int]) -> None:
        """The streams, ArduPilot's ground-station id, and the estimator's origin."""
        veh = self.fleet.vehicles[aid]
        await veh.request_streams(STREAMS_HZ, wait=False)
        # the speed limits: asked with the streams (a vehicle is rarely ready before they arrive;
        # one whose parameters never come flies under the mission's limits, with a note)
        if not self._speed_read(aid) and hasattr(veh, "request_params"):
            veh.request_params(param_names(self._autopilot[aid]))
        if v.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA and hasattr(veh, "send"):  # whose GCS is it?
            for name in GCS_SYSID_PARAMS:
                veh.send(("param_request_read", {"target_system": aid, "target_component": mavlink.MAV_COMP_ID_AUTOPILOT1,
                                                 "param_id": name.encode(), "param_index": -1}))
        # the estimator's own origin: PX4 sends GPS_GLOBAL_ORIGIN only when asked
        if v.origin_source != "gps_global_origin" and origin_asks.get(aid, 0) < 5:
            origin_asks[aid] = origin_asks.get(aid, 0) + 1
            ask = getattr(veh, "request_message", None)
            if ask is not None:
                ask(mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)

    def check_gcs_sysid(self, aid: int) -> None:
        """An ArduPilot vehicle whose ground-station id is not ours ignores our heartbeat for its GCS failsafe."""
        v = self.fleet.cache.vehicles.get(aid)
        if v is None:
            return
        ours = self.links.gcs_sysid
        for name in GCS_SYSID_PARAMS:
            val = v.params.get(name)
            if val is not None and int(val) not in (0, ours) and aid not in self._warned_gcs:
                self._warned_gcs.add(aid)
                self.say(f"vehicle {aid}: warning: {name} is {int(val)}, not this ground station's id {GCS_SYSID}: its GCS "
                         f"failsafe does not count our heartbeat (set {name} to {GCS_SYSID})")
                self.events("gcs_sysid_mismatch", vehicle=aid, param=name, value=int(val))

    def _never_ready(self, aid: int, why: str) -> str:
        """The reason a vehicle is not flown, with what to check for a missing heartbeat."""
        if why.startswith("a position"):
            return f"outside the geofence {why[why.index('('):]}"
        if why != "heartbeat":
            return f"not ready (still waiting for {why})"
        url = next((a.url for a in self.fleet.agents if a.id == aid), None)
        link = self.links.links.get(url or "")
        tried = link.describe() if link is not None else (url or "no url")
        bindings: Bindings = self.links.bindings
        heard = sorted(bindings.bound)
        return (f"no heartbeat (link {url}: {tried}; heard from vehicles {heard or 'none'}). Check that the vehicle "
                f"is on and its system id is {aid}, that the URL is its port (a sending URL needs the vehicle to listen "
                f"there; a listening URL needs the vehicle to send there), and the firewall")


async def take_off(ctx: FlightContext, ok: list[int]) -> list[int]:
    """Take off every vehicle in ``ok`` and hand it to the set-point stream in OFFBOARD / GUIDED;
    returns the ones that made it.

    Raises:
        FlightError: fewer than ``min_agents`` (default: all) took off.
    """
    fleet, targets, events, clock = ctx.fleet, ctx.targets, ctx.events, ctx.clock
    dim2 = ctx.mission.controller.dimension == 2
    alt = ctx.mission.altitude.target_m if dim2 else ctx.opts.takeoff_alt_m

    async def one(aid: int) -> int | None:
        veh = fleet.vehicles[aid]
        for attempt in range(20):  # retry mode + arm + take-off as a unit while estimators settle
            try:
                if veh.is_ardupilot:
                    await veh.set_mode("GUIDED")
                elif veh.tel.mode == "OFFBOARD":
                    # PX4 returns to OFFBOARD after an offboard flight's landing, and disarmed in
                    # OFFBOARD without set-points it refuses to arm: a second flight starts in HOLD
                    await veh.set_mode("HOLD")
                await veh.arm()
                await veh.takeoff(alt)
                break
            except CommandError as e:
                if attempt == 19:
                    events("takeoff_failed", vehicle=aid, reason=str(e))
                    return None
                await clock.sleep(1.0)
        deadline = clock.now() + alt / 1.0 + 30.0
        while clock.now() < deadline:
            p = fleet.enu(aid)
            if p is not None and p[2] - fleet.start(aid)[2] > 0.8 * alt:
                break
            await clock.sleep(0.2)
        p = fleet.enu(aid)
        if p is None:
            return None
        targets.hold(aid, fleet.ned(aid, p))
        targets.streaming.add(aid)
        await clock.sleep(1.5)  # a second of stream before the switch (PX4 needs it)
        for attempt in range(5):
            try:
                await veh.set_mode("OFFBOARD")
                return aid
            except CommandError as e:
                if attempt == 4:
                    events("offboard_failed", vehicle=aid, reason=str(e))
                    return None
                await clock.sleep(1.0)
        return None

    results = await asyncio.gather(*(one(aid) for aid in ok))
    flying = [aid for aid in results if aid is not None]
    if len(flying) < (ctx.opts.min_agents or len(fleet.ids)):
        raise FlightError([f"only {len(flying)} of {len(fleet.ids)} vehicles took off"])
    return flying
