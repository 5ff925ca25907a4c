"""The flight: bring-up, take-off, the closed MBC loop over MAVLink, the end action, the log.

Bring-up (discovery, stream requests, preflight checks, arm and take-off per dialect), a set-point
stream per vehicle started before OFFBOARD / GUIDED, the closed loop, the end action, Ctrl-C /
SIGTERM landing everyone, and a log directory (flight.tlog, iterations.jsonl, the mission and
summary.json). A supervisor task keeps a state machine per vehicle (:mod:`mbc_gcs.states`),
reports lagging vehicles, takes lost and failsafe vehicles out of the MBC set, and watches the
controller: the 1 Hz ground-station heartbeat and the set-point stream go out only while the
controller beats, and a stalled controller is cancelled and every vehicle landed.
``dry_run`` starts the simulator in the same process with homes from the mission; everything
else is the same path.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import logging
import math
import shutil
import time
from collections import Counter
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.distance import pdist

from .engine import Engine
from .frames import Geodetic, enu_to_geodetic, mission_to_vehicle_ned, vehicle_ned_to_mission
from .ingest import CHECKS, Bindings, PositionGate
from .link import Link, LinkError, MavCodec, create_link
from .metrics import j_opt
from .mission import Mission
from .planner import final_j, history_metrics
from .states import LANDING_MODES, TROUBLE_STATES, LagDetector, VehicleStateMachine, VState, Watchdog
from .telemetry import TelemetryCache, VehicleTelemetry
from .tlog import TlogWriter
from .vehicle import Clock, CommandError, MavlinkVehicle

__all__ = ("FlightError", "FlightOptions", "fly")

log = logging.getLogger("mbc_gcs").getChild("flight")

LOST_AFTER_S = 3.0
"""A vehicle silent this long [mission s; at least a wall second] is lost and leaves the MBC set."""


MAVSDK_MAX_SPEEDUP = 10.0
"""Dry runs with MAVSDK agents run at most this fast: at 25x MAVSDK's callback thread cannot get
its telemetry into a busy event loop (it drops callbacks; measured, see docs/benchmarks.md)."""

STREAMS_HZ = {32: 20.0, 33: 5.0, 30: 5.0, 85: 1.0, 242: 1.0, 245: 2.0, 1: 1.0, 49: 1.0}
"""The telemetry a flight asks each vehicle for [Hz by message id]: LOCAL_POSITION_NED 20,
GLOBAL_POSITION_INT 5, ATTITUDE 5, POSITION_TARGET_LOCAL_NED 1, HOME_POSITION 1,
EXTENDED_SYS_STATE 2, SYS_STATUS 1, GPS_GLOBAL_ORIGIN 1 (PX4 sends several of these at 50 Hz
by default; a fleet does not need it)."""


REJECTED_TLOG_MAX_BYTES = 50_000_000
"""rejected.tlog (what came in and was dropped) stops growing here: a flood cannot fill the disk."""

GCS_SYSID_PARAMS = ("MAV_GCS_SYSID", "SYSID_MYGCS")
"""ArduPilot's ground-station id: 4.7 and later, and the name before (only one exists on a vehicle)."""


class FlightError(Exception):
    """The flight cannot start or go on (listed reasons)."""


@dataclass
class FlightOptions:
    """How to fly."""

    dry_run: bool = False
    speedup: float = 20.0
    """Dry runs only: the simulator's (and the mission clock's) speed-up."""
    logs: Path = Path("logs")
    min_agents: int | None = None
    """Fly with at least this many healthy vehicles (default: all)."""
    iterations: int | None = None
    """Override the mission's iteration count."""
    signing_key: bytes | None = None
    takeoff_alt_m: float = 5.0
    """First climb (dimension 3; dimension 2 climbs to the target altitude)."""
    progress: Any = None
    """Called with (iteration, total, info dict) after every iteration; may return an awaitable,
    which the controller awaits (a slow one stalls the controller and trips its watchdog)."""
    monitor: Any = None
    """Called with :meth:`status` snapshots (a dict) about 4 times a wall second: the dashboard."""
    sim_faults: dict[int, Any] = field(default_factory=dict)
    stop_action: str | None = None
    """On Ctrl-C / SIGTERM / a stalled controller: land, rtl or hold (default: the mission's
    ``stop_action``)."""
    preflight_timeout_s: float = 120.0
    """How long booting vehicles are waited for (heartbeat, GPS, origin, position) [s, wall]."""
    say: Any = None
    """Called with lines for the operator (links, what each vehicle waits for); default: log."""
    forward: list[str] = field(default_factory=list)
    """URLs every vehicle packet is forwarded to (QGroundControl, MAVProxy, a logger)."""
    forward_readonly: bool = False
    """Drop what the watchers send instead of passing it to the vehicles."""


class _Flight:
    def __init__(self, mission: Mission, opts: FlightOptions) -> None:
        self.m = mission
        self.opts = opts
        self.clock = Clock(opts.speedup if opts.dry_run else 1.0)
        self.origin = Geodetic(mission.origin.lat_deg, mission.origin.lon_deg, mission.origin.alt_m)
        self.agents = mission.agent_list()
        self.ids = [a.id for a in self.agents]
        self.cache = TelemetryCache(gcs_sysid=255)
        self.bindings = Bindings(accept=frozenset(self.ids), gcs_sysid=255,
                                 on_event=lambda kind, info: self.event(f"link_{kind}", **info))
        fence = mission.geofence_box()
        starts = np.array([a.start for a in self.agents], dtype=float)
        # a vehicle's local origin is near its start; nothing flies farther than the fence allows
        reach = float(np.linalg.norm(np.asarray(fence.max) - np.asarray(fence.min))) + float(np.abs(starts).max(initial=0.0))
        self.gate = PositionGate(envelope_m=reach + 1000.0)
        self.rejected: dict[str, Counter[str]] = {}
        """Frames dropped, per vehicle (or 'other' for ids outside the mission) and reason."""
        self._rejected_tlog: TlogWriter | None = None
        self._origins_seen: dict[int, int] = {}
        self.forwarder: Any = None
        self.codec: MavCodec | None = None
        self.stop_detail: str | None = None
        """How the operator stopped the flight (with ``stopped_by``)."""
        self.abort: str | None = None
        """Why the flight ended early without an operator (every vehicle lost, failed safe)."""
        self.left_control: dict[int, str] = {}
        """Vehicles that left the control mode during the MBC phase, and who took them."""
        self.waiting: dict[int, str] = {}
        self.wait_deadline: float | None = None
        self._warned_gcs: set[int] = set()
        self.watcher_commands: dict[int, tuple[float, str]] = {}
        """Per vehicle: (mission time, watcher URL) of the last mode / land command a watcher sent it."""
        self.links: dict[str, Link] = {}
        self.link_of: dict[int, Link] = {}
        self.vehicles: dict[int, Any] = {}
        """The vehicle interface per agent: MavlinkVehicle or mavsdk_backend.MavsdkVehicle."""
        self.targets_ned: dict[int, tuple[float, float, float]] = {}
        self.streaming: set[int] = set()
        self.lost: set[int] = set()
        self.events: list[dict[str, Any]] = []
        self.sim: Any = None
        stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
        self.dir = opts.logs / f"{stamp}-{mission.display_name}"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.tlog = TlogWriter(self.dir / "flight.tlog")
        self.jsonl = open(self.dir / "iterations.jsonl", "a", buffering=1)
        self._tasks: list[asyncio.Task[None]] = []
        self.stop = asyncio.Event()
        """Set by Ctrl-C / SIGTERM: the loop ends and every vehicle lands."""
        self.stopped_by: str | None = None
        # a silence of LOST_AFTER_S mission seconds, and at least a wall second: at a dry run's
        # speed-up a pause of the process (a garbage collection) is many mission seconds
        self.lost_after_s = max(LOST_AFTER_S, self.clock.speedup)
        self.machines = {aid: VehicleStateMachine(aid, self.lost_after_s) for aid in self.ids}
        # three iteration periods, and at least a wall second: a sped-up dry run turns the event
        # loop's wall-time jitter into long mission-time gaps
        self.watchdog = Watchdog(max(3.0 * mission.timing.iteration_period_s, self.clock.speedup))
        self.stalled = asyncio.Event()
        """Set by the supervisor when the armed watchdog times out."""
        self.lag = LagDetector(len(self.ids))
        self.phase = "starting"
        self.iteration = 0
        self.total = opts.iterations or mission.controller.iterations
        self.j_now: float | None = None
        self.j_opt_n: float | None = None
        self.min_sep_m: float | None = None
        self.commanded: dict[int, np.ndarray] = {}
        self.active = np.zeros(len(self.ids), dtype=bool)
        self.last_active = np.ones(len(self.ids), dtype=bool)
        self.history: list[np.ndarray] = []
        self.js: list[float] = []
        self.engine: Engine | None = None
        self.final_action: str | None = None
        self.hub: Any = None
        """The MAVSDK instance, when an agent uses ``backend: mavsdk``."""
        self._prepared: asyncio.Future[tuple[Engine, float]] | None = None

    def event(self, kind: str, **info: Any) -> None:
        e = {"t": round(self.clock.now(), 3), "event": kind, **info}
        self.events.append(e)
        log.info("%s %s", kind, " ".join(f"{k}={v}" for k, v in info.items()))

    # -- bring-up ----------------------------------------------------------------------------
    async def start_sim(self) -> dict[int, str]:
        from sim.autopilots import VehicleConfig
        from sim.fleet import FleetConfig
        from sim.server import FleetServer

        cfgs = []
        for a in self.agents:
            lat, lon, alt = enu_to_geodetic(self.origin, np.array(a.start, dtype=float))
            cfgs.append(VehicleConfig(sysid=a.id, autopilot=a.autopilot, home_lat_deg=float(lat), home_lon_deg=float(lon),
                                      home_alt_m=float(alt), ekf_delay_s=2.0 if a.autopilot == "ardupilot" else 1.0,
                                      params={"GF_MAX_HOR_DIST": 5000.0, "FENCE_RADIUS": 5000.0,
                                              # a sped-up clock turns wall-time jitter into long
                                              # mission-time gaps: allow 100 ms of wall time, 250 ms
                                              # through MAVSDK (its threads and the relay add gaps
                                              # of up to 136 ms, measured; 100 ms tripped it in CI)
                                              "COM_OF_LOSS_T": max(1.0, (0.25 if a.backend == "mavsdk" else 0.1)
                                                                   * self.clock.speedup)}))
        self.sim = FleetServer(FleetConfig(cfgs), layout="udp-server", speedup=self.clock.speedup,
                               signing_key=self.opts.signing_key, faults=self.opts.sim_faults)
        await self.sim.start()
        self.clock = Clock(self.clock.speedup, follow=self.sim.clock)  # mission time = simulated time
        return {a.id: f"udpout://127.0.0.1:{port}" for a, port in zip(self.agents, self.sim.ports)}

    def say(self, line: str) -> None:
        if self.opts.say is not None:
            self.opts.say(line)
        else:
            log.info("%s", line)

    async def open_links(self, urls: dict[int, str]) -> None:
        codec = self.codec = MavCodec(255, 190, self.opts.signing_key)
        backends = {a.id: a.backend for a in self.agents}
        for aid, url in urls.items():
            if backends.get(aid) == "mavsdk":
                await self._open_mavsdk(aid, url)
                continue
            if url not in self.links:
                link = create_link(url, codec, self._on_message, self.tlog, self.bindings)
                link.screen = self._screen
                link.on_reject = self._on_reject
                if self.opts.forward:  # a call per received frame only when someone watches
                    link.on_raw_admitted = self._forward_out
                await link.open()
                self.links[url] = link
                users = [a for a, u in urls.items() if u == url]
                self.say(f"link {url}: {link.describe()} (vehicle{'s' if len(users) > 1 else ''} "
                         f"{', '.join(map(str, users))})")
            tel = self.cache.vehicles.get(aid)
            self.link_of[aid] = self.links[url]
            self.vehicles[aid] = MavlinkVehicle(aid, self.links[url], tel, self.clock,  # type: ignore[arg-type]
                                                command_timeout_s=0.15 if self.opts.dry_run else 0.5)

    async def _open_mavsdk(self, aid: int, url: str) -> None:
        from .mavsdk_backend import MavsdkHub, MavsdkVehicle

        if self.opts.signing_key is not None:
            raise FlightError([f"agent {aid}: the MAVSDK backend does not sign; use backend: mavlink with --signing-key"])
        if self.hub is None:
            self.hub = MavsdkHub(self.tlog)
            await self.hub.open()
        await self.hub.add(url)
        tel = self.cache.vehicles.setdefault(aid, VehicleTelemetry(aid))
        self.vehicles[aid] = MavsdkVehicle(aid, self.hub, tel, self.clock, url)

    def _screen(self, msg: Any, now: float) -> str | None:
        """The content check of every frame the bindings admitted."""
        kind = msg.get_type()
        if kind == "LOCAL_POSITION_NED":  # the gate checks the position; the velocity here
            if not math.isfinite(msg.vx + msg.vy + msg.vz):
                return "non_finite"
            return self.gate.check(msg.get_srcSystem(), (msg.x, msg.y, msg.z), self.clock.to_mission(now))
        fn = CHECKS.get(kind)
        return None if fn is None else fn(msg)

    def _on_reject(self, msg: Any, raw: bytes, reason: str) -> None:
        sysid = msg.get_srcSystem()
        self.rejected.setdefault(str(sysid) if sysid in self.machines else "other", Counter())[reason] += 1
        if self._rejected_tlog is None:
            self._rejected_tlog = TlogWriter(self.dir / "rejected.tlog")
        if self._rejected_tlog.bytes < REJECTED_TLOG_MAX_BYTES:
            self._rejected_tlog.write(raw, outgoing=False)

    def rejected_summary(self) -> dict[str, dict[str, Any]]:
        """What was dropped: per vehicle and reason; 'other' for ids outside the mission;
        'link' for bytes that were no MAVLink frame (garbage, bad CRC, bad signature) and frames of
        message ids the common dialect does not define."""
        out = {k: dict(sorted(c.items())) for k, c in sorted(self.rejected.items())}
        bad = sum(lk.parser.bad_packets for lk in self.links.values())
        unknown: Counter[int] = Counter()
        for lk in self.links.values():
            unknown.update(lk.parser.unknown_ids)
        if bad or unknown:
            link: dict[str, Any] = {"bad_frames": bad}
            if unknown:
                link["unknown_message_ids"] = sum(unknown.values())
                link["unknown_ids_seen"] = sorted(unknown)[:50]
            out["link"] = link
        return out

    async def open_forwarding(self) -> None:
        """The watchers of ``--forward`` (QGroundControl, MAVProxy, a logger)."""
        if not self.opts.forward:
            return
        from .forward import Forwarder

        fw = Forwarder(self.opts.forward, self._watcher_to_vehicle, set(self.ids), self.opts.forward_readonly, 255,
                       on_command=lambda sysid, url: self.watcher_commands.__setitem__(sysid, (self.clock.now(), url)))
        self.forwarder = fw
        for line in await fw.open():
            self.say(line)

    def _watcher_to_vehicle(self, raw: bytes, sysid: int | None) -> None:
        links = {id(lk): lk for aid, lk in self.link_of.items() if sysid is None or aid == sysid}
        for link in links.values():
            with contextlib.suppress(LinkError, OSError):
                link.send_raw(raw, sysid, log_it=True)

    def _forward_out(self, raw: bytes) -> None:
        if self.forwarder is not None:
            self.forwarder.from_vehicle(raw)

    def _on_message(self, msg: Any, now: float) -> None:
        v = self.cache.feed(msg, self.clock.to_mission(now))
        if v is None:
            return
        veh = self.vehicles.get(v.sysid)
        if isinstance(veh, MavlinkVehicle):
            if veh.tel is None:
                veh.tel = v
            veh.on_message(msg)

    async def heartbeat(self) -> None:
        hb = ("heartbeat", {"type": 6, "autopilot": 8, "base_mode": 0, "custom_mode": 0, "system_status": 4})
        while True:
            if self.watchdog.healthy(self.clock.now()):
                for link in self.links.values():
                    with contextlib.suppress(LinkError, OSError):
                        link.send(hb)
                # MAVSDK's vehicles get ours too (through their relays): MAVSDK's own heartbeat
                # is a wall-clock second, and does not stop when our controller does
                for relay in self.hub.relays.values() if self.hub is not None else ():
                    with contextlib.suppress(LinkError, OSError):
                        relay.send(hb)
            await self.clock.sleep(1.0)

    async def stream(self) -> None:
        """The set-point stream: every vehicle's latest target at ``setpoint_rate_hz``, on an
        absolute schedule (no drift; after a stall it resynchronises instead of bursting)."""
        period = 1.0 / self.m.timing.setpoint_rate_hz
        t_next = self.clock.now()
        while True:
            if self.watchdog.healthy(self.clock.now()):
                for aid in list(self.streaming):
                    t = self.targets_ned.get(aid)
                    if t is not None and aid not in self.lost:
                        with contextlib.suppress(LinkError, OSError, ValueError):
                            self.vehicles[aid].send_position_ned(*t)
            t_next += period
            now = self.clock.now()
            if t_next < now - period:
                t_next = now
            await self.clock.sleep(t_next - now)

    def enu(self, aid: int) -> np.ndarray | None:
        v = self.cache.vehicles.get(aid)
        if v is None or v.pos_ned is None or v.origin is None:
            return None
        return vehicle_ned_to_mission(self.origin, v.origin, np.array(v.pos_ned))

    def ned(self, aid: int, enu: np.ndarray) -> tuple[float, float, float]:
        v = self.cache.vehicles[aid]
        assert v.origin is not None
        n = mission_to_vehicle_ned(self.origin, v.origin, enu)
        return (float(n[0]), float(n[1]), float(n[2]))

    def waiting_for(self, aid: int) -> str | None:
        """What vehicle ``aid`` still lacks before it can fly (None: ready)."""
        v = self.cache.vehicles.get(aid)
        if v is None or v.heartbeat_t is None:
            return "heartbeat"
        if v.gps_fix is not None and v.gps_fix < 3:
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
        p = self.enu(aid)
        # the floor gets a metre of slack: a vehicle on the ground reads z about 0
        lo = [fence.min[0], fence.min[1], fence.min[2] - 1.0]
        if p is None or not all(lo[k] <= p[k] <= fence.max[k] for k in range(3)):
            return f"a position inside the geofence (at {None if p is None else np.round(p, 1).tolist()})"
        return None

    async def preflight(self) -> list[int]:
        """Wait up to ``preflight_timeout_s`` (wall) for every vehicle to be ready: a line per
        vehicle says what it waits for, again whenever that changes. Returns the ready ones.

        Raises:
            FlightError: fewer than ``min_agents`` (default: all) are ready in time.
        """
        t0 = time.monotonic()
        deadline = t0 + self.opts.preflight_timeout_s
        self.wait_deadline = deadline
        asked: dict[int, float] = {}
        origin_asks: dict[int, int] = {}
        shown: dict[int, str | None] = {}
        problems: dict[int, str] = {}
        last_note = t0
        while True:
            now = self.clock.now()
            problems = {}
            for aid in self.ids:
                why = self.waiting_for(aid)
                v = self.cache.vehicles.get(aid)
                if v is not None and v.heartbeat_t is not None and aid in self.vehicles:
                    # ask for the streams at once, then again every 2 s while something is missing
                    missing = v.pos_ned is None or v.origin is None or v.landed_state is None or v.battery_pct is None
                    if aid not in asked or (missing and now - asked[aid] > 2.0):
                        asked[aid] = now
                        await self.vehicles[aid].request_streams(STREAMS_HZ, wait=False)
                        if v.autopilot == 3 and hasattr(self.vehicles[aid], "send"):  # ArduPilot: whose GCS is it?
                            for name in GCS_SYSID_PARAMS:
                                self.vehicles[aid].send(("param_request_read", {"target_system": aid, "target_component": 1,
                                                                                "param_id": name.encode(), "param_index": -1}))
                        # the estimator's own origin: PX4 sends GPS_GLOBAL_ORIGIN only when asked
                        if v.origin_source != "gps_global_origin" and origin_asks.get(aid, 0) < 5:
                            origin_asks[aid] = origin_asks.get(aid, 0) + 1
                            ask = getattr(self.vehicles[aid], "request_message", None)
                            if ask is not None:
                                ask(49)
                if why is not None:
                    problems[aid] = why
                if shown.get(aid, "") != why:
                    shown[aid] = why
                    waited = time.monotonic() - t0
                    self.say(f"vehicle {aid}: ready" if why is None else f"vehicle {aid}: waiting for {why} ({waited:.0f} s)")
                    if why is None:
                        p = self.enu(aid)
                        v = self.cache.vehicles[aid]
                        self._check_gcs_sysid(aid)
                        self.event("ready", vehicle=aid, waited_s=round(waited, 1),
                                   pos_enu=None if p is None else [round(float(c), 3) for c in p],
                                   origin_source=v.origin_source)
            self.waiting = dict(problems)
            if self.stop.is_set():
                raise FlightError([f"stopped by {self.stopped_by} before take-off"])
            if not problems or time.monotonic() >= deadline:
                break
            if time.monotonic() - last_note >= 10.0:
                last_note = time.monotonic()
                left = deadline - last_note
                self.say(f"waiting for {len(problems)} of {len(self.ids)} vehicles ({left:.0f} s left): "
                         + "; ".join(f"{aid}: {why}" for aid, why in sorted(problems.items())))
            await self.clock.sleep(0.2)
        self.waiting = {}
        self.wait_deadline = None
        for aid in self.ids:
            self._check_gcs_sysid(aid)
        ok = [aid for aid in self.ids if aid not in problems]
        need = self.opts.min_agents or len(self.ids)
        if problems:
            lines = [f"vehicle {aid}: {self._never_ready(aid, why)}" for aid, why in sorted(problems.items())]
            if len(ok) < need:
                raise FlightError([f"preflight checks failed after {self.opts.preflight_timeout_s:g} s:"] + lines)
            for line in lines:
                self.event("excluded", detail=line)
        return ok

    def _check_gcs_sysid(self, aid: int) -> None:
        """An ArduPilot vehicle whose ground-station id is not ours ignores our heartbeat for its GCS failsafe."""
        v = self.cache.vehicles.get(aid)
        if v is None:
            return
        for name in GCS_SYSID_PARAMS:
            val = v.params.get(name)
            if val is not None and int(val) not in (0, self.codec.sysid if self.codec else 255) and aid not in self._warned_gcs:
                self._warned_gcs.add(aid)
                self.say(f"vehicle {aid}: warning: {name} is {int(val)}, not this ground station's id 255: its GCS "
                         f"failsafe does not count our heartbeat (set {name} to 255)")
                self.event("gcs_sysid_mismatch", vehicle=aid, param=name, value=int(val))

    def _never_ready(self, aid: int, why: str) -> str:
        """The reason a vehicle is not flown, with what to check for a missing heartbeat."""
        if why != "heartbeat":
            return f"not ready (still waiting for {why})" if not why.startswith("a position") else f"outside the geofence {why[why.index('('):]}"
        url = next((a.url for a in self.agents if a.id == aid), None)
        link = self.links.get(url or "")
        tried = link.describe() if link is not None else (url or "no url")
        heard = sorted(self.bindings.bound)
        return (f"no heartbeat (link {url}: {tried}; heard from vehicles {heard or 'none'}). Check that the vehicle "
                f"is on and its system id is {aid}, that the URL is its port (a sending URL needs the vehicle to listen "
                f"there; a listening URL needs the vehicle to send there), and the firewall")

    async def takeoff(self, ok: list[int]) -> list[int]:
        dim2 = self.m.controller.dimension == 2
        alt = self.m.altitude.target_m if dim2 else self.opts.takeoff_alt_m

        async def one(aid: int) -> int | None:
            veh = self.vehicles[aid]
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
                        self.event("takeoff_failed", vehicle=aid, reason=str(e))
                        return None
                    await self.clock.sleep(1.0)
            deadline = self.clock.now() + alt / 1.0 + 30.0
            while self.clock.now() < deadline:
                p = self.enu(aid)
                if p is not None and p[2] - self.agents[self.ids.index(aid)].start[2] > 0.8 * alt:
                    break
                await self.clock.sleep(0.2)
            p = self.enu(aid)
            if p is None:
                return None
            self.targets_ned[aid] = self.ned(aid, p)
            self.streaming.add(aid)
            await self.clock.sleep(1.5)  # a second of stream before the switch (PX4 needs it)
            for attempt in range(5):
                try:
                    await veh.set_mode("OFFBOARD")
                    return aid
                except CommandError as e:
                    if attempt == 4:
                        self.event("offboard_failed", vehicle=aid, reason=str(e))
                        return None
                    await self.clock.sleep(1.0)
            return None

        results = await asyncio.gather(*(one(aid) for aid in ok))
        flying = [aid for aid in results if aid is not None]
        if len(flying) < (self.opts.min_agents or len(self.ids)):
            raise FlightError([f"only {len(flying)} of {len(self.ids)} vehicles took off"])
        return flying

    # -- the supervisor ----------------------------------------------------------------------
    async def supervise(self) -> None:
        """Every 0.2 mission s: the state machines, the watchdog; the monitor ~4 times a wall s."""
        shown = -math.inf
        while True:
            now = self.clock.now()
            self.update_states(now)
            if not self.watchdog.healthy(now) and not self.stalled.is_set():
                self.event("controller_stalled", silent_s=round(now - self.watchdog.last_beat, 1), iteration=self.iteration)
                self.stalled.set()
            if self.opts.monitor is not None and time.monotonic() - shown >= 0.25:
                shown = time.monotonic()
                self.opts.monitor(self.status())
            await self.clock.sleep(0.2)

    def update_states(self, now: float) -> None:
        """One step of every vehicle's state machine from the telemetry cache, with its events."""
        for k, aid in enumerate(self.ids):
            m = self.machines[aid]
            tr = m.update(self.cache.vehicles.get(aid), now)
            if tr is None:
                continue
            old, new = tr
            self.event("state", vehicle=aid, old=old.value, new=new.value)
            if new is VState.LOST:
                self.lost.add(aid)
                self.streaming.discard(aid)
                v = self.cache.vehicles.get(aid)
                self.event("vehicle_lost", vehicle=aid, silent_s=round(v.age(now), 1) if v else None)
            elif new in (VState.FAILSAFE, VState.LANDED) and self.active[k] and m.requested == "control":
                # the autopilot (or a pilot) took it, or it was disarmed (kill): it leaves the MBC
                # set and is not fought
                self.active[k] = False
                self.streaming.discard(aid)
                v = self.cache.vehicles.get(aid)
                by = self._who_took(aid, now) if new is VState.FAILSAFE else "operator (disarmed: kill)"
                self.left_control[aid] = by
                if by == "autopilot":
                    self.event("vehicle_failsafe", vehicle=aid, mode=v.mode if v else None,
                               system_status=v.system_status if v else None)
                else:
                    self.event("vehicle_taken_by_operator", vehicle=aid, mode=v.mode if v else None, by=by)
        for aid in self.ids:
            v = self.cache.vehicles.get(aid)
            if v is not None and len(v.origin_changes) != self._origins_seen.get(aid, 0):
                # positions are never mixed across an origin change: the gate starts afresh
                self._origins_seen[aid] = len(v.origin_changes)
                t, old, new_o, moved = v.origin_changes[-1]
                self.gate.forget(aid)
                self.event("origin_changed", vehicle=aid, moved_m=round(moved, 2), source=v.origin_source,
                           lat_deg=round(new_o.lat_deg, 7), lon_deg=round(new_o.lon_deg, 7), alt_m=round(new_o.alt_m, 2))

    def _who_took(self, aid: int, now: float) -> str:
        """Who switched a vehicle out of the control mode: a watcher (its command came through
        our forwarding), an operator (a landing mode the autopilot gave no failsafe reason for:
        land-all, QGC on its own link, the RC), or the autopilot (a failsafe)."""
        v = self.cache.vehicles.get(aid)
        cmd = self.watcher_commands.get(aid)
        if cmd is not None and now - cmd[0] < 5.0:
            return f"watcher {cmd[1]}"
        if v is None:
            return "autopilot"
        critical = v.system_status in TROUBLE_STATES
        failsafe_text = any(now - t < 5.0 and ("failsafe" in text.lower() or "battery" in text.lower())
                            for t, _, text in v.texts)
        if v.mode in LANDING_MODES and not critical and not failsafe_text:
            return "operator"
        return "autopilot"

    def status(self) -> dict[str, Any]:
        """A snapshot for the dashboard: the flight and a row per vehicle (plain data)."""
        now = self.clock.now()
        rows = []
        for k, aid in enumerate(self.ids):
            v = self.cache.vehicles.get(aid)
            pos = self.enu(aid)
            tgt = self.commanded.get(aid) if self.phase == "mbc" else None
            err = self.lag.error_m[k] if self.phase == "mbc" else math.nan
            rows.append({
                "id": aid, "backend": getattr(self.vehicles.get(aid), "backend", None) or self.agents[k].backend,
                "state": self.machines[aid].state.value,
                "mode": v.mode if v else None, "armed": bool(v.armed) if v else None,
                "active": bool(self.active[k]), "lagging": bool(self.lag.lagging[k]),
                "pos_enu": None if pos is None else [round(float(x), 2) for x in pos],
                "target_enu": None if tgt is None else [round(float(x), 2) for x in tgt],
                "tracking_m": None if not np.isfinite(err) else round(float(err), 2),
                "battery_pct": v.battery_pct if v else None,
                "link_age_s": None if v is None or v.last_heard_t is None else round(v.age(now), 2),
                "rejected": sum(self.rejected.get(str(aid), {}).values()),
                "waiting": self.waiting.get(aid),
            })
        jr = None if self.j_now is None or not self.j_opt_n else self.j_now / self.j_opt_n
        return {"mission": self.m.display_name, "phase": self.phase, "t": round(now, 1), "iteration": self.iteration,
                "total": self.total, "j": self.j_now, "j_ratio": jr, "min_separation_m": self.min_sep_m,
                "active": int(self.active.sum()), "vehicles": rows, "events": self.events[-5:],
                "rejected_other": sum(self.rejected.get("other", {}).values()),
                "wait_left_s": None if self.wait_deadline is None else max(0.0, round(self.wait_deadline - time.monotonic(), 1))}

    # -- the loop ----------------------------------------------------------------------------
    async def mbc(self, flying: list[int]) -> dict[str, Any]:
        """The closed loop. Keeps its history on ``self`` so a cancelled loop still has a record."""
        self.active[:] = [aid in flying for aid in self.ids]
        engine, self.j_opt_n = await self.prepare(int(self.active.sum()))
        self.engine = engine
        n = len(self.ids)
        iters = self.total
        period = self.m.timing.iteration_period_s
        for aid in flying:
            self.machines[aid].request("control")
        last = np.array([self.agents[k].start for k in range(n)], dtype=float)
        self.phase = "mbc"
        self.jsonl.write(json.dumps({"kind": "start", "t": round(self.clock.now(), 3), "seed": engine.seed, "ids": self.ids,
                                     "active": flying, "speedup": self.clock.speedup, "dry_run": self.opts.dry_run,
                                     "iterations": iters, "period_s": period}) + "\n")
        self.watchdog.arm(self.clock.now())
        t_next = self.clock.now()
        for it in range(iters):
            self.watchdog.beat(self.clock.now())
            if self.stop.is_set():
                self.event("operator_stop", iteration=it, signal=self.stopped_by)
                break
            active = self.active
            pos = last.copy()
            for k, aid in enumerate(self.ids):
                if active[k] and aid in self.lost:
                    active[k] = False
                p = self.enu(aid)
                if p is not None:
                    pos[k] = p
            last = pos
            finite = np.isfinite(pos).all(axis=1)
            if (active & ~finite).any():  # never reached (the screen drops them); never given to the engine
                active &= finite
            if not active.any():
                flown = [aid for aid in flying if aid not in self.lost]
                if flown and all(self.left_control.get(aid, "autopilot") != "autopilot" for aid in flown):
                    self.stopped_by = "operator"
                    by: dict[str, list[int]] = {}
                    for aid in flown:
                        by.setdefault(self.left_control[aid], []).append(aid)
                    how = {"operator": "switched to a landing mode by a ground station or pilot outside this one "
                                       "(land-all, QGroundControl, the RC)",
                           "operator (disarmed: kill)": "disarmed from outside this ground station (kill)"}
                    self.stop_detail = "; ".join(
                        f"vehicle{'s' if len(ids) > 1 else ''} {', '.join(map(str, ids))} "
                        + how.get(who, f"switched to a landing mode by {who}") for who, ids in by.items())
                    self.event("operator_stop", iteration=it, signal=None, detail=self.stop_detail)
                else:
                    self.abort = "every vehicle was lost or failed safe"
                    self.event("aborted", iteration=it, reason=self.abort)
                break
            self.last_active = active.copy()
            r = engine.step(pos, active)
            for k, aid in enumerate(self.ids):
                if active[k]:
                    self.targets_ned[aid] = self.ned(aid, r.targets[k])
                    self.commanded[aid] = r.targets[k]
            started, caught = self.lag.update(pos, r.targets, active)
            for k in started:
                self.event("lagging", vehicle=self.ids[k], error_m=round(float(self.lag.error_m[k]), 2), iteration=it)
            for k in caught:
                self.event("caught_up", vehicle=self.ids[k], iteration=it)
            self.history.append(pos)
            self.js.append(r.j_total)
            if active.sum() >= 2:
                self.min_sep_m = float(pdist(pos[active]).min())
            self.iteration, self.j_now = it + 1, r.j_total
            # full precision (JSON floats round-trip exactly): replay --verify re-runs the engine on these
            rec = {"iteration": it, "t": round(self.clock.now(), 3), "measured_enu": pos.tolist(),
                   "commanded_enu": r.targets.tolist(), "j": r.j, "j_alt": r.j_alt, "sigma": r.sigma.tolist(),
                   "a": r.a, "c": r.c, "active": [self.ids[k] for k in np.flatnonzero(active)], "events": r.events}
            self.jsonl.write(json.dumps(rec) + "\n")
            if self.opts.progress:
                ret = self.opts.progress(it + 1, iters, {"j": r.j_total, "active": int(active.sum())})
                if asyncio.iscoroutine(ret) or isinstance(ret, asyncio.Future):
                    await ret
            t_next += period
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self.stop.wait(), max(0.0, t_next - self.clock.now()) / self.clock.speedup)
        return self.result()

    async def prepare(self, n_active: int) -> tuple[Engine, float]:
        """The engine and J_opt for ``n_active`` vehicles, computed in a worker thread: J_opt
        takes seconds on a fresh cache (a volume mission: 3D restarted Lloyd), and on the event
        loop that would stop the set-point stream and trip every vehicle's offboard-loss
        failsafe (seen: all nine of volume.yaml in HOLD). Started at bring-up, awaited here."""
        if self._prepared is None:
            self._prepared = asyncio.ensure_future(self._compute(len(self.ids)))
        engine, jo = await self._prepared
        if n_active != len(self.ids):
            jo = (await asyncio.to_thread(j_opt, engine.grid, n_active)).value
        return engine, jo

    async def _compute(self, n: int) -> tuple[Engine, float]:
        engine = await asyncio.to_thread(Engine, self.m)
        return engine, (await asyncio.to_thread(j_opt, engine.grid, n)).value

    def result(self) -> dict[str, Any]:
        """The loop's record so far, closed with the positions measured now."""
        assert self.engine is not None
        last = self.history[-1] if self.history else np.array([a.start for a in self.agents], dtype=float)
        final = np.array([p if (p := self.enu(aid)) is not None else last[k] for k, aid in enumerate(self.ids)])
        if not self.jsonl.closed:
            self.jsonl.write(json.dumps({"kind": "final", "t": round(self.clock.now(), 3), "measured_enu": final.tolist(),
                                         "active": [self.ids[k] for k in np.flatnonzero(self.active)]}) + "\n")
        # the metrics are over the vehicles that flew the last iteration (all may have left since: an operator stop)
        return {"history": np.array(self.history + [final]), "j": list(self.js), "engine": self.engine,
                "active": self.active.copy() if self.active.any() else self.last_active.copy()}

    async def land_all(self, reason: str, action: str = "land") -> bool:
        """End the flight: ``land`` in place, ``rtl`` (return and land) or ``hold``.

        Returns whether every reachable vehicle is on the ground and disarmed (for ``hold``:
        whether every one is holding).
        """
        self.event("end_action", action=action, reason=reason)
        self.final_action = action
        self.phase = "landing" if action != "hold" else "holding"
        self.watchdog.disarm()
        targets = [aid for aid in self.ids if aid in self.vehicles and aid not in self.lost]
        for aid in targets:
            self.machines[aid].request(action)
            p = self.enu(aid)
            if aid in self.streaming and p is not None:
                self.targets_ned[aid] = self.ned(aid, p)  # brake: hold where it is until the command is taken

        async def one(aid: int) -> None:
            veh = self.vehicles[aid]
            v = self.cache.vehicles.get(aid)
            if action != "hold" and v is not None and (v.mode in LANDING_MODES or (v.landed and not v.armed)):
                # already landing (a pilot, land-all, its failsafe) or down: supervised, not overridden
                self.streaming.discard(aid)
                return
            try:
                for attempt in range(5):
                    try:
                        if action == "rtl":
                            await veh.rtl()
                        elif action == "hold":
                            await veh.set_mode("HOLD")
                        else:
                            await veh.land()
                        return
                    except (CommandError, LinkError) as e:
                        if attempt == 4:
                            self.event("end_action_failed", vehicle=aid, action=action, reason=str(e))
                        else:
                            await self.clock.sleep(0.5)
            finally:
                # the set-points stop once the vehicle took the command (or gave up: its
                # offboard-loss failsafe then acts)
                self.streaming.discard(aid)

        await asyncio.gather(*(one(a) for a in targets))
        if action == "hold":
            return all((v := self.cache.vehicles.get(a)) is not None and v.mode in ("HOLD", "BRAKE", "LOITER") for a in targets)
        deadline = self.clock.now() + 600.0
        while self.clock.now() < deadline:
            if all((v := self.cache.vehicles.get(a)) is not None and v.landed and not v.armed for a in targets):
                return True
            await self.clock.sleep(0.5)
        return False

    def all_landed(self) -> bool:
        """Every vehicle that is not lost is on the ground and disarmed."""
        return all((v := self.cache.vehicles.get(a)) is not None and v.landed and not v.armed
                   for a in self.ids if a in self.vehicles and a not in self.lost)

    def summary(self, res: dict[str, Any] | None, done: bool, wall_s: float) -> dict[str, Any]:
        """summary.json: the metrics from telemetry (when the MBC loop ran), how it ended, and
        what was rejected on the links."""
        self.update_states(self.clock.now())  # the last telemetry, not the last supervisor tick
        out: dict[str, Any] = {
            "mission": self.m.display_name, "variant": self.m.controller.variant, "dimension": self.m.controller.dimension,
            "agents": len(self.ids), "iterations": len(res["j"]) if res else 0, "dry_run": self.opts.dry_run,
        }
        if res is not None:
            hist = res["history"]
            engine: Engine = res["engine"]
            jo = j_opt(engine.grid, int(res["active"].sum())).value
            jf, j_alt, _ = final_j(engine, hist[-1], res["active"])
            out["seed"] = engine.seed
            out.update(history_metrics(self.m, hist, list(res["j"]) + [jf + j_alt], jo))
            out["lloyd_converged_iteration_5pct"] = None
        out.update({
            "wall_s": wall_s, "per_iteration_ms": None, "mission_s": round(self.clock.now(), 3),
            # dry runs: simulated seconds the clock stood still because the machine fell behind
            "sim_lost_s": round(self.sim.clock.lost_s, 3) if self.sim is not None else None,
            "end_action": self.final_action, "end_action_done": done, "landed_all": self.all_landed(),
            "stopped_by": self.stopped_by, "stop_detail": self.stop_detail, "aborted": self.abort,
            "lost": sorted(self.lost),
            "failsafe": sorted({e["vehicle"] for e in self.events if e["event"] == "vehicle_failsafe"}),
            "taken_by_operator": sorted({e["vehicle"] for e in self.events if e["event"] == "vehicle_taken_by_operator"}),
            "lagging": sorted({e["vehicle"] for e in self.events if e["event"] == "lagging"}),
            "controller_stalled": self.stalled.is_set(),
            "rejected": self.rejected_summary(),
            "final_states": {str(aid): self.machines[aid].state.value for aid in self.ids},
            "final_positions_enu": {str(aid): None if (p := self.enu(aid)) is None else [round(float(c), 3) for c in p]
                                    for aid in self.ids},
            "origins": {str(aid): None if (v := self.cache.vehicles.get(aid)) is None or v.origin is None else
                        {"source": v.origin_source, "lat_deg": round(v.origin.lat_deg, 7), "lon_deg": round(v.origin.lon_deg, 7),
                         "alt_m": round(v.origin.alt_m, 2)} for aid in self.ids},
            "events": self.events, "source": "telemetry",
        })
        return out

    async def close(self) -> None:
        if self._prepared is not None:
            if self._prepared.done():
                if not self._prepared.cancelled():
                    self._prepared.exception()  # retrieved, so never reported as unretrieved
            else:
                self._prepared.cancel()  # the thread finishes on its own; nothing waits for its result
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await t
        for veh in self.vehicles.values():
            with contextlib.suppress(Exception):
                await veh.close()
        for link in self.links.values():
            await link.close()
        if self.forwarder is not None:
            await self.forwarder.close()
        if self.hub is not None:
            await self.hub.close()
        if self.sim is not None:
            await self.sim.stop()
        self.tlog.close()
        if self._rejected_tlog is not None:
            self._rejected_tlog.close()
        self.jsonl.close()


async def fly(mission: Mission, opts: FlightOptions) -> tuple[dict[str, Any], Path]:
    """Fly a mission; returns its summary and the log directory.

    Raises:
        FlightError: the flight could not start (preflight, take-off) or every vehicle was lost.
    """
    if opts.dry_run and opts.speedup > MAVSDK_MAX_SPEEDUP and any(a.backend == "mavsdk" for a in mission.agent_list()):
        log.warning("MAVSDK backend: the dry run runs at %gx instead of %gx (MAVSDK drops telemetry callbacks "
                    "beyond that on this clock)", MAVSDK_MAX_SPEEDUP, opts.speedup)
        opts = dataclasses.replace(opts, speedup=MAVSDK_MAX_SPEEDUP)
    f = _Flight(mission, opts)
    t0 = time.monotonic()
    loop = asyncio.get_running_loop()
    import signal

    def _stop(name: str) -> None:
        if not f.stop.is_set():
            f.stopped_by = name
            log.warning("%s: stopping, every vehicle lands", name)
            f.stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop.add_signal_handler(sig, _stop, sig.name)
    if mission.source:
        with contextlib.suppress(OSError):
            shutil.copyfile(mission.source, f.dir / "mission.yaml")
    (f.dir / "mission.sha256").write_text(f"{mission.sha256}\n")
    landed = False
    res: dict[str, Any] | None = None
    failure: FlightError | None = None
    took_off = False
    try:
        try:
            urls = await f.start_sim() if opts.dry_run else {a.id: a.url or "" for a in f.agents}
            missing = [aid for aid, u in urls.items() if not u]
            if missing:
                raise FlightError([f"agent {aid}: no connection url in the mission" for aid in missing])
            try:
                await f.open_links(urls)
                await f.open_forwarding()
            except LinkError as e:
                raise FlightError([str(e)]) from None
            f._prepared = asyncio.ensure_future(f._compute(len(f.ids)))  # beside the bring-up
            f._tasks.append(asyncio.create_task(f.heartbeat(), name="gcs-heartbeat"))
            f._tasks.append(asyncio.create_task(f.stream(), name="setpoint-stream"))
            f._tasks.append(asyncio.create_task(f.supervise(), name="supervisor"))
            f.phase = "preflight"
            ok = await f.preflight()
            f.phase = "takeoff"
            took_off = True
            flying = await f.takeoff(ok)
        except FlightError as e:
            failure = e
        if failure is None:
            f.event("mbc_start", vehicles=flying)
            loop_task = asyncio.create_task(f.mbc(flying), name="mbc-controller")
            stall = asyncio.create_task(f.stalled.wait(), name="watchdog")
            try:
                await asyncio.wait({loop_task, stall}, return_when=asyncio.FIRST_COMPLETED)
                if loop_task.done():
                    res = loop_task.result()
                else:  # the controller stopped beating: cancel it, keep what it recorded
                    loop_task.cancel()
                    with contextlib.suppress(asyncio.CancelledError):
                        await loop_task
                    res = f.result()
            finally:
                stall.cancel()
                if not loop_task.done():
                    loop_task.cancel()
                    with contextlib.suppress(asyncio.CancelledError):
                        await loop_task
                if res is None and f.engine is not None:
                    res = f.result()
        if failure is None or took_off:
            # every end lands the vehicles: a partial take-off leaves none in the air
            if failure is not None:
                why = "take-off failed"
            elif f.stop.is_set() or f.stopped_by == "operator":
                why = "operator stop"
            elif f.stalled.is_set():
                why = "controller stalled"
            elif f.abort or res is None:
                why = "error"
            else:
                why = ""
            action = mission.end_action if not why else opts.stop_action or mission.stop_action
            landed = await f.land_all(why or "end of mission", action)
            f.phase = "done"
        summary = f.summary(res, landed, time.monotonic() - t0)
        if failure is not None:
            summary["aborted"] = " ".join(failure.args[0]) if failure.args and isinstance(failure.args[0], list) else str(failure)
        (f.dir / "summary.json").write_text(json.dumps(summary, indent=2, default=float) + "\n")
        if failure is not None:
            raise failure
        if f.abort:
            raise FlightError([f.abort, f"log: {f.dir}"])
        return summary, f.dir
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.remove_signal_handler(sig)
        await f.close()
