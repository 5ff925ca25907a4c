"""The vehicle contract: the same steps against both backends and both simulator personalities
where they apply (MAVSDK flies PX4 only), over real UDP on 127.0.0.1.

connect, health, arm, take-off, offboard / guided entry, set-point tracking, land; and link loss.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import AsyncIterator
from typing import Any

import pytest

from mbc_gcs.link import MavCodec, create_link
from mbc_gcs.states import VehicleStateMachine, VState
from mbc_gcs.telemetry import TelemetryCache, VehicleTelemetry
from mbc_gcs.vehicle import Clock, MavlinkVehicle
from sim.autopilots import VehicleConfig
from sim.fleet import FleetConfig
from sim.server import Faults, FleetServer

SPEEDUP = 4.0
STREAMS = {32: 20.0, 33: 5.0, 242: 1.0, 245: 2.0, 49: 1.0}
CASES = [("mavlink", "px4"), ("mavlink", "ardupilot"), ("mavsdk", "px4")]


class Harness:
    """One simulated vehicle and one backend connected to it, the way the flight connects."""

    def __init__(self, backend: str, autopilot: str, faults: dict[int, Faults] | None = None) -> None:
        self.backend, self.autopilot = backend, autopilot
        self.srv = FleetServer(FleetConfig([VehicleConfig(sysid=7, autopilot=autopilot, ekf_delay_s=1.0)]),
                               layout="udp-server", speedup=SPEEDUP, faults=faults or {})
        self.cache = TelemetryCache(255)
        self.tasks: list[asyncio.Task[None]] = []
        self.link: Any = None
        self.hub: Any = None
        self.vehicle: Any = None

    async def __aenter__(self) -> Harness:
        await self.srv.start()
        self.clock = Clock(SPEEDUP, follow=self.srv.clock)
        url = f"udpout://127.0.0.1:{self.srv.ports[0]}"
        if self.backend == "mavlink":
            def on_message(msg: Any, now: float) -> None:
                v = self.cache.feed(msg, self.clock.to_mission(now))
                if v is not None and self.vehicle is not None:
                    self.vehicle.on_message(msg)

            self.link = create_link(url, MavCodec(255, 190), on_message)
            await self.link.open()
            self.cache.vehicles[7] = VehicleTelemetry(7)
            self.vehicle = MavlinkVehicle(7, self.link, self.cache.vehicles[7], self.clock, command_timeout_s=0.3)

            async def heartbeat() -> None:
                hb = ("heartbeat", {"type": 6, "autopilot": 8, "base_mode": 0, "custom_mode": 0, "system_status": 4})
                while True:
                    self.link.send(hb)
                    await self.clock.sleep(1.0)

            self.tasks.append(asyncio.create_task(heartbeat()))
        else:
            from mbc_gcs.mavsdk_backend import MavsdkHub, MavsdkVehicle

            self.hub = MavsdkHub()
            await self.hub.open()
            await self.hub.add(url)
            self.cache.vehicles[7] = VehicleTelemetry(7)
            self.vehicle = MavsdkVehicle(7, self.hub, self.cache.vehicles[7], self.clock, url)
        return self

    async def __aexit__(self, *exc: Any) -> None:
        for t in self.tasks:
            t.cancel()
        await asyncio.gather(*self.tasks, return_exceptions=True)
        if self.vehicle is not None:
            await self.vehicle.close()
        if self.link is not None:
            await self.link.close()
        if self.hub is not None:
            await self.hub.close()
        await self.srv.stop()

    @property
    def tel(self) -> VehicleTelemetry:
        return self.cache.vehicles[7]

    async def until(self, what: str, pred: Any, mission_s: float) -> None:
        end = self.clock.now() + mission_s
        while self.clock.now() < end:
            if pred():
                return
            await self.clock.sleep(0.1)
        raise AssertionError(f"{self.backend}/{self.autopilot}: {what} not within {mission_s} s "
                             f"(mode {self.tel.mode}, armed {self.tel.armed}, pos {self.tel.pos_ned})")

    @contextlib.asynccontextmanager
    async def streaming(self, target: list[tuple[float, float, float]]) -> AsyncIterator[None]:
        async def stream() -> None:
            while True:
                with contextlib.suppress(ValueError):
                    self.vehicle.send_position_ned(*target[0])
                await self.clock.sleep(0.1)

        task = asyncio.create_task(stream())
        try:
            yield
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)


@pytest.mark.parametrize(("backend", "autopilot"), CASES, ids=[f"{b}-{a}" for b, a in CASES])
async def test_contract_flight(backend: str, autopilot: str) -> None:
    async with Harness(backend, autopilot) as h:
        v = h.vehicle
        assert v.backend == backend
        await h.until("connect (heartbeat)", lambda: h.tel.heartbeat_t is not None, 40)
        await v.request_streams(STREAMS, wait=False)  # ArduPilot streams nothing unasked
        await h.until("health (position, local origin)", lambda: h.tel.pos_ned is not None and h.tel.origin is not None, 40)
        assert v.is_ardupilot == (autopilot == "ardupilot")
        for attempt in range(20):  # arm (and ArduPilot's GUIDED first) while the estimator settles
            try:
                if v.is_ardupilot:
                    await v.set_mode("GUIDED")
                await v.arm()
                break
            except Exception:  # noqa: BLE001 - CommandError from either backend
                if attempt == 19:
                    raise
                await h.clock.sleep(1.0)
        await h.until("armed", lambda: h.tel.armed, 10)
        await v.takeoff(6.0)
        await h.until("take-off to 6 m", lambda: h.tel.pos_ned is not None and -h.tel.pos_ned[2] > 5.0, 40)
        here = h.tel.pos_ned
        assert here is not None
        target = [(here[0], here[1], here[2])]
        async with h.streaming(target):
            await h.clock.sleep(1.5)  # the stream before the switch
            await v.set_mode("OFFBOARD")
            await h.until("offboard / guided", lambda: h.tel.mode in ("OFFBOARD", "GUIDED"), 10)
            target[0] = (6.0, -3.0, -9.0)
            await h.until("tracking (6, -3, -9)", lambda: h.tel.pos_ned is not None and math.dist(h.tel.pos_ned, target[0]) < 0.5, 40)
            await v.land()
        await h.until("landed and disarmed", lambda: not h.tel.armed and h.tel.landed, 90)
        ap = h.srv.fleet.autopilots[0]
        assert ap.on_ground and not ap.armed


@pytest.mark.parametrize(("backend", "autopilot"), CASES, ids=[f"{b}-{a}" for b, a in CASES])
async def test_contract_link_loss(backend: str, autopilot: str) -> None:
    async with Harness(backend, autopilot, faults={0: Faults(link_drop_at=12.0)}) as h:
        sm = VehicleStateMachine(7, lost_after_s=3.0)
        await h.until("connect (heartbeat)", lambda: h.tel.heartbeat_t is not None, 40)
        await h.vehicle.request_streams(STREAMS, wait=False)
        await h.until("connect and health", lambda: h.tel.pos_ned is not None and h.tel.origin is not None, 40)
        sm.update(h.tel, h.clock.now())
        assert sm.state is VState.HEALTHY
        await h.until("silence after the link drop", lambda: h.clock.now() > 12.0 and h.tel.age(h.clock.now()) > 3.0, 40)
        sm.update(h.tel, h.clock.now())
        assert sm.state is VState.LOST
