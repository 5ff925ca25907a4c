"""Fault injection through the real server: link drop, vehicle failure, packet loss, latency."""

from __future__ import annotations

import asyncio
import contextlib
import time
from typing import Any

from sim.autopilots import VehicleConfig
from sim.codec import Codec
from sim.fleet import FleetConfig
from sim.server import Faults, FleetServer


class Client(asyncio.DatagramProtocol):
    def __init__(self, sim_clock: Any = None) -> None:
        self.codec = Codec(250, 190)
        self.log: list[tuple[float, int, str]] = []
        """(wall time, sysid, type) of every message received."""
        self.sim_log: list[tuple[float, int, str]] = []
        """The same with the simulator's time (in-process tests)."""
        self.transport: asyncio.DatagramTransport | None = None
        self.sim_clock = sim_clock

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        for m in self.codec.decode(data, datagram=True):
            self.log.append((time.monotonic(), m.get_srcSystem(), m.get_type()))
            if self.sim_clock is not None:
                self.sim_log.append((self.sim_clock.now(), m.get_srcSystem(), m.get_type()))


async def test_link_drop_failure_loss_and_latency() -> None:
    vehicles = [VehicleConfig(sysid=i + 1, ekf_delay_s=0.0) for i in range(4)]
    faults = {0: Faults(link_drop_at=2.0), 1: Faults(failure_at=2.0), 2: Faults(packet_loss=0.5), 3: Faults(latency_s=0.2)}
    srv = FleetServer(FleetConfig(vehicles), speedup=4.0, faults=faults)
    await srv.start()
    loop = asyncio.get_running_loop()
    transport, client = await loop.create_datagram_endpoint(lambda: Client(srv.clock), local_addr=("127.0.0.1", 0))

    async def heartbeats() -> None:  # 4 Hz (simulated), as a ground station would, lost ones too
        while True:
            for port in srv.ports:
                transport.sendto(hb, ("127.0.0.1", port))
            await asyncio.sleep(srv.clock.wall(0.25))

    beat = None
    try:
        hb = client.codec.encode(("heartbeat", dict(type=6, autopilot=8, base_mode=0, custom_mode=0, system_status=4)))
        t_start = time.monotonic()
        beat = asyncio.create_task(heartbeats())
        while srv.clock.now() < 6.0:  # 1.5 s of wall time, longer on a busy machine
            await asyncio.sleep(0.05)
        sim_end = srv.clock.now()

        def count(sysid: int, t0: float, t1: float) -> int:  # simulated seconds
            return sum(1 for t, s, k in client.sim_log if s == sysid and k == "LOCAL_POSITION_NED" and t0 <= t < t1)

        for sysid in (1, 2):  # the faults come at 2.0 simulated seconds
            assert count(sysid, 0.0, 1.6) > 50
            assert count(sysid, 2.6, sim_end) == 0  # silent after the drop / the failure
        assert srv.fleet.autopilots[1].failed and not srv.fleet.motors[1]
        n_lossy = count(3, 1.2, sim_end)
        n_clean = count(4, 1.2, sim_end)
        assert 0.3 * n_clean < n_lossy < 0.7 * n_clean
        first_delayed = min(t for t, s, k in client.log if s == 4)
        first_prompt = min(t for t, s, k in client.log if s == 1)
        assert first_delayed - t_start >= 0.2 - 0.02  # latency is wall time
        assert first_prompt - t_start < 0.2
    finally:
        if beat is not None:
            beat.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await beat
        transport.close()
        await srv.stop()


async def test_a_blocked_event_loop_stops_the_clock_instead_of_jumping() -> None:
    """At 25x a 0.2 s wall stall is 5 simulated seconds: the clock stands still for it (the
    vehicles do not live 5 s in the past), never goes back, and a ground-station clock that
    follows it reads the same, even when it reads first after the stall."""
    from mbc_gcs.vehicle import Clock

    srv = FleetServer(FleetConfig([VehicleConfig(sysid=1, ekf_delay_s=0.0)]), speedup=25.0)
    await srv.start()
    gcs = Clock(25.0, follow=srv.clock)
    try:
        await asyncio.sleep(0.2)
        t_a = gcs.now()
        await asyncio.sleep(0.2)
        assert gcs.now() - t_a > 0.5  # the clock runs (5 s in 0.2 s at 25x when nothing is lost)
        lost0, sim0, gcs0 = srv.clock.lost_s, srv.fleet.t, gcs.now()
        time.sleep(0.2)  # the whole process stalls (a busy machine, a blocking call)
        after = gcs.now()  # the ground station reads before the simulator has run again
        assert gcs0 <= after <= srv.fleet.t + srv.max_lag_s + 1e-9 and after - gcs0 < 0.2
        await asyncio.sleep(0.05)
        assert srv.clock.lost_s - lost0 >= 4.5  # the stall was not simulated
        assert 0.0 < srv.fleet.t - sim0 < 2.0  # 0.05 s wall = 1.25 s simulated since, or less
        readings = [gcs.now()]
        t0 = gcs.now()
        task = asyncio.ensure_future(gcs.sleep(2.5))  # 0.1 s wall, unless the clock stands still
        await asyncio.sleep(0.02)
        time.sleep(0.1)
        readings.append(gcs.now())
        await task
        readings.append(gcs.now())
        assert gcs.now() - t0 >= 2.5  # it slept 2.5 mission seconds all the same
        assert readings == sorted(readings)
    finally:
        await srv.stop()
