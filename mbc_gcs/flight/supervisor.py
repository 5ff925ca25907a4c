"""The supervisor: a state machine per vehicle, the controller's watchdog, and who took a vehicle.

Every 0.2 mission seconds :class:`Supervisor` steps each vehicle's
:class:`~mbc_gcs.states.VehicleStateMachine` from the telemetry cache and acts on what changed: a
lost vehicle leaves the stream and the MBC set; a vehicle the autopilot or a pilot took out of
the control mode (a failsafe, land-all, QGroundControl, the RC, a kill) leaves the MBC set and
is not fought; an origin change resets the position gate. It also trips :attr:`stalled` when the
armed watchdog times out, and feeds the dashboard about 4 times a wall second.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable
from typing import Any

from ..ingest import PositionGate
from ..states import LANDING_MODES, TROUBLE_STATES, VehicleStateMachine, VState, Watchdog
from .context import FlightContext
from .options import LOST_AFTER_S

__all__ = ("Supervisor",)


class Supervisor:
    """The vehicles' states and the controller's health."""

    def __init__(self, ctx: FlightContext, gate: PositionGate, watcher_commands: dict[int, tuple[float, str]]) -> None:
        self.fleet, self.targets, self.events, self.clock = ctx.fleet, ctx.targets, ctx.events, ctx.clock
        self.gate = gate
        self.watcher_commands = watcher_commands
        clock, fleet = ctx.clock, ctx.fleet
        # a silence of LOST_AFTER_S mission seconds, and at least a wall second: at a dry run's
        # speed-up a pause of the process (a garbage collection) is many mission seconds
        self.lost_after_s = max(LOST_AFTER_S, clock.speedup)
        self.machines = {aid: VehicleStateMachine(aid, self.lost_after_s) for aid in fleet.ids}
        # three iteration periods, and at least a wall second: a sped-up dry run turns the event
        # loop's wall-time jitter into long mission-time gaps
        self.watchdog = Watchdog(max(3.0 * ctx.mission.timing.iteration_period_s, clock.speedup))
        self.stalled = asyncio.Event()
        """Set when the armed watchdog times out."""
        self.left_control: dict[int, str] = {}
        """Vehicles that left the control mode during the MBC phase, and who took them."""
        self._origins_seen: dict[int, int] = {}

    async def run(self, iteration: Callable[[], int], monitor: Callable[[dict[str, Any]], Any] | None,
                  status: Callable[[], dict[str, Any]]) -> None:
        """Every 0.2 mission s: the state machines, the watchdog; ``monitor(status())`` ~4 times a wall s."""
        shown = -math.inf
        while True:
            now = self.clock.now()
            self.update(now)
            if not self.watchdog.healthy(now) and not self.stalled.is_set():
                self.events("controller_stalled", silent_s=round(now - self.watchdog.last_beat, 1), iteration=iteration())
                self.stalled.set()
            if monitor is not None and time.monotonic() - shown >= 0.25:
                shown = time.monotonic()
                monitor(status())
            await self.clock.sleep(0.2)

    def update(self, now: float) -> None:
        """One step of every vehicle's state machine from the telemetry cache, with its events."""
        fleet = self.fleet
        for k, aid in enumerate(fleet.ids):
            m = self.machines[aid]
            tr = m.update(fleet.cache.vehicles.get(aid), now)
            if tr is None:
                continue
            old, new = tr
            self.events("state", vehicle=aid, old=old.value, new=new.value)
            if new is VState.LOST:
                fleet.lost.add(aid)
                self.targets.stop(aid)
                v = fleet.cache.vehicles.get(aid)
                self.events("vehicle_lost", vehicle=aid, silent_s=round(v.age(now), 1) if v else None)
            elif new in (VState.FAILSAFE, VState.LANDED) and fleet.active[k] and m.requested == "control":
                # the autopilot (or a pilot) took it, or it was disarmed (kill): it leaves the MBC
                # set and is not fought
                fleet.active[k] = False
                self.targets.stop(aid)
                v = fleet.cache.vehicles.get(aid)
                by = self.who_took(aid, now) if new is VState.FAILSAFE else "operator (disarmed: kill)"
                self.left_control[aid] = by
                if by == "autopilot":
                    self.events("vehicle_failsafe", vehicle=aid, mode=v.mode if v else None,
                                system_status=v.system_status if v else None)
                else:
                    self.events("vehicle_taken_by_operator", vehicle=aid, mode=v.mode if v else None, by=by)
        for aid in fleet.ids:
            v = fleet.cache.vehicles.get(aid)
            if v is not None and len(v.origin_changes) != self._origins_seen.get(aid, 0):
                # positions are never mixed across an origin change: the gate starts afresh
                self._origins_seen[aid] = len(v.origin_changes)
                t, old_o, new_o, moved = v.origin_changes[-1]
                self.gate.forget(aid)
                self.events("origin_changed", vehicle=aid, moved_m=round(moved, 2), source=v.origin_source,
                            lat_deg=round(new_o.lat_deg, 7), lon_deg=round(new_o.lon_deg, 7), alt_m=round(new_o.alt_m, 2))

    def who_took(self, aid: int, now: float) -> str:
        """Who switched a vehicle out of the control mode: a watcher (its command came through
        our forwarding), an operator (a landing mode the autopilot gave no failsafe reason for:
        land-all, QGC on its own link, the RC), or the autopilot (a failsafe)."""
        v = self.fleet.cache.vehicles.get(aid)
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

    def final_states(self) -> dict[str, str]:
        return {str(aid): self.machines[aid].state.value for aid in self.fleet.ids}
