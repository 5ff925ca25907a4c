"""Operator commands from another terminal: land every vehicle, or kill (force-disarm) them.

``mbc-gcs land-all MISSION`` connects to every agent's URL, waits for its heartbeat, and commands
a landing in place (PX4: NAV_LAND; ArduPilot: LAND mode). ``mbc-gcs kill MISSION`` force-disarms
every vehicle (MAV_CMD_COMPONENT_ARM_DISARM with 21196: the motors stop and a flying vehicle
falls); the command line asks for confirmation unless ``--yes``. Each vehicle's outcome is
reported.

The links are opened alongside the flying ground station: that works where the vehicle answers
whoever talks to it (udpout URLs, ArduPilot's TCP port with several clients, a MAVLink router);
where the flying process holds a listening port (udpin), run this through a router.
"""

from __future__ import annotations

import asyncio
import contextlib
from typing import Any

from .link import Link, LinkError, MavCodec, create_link
from .mission import Mission
from .telemetry import TelemetryCache
from .vehicle import Clock, CommandError, MavlinkVehicle

__all__ = ("command_all",)


async def command_all(mission: Mission, action: str, timeout_s: float = 10.0, signing_key: bytes | None = None) -> dict[int, str]:
    """Land (``action='land'``) or kill (``'kill'``) every agent of a mission.

    Returns:
        For each agent id, what happened ('landing', 'killed', 'no heartbeat', the refusal).
    """
    if action not in ("land", "kill"):
        raise ValueError(f"unknown action {action!r}")
    clock = Clock(1.0)
    cache = TelemetryCache(gcs_sysid=255)
    codec = MavCodec(255, 190, signing_key)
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
            if not a.url:
                out[a.id] = "no connection url"
                continue
            if a.url not in links:
                link = create_link(a.url, codec, on_message)
                try:
                    await link.open()
                except LinkError as e:
                    out[a.id] = str(e)
                    continue
                links[a.url] = link
            vehicles[a.id] = MavlinkVehicle(a.id, links[a.url], None, clock)  # type: ignore[arg-type]
        hb = ("heartbeat", {"type": 6, "autopilot": 8, "base_mode": 0, "custom_mode": 0, "system_status": 4})
        for link in links.values():
            link.send(hb)
        deadline = clock.now() + timeout_s
        while clock.now() < deadline and not all(cache.vehicles.get(i) is not None for i in vehicles):
            for link in links.values():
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
