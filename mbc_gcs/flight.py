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
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.distance import pdist

from .engine import Engine
from .frames import Geodetic, enu_to_geodetic, mission_to_vehicle_ned, vehicle_ned_to_mission
from .link import Link, LinkError, MavCodec, create_link
from .metrics import j_opt
from .mission import Mission
from .planner import final_j, history_metrics
from .states import LagDetector, VehicleStateMachine, VState, Watchdog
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


class _Flight:
    def __init__(self, mission: Mission, opts: FlightOptions) -> None:
        self.m = mission
        self.opts = opts
        self.clock = Clock(opts.speedup if opts.dry_run else 1.0)
        self.origin = Geodetic(mission.origin.lat_deg, mission.origin.lon_deg, mission.origin.alt_m)
        self.agents = mission.agent_list()
        self.ids = [a.id for a in self.agents]
        self.cache = TelemetryCache(gcs_sysid=255)
        self.links: dict[str, Link] = {}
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
        self.history: list[np.ndarray] = []
        self.js: list[float] = []
        self.engine: Engine | None = None
        self.final_action: str | None = None
        self.hub: Any = None
        """The MAVSDK instance, when an agent uses ``backend: mavsdk``."""

    def event(self, kind: str, **info: Any) -> None:
        e = {"t": round(self.clock.now(), 3), "event": kind, **info}
        self.events.append(e)
        log.info("%s %s", kind, " ".join(f"{k}={v}" for k, v in info.items()))

    # -- bring-up ----------------------------------------------------------------------------
    async def start_sim(self) -> dict[int, str]:
        from sim.autopilot import VehicleConfig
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

    async def open_links(self, urls: dict[int, str]) -> None:
        codec = MavCodec(255, 190, self.opts.signing_key)
        backends = {a.id: a.backend for a in self.agents}
        for aid, url in urls.items():
            if backends.get(aid) == "mavsdk":
                await self._open_mavsdk(aid, url)
                continue
            if url not in self.links:
                link = create_link(url, codec, self._on_message, self.tlog)
                await link.open()
                self.links[url] = link
            tel = self.cache.vehicles.get(aid)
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

    async def discover(self) -> list[int]:
        deadline = self.clock.now() + max(30.0, 10.0 * self.clock.speedup)
        while self.clock.now() < deadline:
            ready = [aid for aid in self.ids if (v := self.cache.vehicles.get(aid)) is not None and v.heartbeat_t is not None]
            if len(ready) == len(self.ids):
                break
            await self.clock.sleep(0.2)
        return [aid for aid in self.ids if (v := self.cache.vehicles.get(aid)) is not None and v.heartbeat_t is not None]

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

    async def preflight(self, found: list[int]) -> list[int]:
        for aid in found:
            await self.vehicles[aid].request_streams(STREAMS_HZ, wait=False)
        deadline = self.clock.now() + max(30.0, 10.0 * self.clock.speedup)
        problems: dict[int, str] = {}
        fence = self.m.geofence_box()
        asked = self.clock.now()
        while self.clock.now() < deadline:
            if self.clock.now() - asked > 2.0:  # lost requests: ask the silent ones again
                asked = self.clock.now()
                for aid in found:
                    v = self.cache.vehicles.get(aid)
                    if v is not None and (v.pos_ned is None or v.origin is None or v.landed_state is None):
                        await self.vehicles[aid].request_streams(STREAMS_HZ, wait=False)
            problems = {}
            for aid in self.ids:
                v = self.cache.vehicles.get(aid)
                if v is None or v.heartbeat_t is None:
                    problems[aid] = "no heartbeat"
                elif v.pos_ned is None:
                    problems[aid] = "no position"
                elif v.origin is None:
                    problems[aid] = "no home / local origin"
                elif v.battery_pct is not None and v.battery_pct < 30:
                    problems[aid] = f"battery {v.battery_pct:.0f} %"
                else:
                    p = self.enu(aid)
                    # the floor gets a metre of slack: a vehicle on the ground reads z about 0
                    lo = [fence.min[0], fence.min[1], fence.min[2] - 1.0]
                    if p is None or not all(lo[k] <= p[k] <= fence.max[k] for k in range(3)):
                        problems[aid] = f"outside the geofence at {None if p is None else np.round(p, 1).tolist()}"
            if not problems:
                break
            await self.clock.sleep(0.5)
        ok = [aid for aid in self.ids if aid not in problems]
        need = self.opts.min_agents or len(self.ids)
        if problems:
            lines = [f"vehicle {aid}: {why}" for aid, why in sorted(problems.items())]
            if len(ok) < need:
                raise FlightError(["preflight checks failed:"] + lines)
            for line in lines:
                self.event("excluded", detail=line)
        return ok

    async def takeoff(self, ok: list[int]) -> list[int]:
        dim2 = self.m.controller.dimension == 2
        alt = self.m.altitude.target_m if dim2 else self.opts.takeoff_alt_m

        async def one(aid: int) -> int | None:
            veh = self.vehicles[aid]
            for attempt in range(20):  # retry mode + arm + take-off as a unit while estimators settle
                try:
                    if veh.is_ardupilot:
                        await veh.set_mode("GUIDED")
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
            elif new is VState.FAILSAFE and self.active[k] and m.requested == "control":
                # the autopilot (or a pilot) took it: it leaves the MBC set and is not fought
                self.active[k] = False
                self.streaming.discard(aid)
                v = self.cache.vehicles.get(aid)
                self.event("vehicle_failsafe", vehicle=aid, mode=v.mode if v else None,
                           system_status=v.system_status if v else None)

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
            })
        jr = None if self.j_now is None or not self.j_opt_n else self.j_now / self.j_opt_n
        return {"mission": self.m.display_name, "phase": self.phase, "t": round(now, 1), "iteration": self.iteration,
                "total": self.total, "j": self.j_now, "j_ratio": jr, "min_separation_m": self.min_sep_m,
                "active": int(self.active.sum()), "vehicles": rows, "events": self.events[-5:]}

    # -- the loop ----------------------------------------------------------------------------
    async def mbc(self, flying: list[int]) -> dict[str, Any]:
        """The closed loop. Keeps its history on ``self`` so a cancelled loop still has a record."""
        engine = self.engine = Engine(self.m)
        n = len(self.ids)
        iters = self.total
        period = self.m.timing.iteration_period_s
        self.active[:] = [aid in flying for aid in self.ids]
        self.j_opt_n = j_opt(engine.grid, int(self.active.sum())).value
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
            if not active.any():
                raise FlightError(["every vehicle was lost"])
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

    def result(self) -> dict[str, Any]:
        """The loop's record so far, closed with the positions measured now."""
        assert self.engine is not None
        last = self.history[-1] if self.history else np.array([a.start for a in self.agents], dtype=float)
        final = np.array([p if (p := self.enu(aid)) is not None else last[k] for k, aid in enumerate(self.ids)])
        if not self.jsonl.closed:
            self.jsonl.write(json.dumps({"kind": "final", "t": round(self.clock.now(), 3), "measured_enu": final.tolist(),
                                         "active": [self.ids[k] for k in np.flatnonzero(self.active)]}) + "\n")
        return {"history": np.array(self.history + [final]), "j": list(self.js), "engine": self.engine,
                "active": self.active.copy()}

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

    def summary(self, res: dict[str, Any], done: bool, wall_s: float) -> dict[str, Any]:
        self.update_states(self.clock.now())  # the last telemetry, not the last supervisor tick
        hist = res["history"]
        engine: Engine = res["engine"]
        jo = j_opt(engine.grid, int(res["active"].sum())).value
        jf, j_alt, _ = final_j(engine, hist[-1], res["active"])
        metrics = history_metrics(self.m, hist, list(res["j"]) + [jf + j_alt], jo)
        return {
            "mission": self.m.display_name, "variant": self.m.controller.variant, "dimension": self.m.controller.dimension,
            "agents": len(self.ids), "iterations": len(res["j"]), "seed": engine.seed, "dry_run": self.opts.dry_run,
            **metrics,
            "lloyd_converged_iteration_5pct": None,
            "wall_s": wall_s, "per_iteration_ms": None, "mission_s": round(self.clock.now(), 3),
            # dry runs: simulated seconds the clock stood still because the machine fell behind
            "sim_lost_s": round(self.sim.clock.lost_s, 3) if self.sim is not None else None,
            "end_action": self.final_action, "end_action_done": done, "landed_all": self.all_landed(),
            "lost": sorted(self.lost),
            "failsafe": sorted({e["vehicle"] for e in self.events if e["event"] == "vehicle_failsafe"}),
            "lagging": sorted({e["vehicle"] for e in self.events if e["event"] == "lagging"}),
            "controller_stalled": self.stalled.is_set(),
            "final_states": {str(aid): self.machines[aid].state.value for aid in self.ids},
            "events": self.events, "source": "telemetry",
        }

    async def close(self) -> None:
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
        if self.hub is not None:
            await self.hub.close()
        if self.sim is not None:
            await self.sim.stop()
        self.tlog.close()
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
    try:
        urls = await f.start_sim() if opts.dry_run else {a.id: a.url or "" for a in f.agents}
        missing = [aid for aid, u in urls.items() if not u]
        if missing:
            raise FlightError([f"agent {aid}: no connection url in the mission" for aid in missing])
        try:
            await f.open_links(urls)
        except LinkError as e:
            raise FlightError([str(e)]) from None
        f._tasks.append(asyncio.create_task(f.heartbeat(), name="gcs-heartbeat"))
        f._tasks.append(asyncio.create_task(f.stream(), name="setpoint-stream"))
        f._tasks.append(asyncio.create_task(f.supervise(), name="supervisor"))
        f.phase = "discovery"
        found = await f.discover()
        f.phase = "preflight"
        ok = await f.preflight(found)
        f.phase = "takeoff"
        flying = await f.takeoff(ok)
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
            if f.stop.is_set() or f.stalled.is_set() or res is None:
                why = "operator stop" if f.stop.is_set() else "controller stalled" if f.stalled.is_set() else "error"
                landed = await f.land_all(why, opts.stop_action or mission.stop_action)
            else:
                landed = await f.land_all("end of mission", mission.end_action)
            f.phase = "done"
        summary = f.summary(res, landed, time.monotonic() - t0)
        summary["stopped_by"] = f.stopped_by
        (f.dir / "summary.json").write_text(json.dumps(summary, indent=2, default=float) + "\n")
        return summary, f.dir
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.remove_signal_handler(sig)
        await f.close()
