"""The two streams that keep vehicles under control, behind the controller's watchdog.

- :func:`heartbeat`: the ground station's 1 Hz HEARTBEAT on every link (and through MAVSDK's
  relays: MAVSDK's own heartbeat is a wall-clock second and does not stop when our controller
  does).
- :func:`setpoints`: every streamed vehicle's latest target at ``setpoint_rate_hz``, on an
  absolute schedule (:meth:`~mbc_gcs.vehicle.Clock.every`: no drift; after a stall it
  resynchronises instead of bursting).

Both go quiet while the watchdog says the controller stalled: the vehicles' own failsafes (data
link, offboard loss) then act, as they would if the ground station died.
"""

from __future__ import annotations

import contextlib
import gc
from collections.abc import Callable
from typing import Any

from ..link import LinkError
from ..protocol import GCS_HEARTBEAT
from ..states import Watchdog
from ..vehicle import Clock
from .context import Fleet, Targets

__all__ = ("heartbeat", "setpoints")


async def heartbeat(outputs: Callable[[], list[Any]], watchdog: Watchdog, clock: Clock) -> None:
    """Send the GCS heartbeat on ``outputs()`` every mission second while the controller beats."""
    while True:
        if watchdog.healthy(clock.now()):
            for out in outputs():
                with contextlib.suppress(LinkError, OSError):
                    out.send(GCS_HEARTBEAT)
        await clock.sleep(1.0)


async def setpoints(fleet: Fleet, targets: Targets, watchdog: Watchdog, clock: Clock, rate_hz: float) -> None:
    """Stream ``targets`` to their vehicles at ``rate_hz`` while the controller beats.

    While it streams, what the process held when it began (modules, the mission, the links, the
    engine) is out of the garbage collector's way (:func:`gc.freeze`): a full collection over it
    took 23-68 ms at 250 vehicles, in the event loop, and each one cost every vehicle a
    set-point deadline. The stream's end gives it back to the collector."""
    gc.freeze()
    try:
        await _stream(fleet, targets, watchdog, clock, rate_hz)
    finally:
        gc.unfreeze()


async def _stream(fleet: Fleet, targets: Targets, watchdog: Watchdog, clock: Clock, rate_hz: float) -> None:
    async for now in clock.every(1.0 / rate_hz):
        if watchdog.healthy(now):
            with contextlib.ExitStack() as batch:  # a link several vehicles share sends one datagram per tick
                for link in {id(lk): lk for lk in fleet.link_of.values()}.values():
                    batch.enter_context(link.batch())
                for aid in list(targets.streaming):
                    sp = targets.setpoint(aid, now)
                    if sp is not None and aid not in fleet.lost:
                        with contextlib.suppress(LinkError, OSError, ValueError):
                            if sp[1] is None:
                                fleet.vehicles[aid].send_position_ned(*sp[0])
                            else:
                                fleet.vehicles[aid].send_position_ned(*sp[0], velocity_ned=sp[1])
