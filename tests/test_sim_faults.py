"""Fault injection through the real server: link drop, vehicle failure, packet loss, latency."""

from __future__ import annotations

import asyncio
import time

from sim.autopilot import VehicleConfig
from sim.codec import Codec
from sim.fleet import FleetConfig
from sim.server import Faults, FleetServer


class Client(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.codec = Codec(250, 190)
        self.log: list[tuple[float, int, str]] = []
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        for m in self.codec.decode(data, datagram=True):
            self.log.append((time.monotonic(), m.get_srcSystem(), m.get_type()))


async def test_link_drop_failure_loss_and_latency() -> None:
    vehicles = [VehicleConfig(sysid=i + 1, ekf_delay_s=0.0) for i in range(4)]
    faults = {0: Faults(link_drop_at=2.0), 1: Faults(failure_at=2.0), 2: Faults(packet_loss=0.5), 3: Faults(latency_s=0.2)}
    srv = FleetServer(FleetConfig(vehicles), speedup=4.0, faults=faults)
    await srv.start()
    loop = asyncio.get_running_loop()
    transport, client = await loop.create_datagram_endpoint(Client, local_addr=("127.0.0.1", 0))
    try:
        hb = client.codec.encode(("heartbeat", dict(type=6, autopilot=8, base_mode=0, custom_mode=0, system_status=4)))
        t_start = time.monotonic()
        for port in srv.ports:
            transport.sendto(hb, ("127.0.0.1", port))
        await asyncio.sleep(1.5)  # 6 s simulated
        t_fault = t_start + srv.clock.wall(2.0)
        t_end = time.monotonic()

        def count(sysid: int, t0: float, t1: float) -> int:
            return sum(1 for t, s, k in client.log if s == sysid and k == "LOCAL_POSITION_NED" and t0 <= t < t1)

        before = t_fault - 0.1
        after = t_fault + 0.1
        for sysid in (1, 2):
            assert count(sysid, t_start, before) > 50
            assert count(sysid, after + 0.05, t_end) == 0  # silent after the drop / the failure
        assert srv.fleet.autopilots[1].failed and not srv.fleet.motors[1]
        n_lossy = count(3, t_start + 0.3, t_end)
        n_clean = count(4, t_start + 0.3, t_end)
        assert 0.3 * n_clean < n_lossy < 0.7 * n_clean
        first_delayed = min(t for t, s, k in client.log if s == 4)
        first_prompt = min(t for t, s, k in client.log if s == 3)
        assert first_delayed - t_start >= 0.2 - 0.02
        assert first_prompt - t_start < 0.2
    finally:
        transport.close()
        await srv.stop()


async def test_a_blocked_event_loop_stops_the_clock_instead_of_jumping() -> None:
    """At 25x a 0.2 s wall stall is 5 simulated seconds: the clock stands still for it (the
    vehicles do not live 5 s in the past), and a ground-station clock that follows it too."""
    from mbc_gcs.vehicle import Clock

    srv = FleetServer(FleetConfig([VehicleConfig(sysid=1, ekf_delay_s=0.0)]), speedup=25.0)
    await srv.start()
    gcs = Clock(25.0, follow=srv.clock)
    try:
        await asyncio.sleep(0.2)
        assert srv.clock.lost_s < 1.0  # an idle loop keeps up
        lost0, sim0, gcs0 = srv.clock.lost_s, srv.fleet.t, gcs.now()
        time.sleep(0.2)  # the whole process stalls (a busy machine, a blocking call)
        await asyncio.sleep(0.05)
        assert srv.clock.lost_s - lost0 >= 4.0  # most of the 5 s stall was not simulated
        assert srv.fleet.t - sim0 < 2.5  # 0.05 s wall = 1.25 s, plus the lag allowed
        assert abs(gcs.now() - srv.clock.now()) < 1e-3  # the follower shares it
        assert gcs.now() - gcs0 < 2.5
        t0 = gcs.now()
        task = asyncio.ensure_future(gcs.sleep(2.5))  # 0.1 s wall, unless the clock stands still
        await asyncio.sleep(0.02)
        time.sleep(0.1)
        await task
        assert gcs.now() - t0 >= 2.5  # it slept 2.5 mission seconds all the same
    finally:
        await srv.stop()
