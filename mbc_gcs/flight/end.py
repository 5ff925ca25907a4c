"""The end action: land in place, return to launch, or hold, for every vehicle still reachable.

A vehicle already landing (a pilot, land-all, its own failsafe) or on the ground is supervised,
not overridden. Each vehicle brakes at its current position while its command is sent; its
set-point stream stops once the command was taken (or given up on: its offboard-loss failsafe
then acts).
"""

from __future__ import annotations

import asyncio

from ..link import LinkError
from ..states import LANDING_MODES
from ..vehicle import CommandError
from .context import FlightContext
from .supervisor import Supervisor

__all__ = ("end_flight",)

HOLD_MODES = ("HOLD", "BRAKE", "LOITER")
LAND_WAIT_S = 600.0
"""How long the landing is watched before the flight gives up waiting [mission s]."""


async def end_flight(ctx: FlightContext, supervisor: Supervisor, reason: str, action: str) -> bool:
    """End the flight: ``land`` in place, ``rtl`` (return and land) or ``hold``.

    Returns whether every reachable vehicle is on the ground and disarmed (for ``hold``:
    whether every one is holding).
    """
    fleet, targets, events, clock, outcome = ctx.fleet, ctx.targets, ctx.events, ctx.clock, ctx.outcome
    events("end_action", action=action, reason=reason)
    outcome.final_action = action
    outcome.phase = "landing" if action != "hold" else "holding"
    supervisor.watchdog.disarm()
    todo = fleet.reachable()
    for aid in todo:
        supervisor.machines[aid].request(action)
        p = fleet.enu(aid)
        if aid in targets.streaming and p is not None:
            targets.hold(aid, fleet.ned(aid, p))  # brake: hold where it is until the command is taken

    async def one(aid: int) -> None:
        veh = fleet.vehicles[aid]
        v = fleet.cache.vehicles.get(aid)
        if action != "hold" and v is not None and (v.mode in LANDING_MODES or fleet.on_ground(aid)):
            # already landing (a pilot, land-all, its failsafe) or down: supervised, not overridden
            targets.stop(aid)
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
                        events("end_action_failed", vehicle=aid, action=action, reason=str(e))
                    else:
                        await clock.sleep(0.5)
        finally:
            # the set-points stop once the vehicle took the command (or gave up: its
            # offboard-loss failsafe then acts)
            targets.stop(aid)

    await asyncio.gather(*(one(a) for a in todo))
    if action == "hold":
        return all((v := fleet.cache.vehicles.get(a)) is not None and v.mode in HOLD_MODES for a in todo)
    deadline = clock.now() + LAND_WAIT_S
    while clock.now() < deadline:
        if all(fleet.on_ground(a) for a in todo):
            return True
        await clock.sleep(0.5)
    return False
