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


def framing_cases(key: bytes | None) -> list[bytes]:
    """Datagrams for checking a parser's framing: good, corrupt, signed with ``key`` (or not),
    forged, unknown, cut and concatenated MAVLink frames, datagrams of several such frames, and
    random bytes (seeded: the same cases every run)."""
    import random
    import time

    from pymavlink.dialects.v20 import common as mavlink

    def sender(signing: bytes | None, sysid: int = 3) -> Any:
        mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
        if signing is not None:
            mav.signing.secret_key = signing
            mav.signing.sign_outgoing = True
            mav.signing.timestamp = int((time.time() - 1420070400) * 1e5)  # MAVLink's signing epoch, now
        return mav

    good, other = sender(key), sender(None if key else bytes(32), sysid=4)
    frames = [
        bytes(good.heartbeat_encode(2, 12, 157, 0, 4).pack(good)),
        bytes(good.local_position_ned_encode(1234, 1.5, -2.0, -30.0, 0.1, 0.0, 0.3).pack(good)),
        bytes(good.command_ack_encode(400, 0).pack(good)),  # trailing zeros cut off the payload
        bytes(other.local_position_ned_encode(1, 2.0, 3.0, 4.0, 0, 0, 0).pack(other)),  # the other signing state
    ]
    rng = random.Random(7)
    cases = list(frames)
    for f in frames:
        bad = bytearray(f)
        bad[-3] ^= 0x40  # the CRC (or, signed, the signature) no longer matches
        cases += [bytes(bad), f[:-1], f + f, b"\x00\x01" + f]
        unknown = bytearray(f)
        unknown[7] = 0x7F  # an id the dialect does not define
        cases.append(bytes(unknown))
    pool = cases[:]
    cases += [b"".join(rng.choice(pool) for _ in range(rng.randint(2, 6))) for _ in range(300)]  # datagrams of several
    cases += [bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 40))) for _ in range(200)]
    cases += [b"\xfd" + bytes(rng.getrandbits(8) for _ in range(rng.randint(10, 60))) for _ in range(200)]
    return cases
