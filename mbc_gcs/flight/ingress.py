"""The flight's links: open them, check everything that arrives before the flight sees it, and
pass vehicle traffic on to the watchers of ``--forward``.

:class:`Links` owns the codec, the sticky routing (:class:`~mbc_gcs.ingest.Bindings`), the
position gate, one :class:`~mbc_gcs.link.Link` per URL (several vehicles may share one), the
MAVSDK hub when an agent uses ``backend: mavsdk``, the forwarder, and the count of what was
dropped. What it admits goes into the telemetry cache (:attr:`Fleet.cache`) and to the vehicle
interface it concerns.
"""

from __future__ import annotations

import contextlib
import math
from collections import Counter
from typing import Any

import numpy as np

from ..ingest import CHECKS, Bindings, PositionGate
from ..link import Link, LinkError, MavCodec, UdpLink, create_link
from ..telemetry import VehicleTelemetry
from ..vehicle import MavlinkVehicle
from .context import FlightContext
from .options import GCS_COMPID, GCS_SYSID, FlightError
from .record import FlightRecorder

__all__ = ("Links",)


class Links:
    """Every link of a flight and the checks at its door."""

    def __init__(self, ctx: FlightContext, flog: FlightRecorder) -> None:
        self.fleet, self.clock, self.opts, self.say = ctx.fleet, ctx.clock, ctx.opts, ctx.say
        self.relayed = (ctx.opts.mode or ctx.mission.controller.mode) == "broadcast"
        """Broadcast mode: every frame goes through an agent (two more hops to each vehicle)."""
        self.flog = flog
        events = ctx.events
        self.bindings = Bindings(accept=frozenset(ctx.fleet.ids), gcs_sysid=GCS_SYSID,
                                 on_event=lambda kind, info: events(f"link_{kind}", **info))
        fence = ctx.mission.geofence_box()
        starts = ctx.fleet.starts()
        # a vehicle's local origin is near its start; nothing flies farther than the fence allows
        reach = float(np.linalg.norm(np.asarray(fence.max) - np.asarray(fence.min))) + float(np.abs(starts).max(initial=0.0))
        self.gate = PositionGate(envelope_m=reach + 1000.0)
        self.codec: MavCodec | None = None
        self.links: dict[str, Link] = {}
        self.hub: Any = None
        """The MAVSDK instance, when an agent uses ``backend: mavsdk``."""
        self.forwarder: Any = None
        self._ids = frozenset(ctx.fleet.ids)
        self.rejected: dict[str, Counter[str]] = {}
        """Frames dropped, per vehicle (or 'other' for ids outside the mission) and reason."""
        self.on_tunnel: Any = None
        """Called with every TUNNEL frame a vehicle's side sent (broadcast mode: the agents' reports)."""
        self.watcher_commands: dict[int, tuple[float, str]] = {}
        """Per vehicle: (mission time, watcher URL) of the last mode / land command a watcher sent it."""

    @property
    def gcs_sysid(self) -> int:
        return self.codec.sysid if self.codec else GCS_SYSID

    async def open(self, urls: dict[int, str]) -> None:
        """A link per URL, and each vehicle's interface on it."""
        codec = self.codec = MavCodec(GCS_SYSID, GCS_COMPID, self.opts.signing_key)
        backends = {a.id: a.backend for a in self.fleet.agents}
        for aid, url in urls.items():
            if backends.get(aid) == "mavsdk":
                await self._open_mavsdk(aid, url)
                continue
            if url not in self.links:
                link = create_link(url, codec, self._on_message, self.flog.tlog, self.bindings)
                if isinstance(link, UdpLink):  # a link the vehicles share reads for all of them
                    link.read_batch = 16 * sum(1 for u in urls.values() if u == url)
                link.screen = self._screen
                link.on_reject = self._on_reject
                if self.opts.forward:  # a call per received frame only when someone watches
                    link.on_raw_admitted = self._forward_out
                await link.open()
                self.links[url] = link
                users = [a for a, u in urls.items() if u == url]
                self.say(f"link {url}: {link.describe()} (vehicle{'s' if len(users) > 1 else ''} "
                         f"{', '.join(map(str, users))})")
            tel = self.fleet.cache.vehicles.get(aid)
            self.fleet.link_of[aid] = self.links[url]
            self.fleet.vehicles[aid] = MavlinkVehicle(aid, self.links[url], tel, self.clock,  # type: ignore[arg-type]
                                                      command_timeout_s=0.15 if self.opts.dry_run and not self.relayed else 0.5)

    async def _open_mavsdk(self, aid: int, url: str) -> None:
        from ..mavsdk_backend import MavsdkHub, MavsdkVehicle

        if self.opts.signing_key is not None:
            raise FlightError([f"agent {aid}: the MAVSDK backend does not sign; use backend: mavlink with --signing-key"])
        if self.hub is None:
            self.hub = MavsdkHub(self.flog.tlog)
            await self.hub.open()
        await self.hub.add(url)
        tel = self.fleet.cache.vehicles.setdefault(aid, VehicleTelemetry(aid))
        self.fleet.vehicles[aid] = MavsdkVehicle(aid, self.hub, tel, self.clock, url)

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
        self.rejected.setdefault(str(sysid) if sysid in self._ids else "other", Counter())[reason] += 1
        self.flog.rejected(raw)

    def _on_message(self, msg: Any, now: float) -> None:
        if msg.get_type() == "TUNNEL":  # an agent's, not the autopilot's: it does not make the vehicle heard
            if self.on_tunnel is not None:
                self.on_tunnel(msg)
            return
        v = self.fleet.cache.feed(msg, self.clock.to_mission(now))
        if v is None:
            return
        veh = self.fleet.vehicles.get(v.sysid)
        if isinstance(veh, MavlinkVehicle):
            if veh.tel is None:
                veh.tel = v
            veh.on_message(msg)

    def rejected_summary(self) -> dict[str, dict[str, Any]]:
        """What was dropped: per vehicle and reason; 'other' for ids outside the mission;
        'link' for bytes that were no MAVLink frame (garbage, bad CRC, bad signature) and frames of
        message ids the common dialect does not define."""
        out: dict[str, dict[str, Any]] = {k: dict(sorted(c.items())) for k, c in sorted(self.rejected.items())}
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

    def rejected_count(self, key: str) -> int:
        """Frames dropped for a vehicle id (as a string) or 'other', as the dashboard and the web
        view show them: without those that came before the vehicle's first heartbeat (a vehicle
        streams before it is discovered; summary.json counts them as ``before_heartbeat``)."""
        return sum(n for why, n in self.rejected.get(key, {}).items() if why != "before_heartbeat")

    # -- the watchers ------------------------------------------------------------------------
    async def open_forwarding(self) -> None:
        """The watchers of ``--forward`` (QGroundControl, MAVProxy, a logger)."""
        if not self.opts.forward:
            return
        from ..forward import Forwarder

        fw = Forwarder(self.opts.forward, self._watcher_to_vehicle, set(self.fleet.ids), self.opts.forward_readonly, GCS_SYSID,
                       on_command=lambda sysid, url: self.watcher_commands.__setitem__(sysid, (self.clock.now(), url)))
        self.forwarder = fw
        for line in await fw.open():
            self.say(line)

    def _watcher_to_vehicle(self, raw: bytes, sysid: int | None) -> None:
        links = {id(lk): lk for aid, lk in self.fleet.link_of.items() if sysid is None or aid == sysid}
        for link in links.values():
            with contextlib.suppress(LinkError, OSError):
                link.send_raw(raw, sysid, log_it=True)

    def _forward_out(self, raw: bytes) -> None:
        if self.forwarder is not None:
            self.forwarder.from_vehicle(raw)

    def all_outputs(self) -> list[Any]:
        """Everything a ground-station heartbeat goes out on: the links, and MAVSDK's relays."""
        return list(self.links.values()) + (list(self.hub.relays.values()) if self.hub is not None else [])

    async def close(self) -> None:
        for veh in self.fleet.vehicles.values():
            with contextlib.suppress(Exception):
                await veh.close()
        for link in self.links.values():
            await link.close()
        if self.forwarder is not None:
            await self.forwarder.close()
        if self.hub is not None:
            await self.hub.close()
