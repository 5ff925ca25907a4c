"""Helpers for simulator tests: a fleet server on a background thread (for blocking clients)."""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from sim.autopilots import VehicleConfig
from sim.fleet import FleetConfig
from sim.server import FleetServer


@contextmanager
def sim_in_thread(vehicles: list[VehicleConfig], **kw: Any) -> Iterator[FleetServer]:
    """Run a FleetServer (ephemeral ports) on its own event loop in a thread; stop it after."""
    loop = asyncio.new_event_loop()
    srv = FleetServer(FleetConfig(vehicles), **kw)
    ready = threading.Event()
    stop = asyncio.Event()
    errors: list[BaseException] = []

    async def main() -> None:
        try:
            await srv.start()
        except BaseException as e:  # noqa: BLE001
            errors.append(e)
            ready.set()
            return
        ready.set()
        await stop.wait()
        await srv.stop()

    th = threading.Thread(target=lambda: loop.run_until_complete(main()), daemon=True)
    th.start()
    ready.wait(10)
    if errors:
        raise errors[0]
    try:
        yield srv
    finally:
        loop.call_soon_threadsafe(stop.set)
        th.join(10)
        loop.close()
