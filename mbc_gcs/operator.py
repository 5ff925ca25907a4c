"""Operator commands from another terminal: land every vehicle, or kill (force-disarm) them.

``mbc-gcs land-all MISSION`` connects to every agent's URL, waits for its heartbeat, and commands
a landing in place (PX4: NAV_LAND; ArduPilot: LAND mode). ``mbc-gcs kill MISSION`` force-disarms
every vehicle (MAV_CMD_COMPONENT_ARM_DISARM with 21196: the motors stop and a flying vehicle
falls); the command line asks for confirmation unless ``--yes``. Each vehicle's outcome is
reported.

The links are opened alongside the flying ground station: that works where the vehicle answers
whoever talks to it (udpout URLs, ArduPilot's TCP port with several clients, a MAVLink router).
Where the flying process holds a listening port (udpin), use the vehicles' second port with
``--via``: PX4 SITL (and ``mbc-gcs sim``) send to 14550 as well, so ``--via udpin://0.0.0.0:14550``
reaches every vehicle there, told apart by system id. Vehicles are taken only from where their
autopilot's heartbeat came (sticky routing, :mod:`mbc_gcs.ingest`).
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from typing import Any

from .ingest import Bindings
from .link import GCS_COMPID, Link, LinkError, MavCodec, create_link
from .mission import Mission
from .protocol import GCS_HEARTBEAT, mavlink
from .telemetry import TelemetryCache
from .vehicle import Clock, CommandError, MavlinkVehicle

__all__ = ("command_all", "setup_signing")


async def command_all(mission: Mission, action: str, timeout_s: float = 10.0, signing_key: bytes | None = None,
                      via: str | None = None) -> dict[int, str]:
    """Land (``action='land'``) or kill (``'kill'``) every agent of a mission (through ``via``
    instead of each agent's URL when given).

    Returns:
        For each agent id, what happened ('landing', 'killed', 'no heartbeat', the refusal).
    """
    if action not in ("land", "kill"):
        raise ValueError(f"unknown action {action!r}")
    clock = Clock(1.0)
    cache = TelemetryCache(gcs_sysid=255)
    codec = MavCodec(255, GCS_COMPID, signing_key)
    bindings = Bindings(accept=frozenset(a.id for a in mission.agent_list()))
    links: dict[str, Link] = {}
    vehicles: dict[int, MavlinkVehicle] = {}

    def on_message(msg: Any, now: float) -> None:
        v = cache.feed(msg, clock.to_mission(now))
        if v is not None and v.sysid in vehicles:
            vehicles[v.sysid].tel = v
            vehicles[v.sysid].on_message(msg)

    out: dict[int, str] = {}
    try:
        for a in mission.agent_list():
            url = via or a.url
            if not url:
                out[a.id] = "no connection url"
                continue
            if url not in links:
                link = create_link(url, codec, on_message, bindings=bindings)
                try:
                    await link.open()
                except LinkError as e:
                    out[a.id] = str(e)
                    continue
                links[url] = link
            vehicles[a.id] = MavlinkVehicle(a.id, links[url], None, clock)  # type: ignore[arg-type]
        hb = GCS_HEARTBEAT
        for link in links.values():
            with contextlib.suppress(LinkError, OSError):
                link.send(hb)
        deadline = clock.now() + timeout_s
        while clock.now() < deadline and not all(cache.vehicles.get(i) is not None for i in vehicles):
            for link in links.values():
                with contextlib.suppress(LinkError, OSError):
                    link.send(hb)
            await asyncio.sleep(0.2)

        async def one(aid: int) -> None:
            veh = vehicles[aid]
            if veh.tel is None:
                out[aid] = "no heartbeat"
                return
            try:
                if action == "kill":
                    await veh.disarm(force=True)
                    out[aid] = "killed"
                else:
                    await veh.land()
                    out[aid] = "landing"
            except CommandError as e:
                out[aid] = f"refused: {e}"

        await asyncio.gather(*(one(aid) for aid in vehicles))
    finally:
        for link in links.values():
            with contextlib.suppress(Exception):
                await link.close()
    return dict(sorted(out.items()))


async def setup_signing(mission: Mission, key: bytes, timeout_s: float = 10.0) -> dict[int, str]:
    """Provision a MAVLink 2 signing key on every agent (SETUP_SIGNING, sent unsigned: do this
    over a link you trust), then check that each vehicle now signs with it.

    Returns:
        For each agent id: 'signing on', 'no heartbeat', or why it could not be confirmed.
    """
    if len(key) != 32:
        raise ValueError("a MAVLink 2 signing key has 32 bytes")
    stamp = int((time.time() - 1420070400) * 1e5)  # 10 us units since 2015-01-01
    out: dict[int, str] = {}
    agents = [a for a in mission.agent_list() if a.url]
    url_of = {a.id: a.url for a in agents if a.url}
    for a in mission.agent_list():
        if not a.url:
            out[a.id] = "no connection url"
    hb = GCS_HEARTBEAT

    async def session(codec: MavCodec, until_s: float, send: Any) -> set[int]:
        """Open every URL with ``codec``, heartbeat, call ``send(link, agent)`` once per agent
        heard, and return the ids heard within ``until_s``."""
        heard: set[int] = set()
        done: set[int] = set()
        links: dict[str, Link] = {}

        def on_message(msg: Any, now: float) -> None:
            if msg.get_type() == "HEARTBEAT" and msg.type != mavlink.MAV_TYPE_GCS:
                heard.add(msg.get_srcSystem())

        try:
            for a in agents:
                url = url_of[a.id]
                if url not in links:
                    link = create_link(url, codec, on_message)
                    try:
                        await link.open()
                    except LinkError as e:
                        out.setdefault(a.id, str(e))
                        continue
                    links[url] = link
            end = time.monotonic() + until_s
            while time.monotonic() < end and not all(a.id in heard and a.id in done for a in agents if url_of[a.id] in links):
                for link in links.values():
                    with contextlib.suppress(LinkError, OSError):
                        link.send(hb)
                for a in agents:
                    if a.id in heard and a.id not in done and url_of[a.id] in links:
                        send(links[url_of[a.id]], a)
                        done.add(a.id)
                await asyncio.sleep(0.2)
        finally:
            for link in links.values():
                with contextlib.suppress(Exception):
                    await link.close()
        return heard

    def provision(link: Link, a: Any) -> None:
        for _ in range(3):  # no acknowledgement exists for SETUP_SIGNING: send it a few times
            link.send(("setup_signing", {"target_system": a.id, "target_component": mavlink.MAV_COMP_ID_AUTOPILOT1, "secret_key": key,
                                         "initial_timestamp": stamp}), sysid=a.id)

    seen = await session(MavCodec(255, GCS_COMPID), timeout_s, provision)
    await asyncio.sleep(0.5)
    # a signing codec drops every unsigned packet: a heartbeat heard now was signed with our key
    signed = await session(MavCodec(255, GCS_COMPID, key), timeout_s, lambda link, a: None)
    for a in agents:
        if a.id in out:
            continue
        if a.id not in seen:
            out[a.id] = "no heartbeat"
        elif a.id in signed:
            out[a.id] = "signing on"
        else:
            out[a.id] = "sent, but no signed heartbeat came back (not provisioned, or another key was set)"
    return dict(sorted(out.items()))
