"""The simulator flown over real UDP/TCP sockets on 127.0.0.1 by pymavlink's mavutil and MAVSDK v4."""

from __future__ import annotations

import asyncio
import math
import time

import pytest
from pymavlink import mavutil
from simhelpers import sim_in_thread

from sim.autopilots import VehicleConfig
from sim.fleet import FleetConfig
from sim.server import FleetServer


class Gcs:
    """A minimal blocking pymavlink ground station."""

    def __init__(self, url: str) -> None:
        self.m = mavutil.mavlink_connection(url, source_system=250, source_component=190)

    def close(self) -> None:
        self.m.close()

    def beat(self) -> None:
        self.m.mav.heartbeat_send(6, 8, 0, 0, 0)

    def cmd(self, c: int, *p: float, timeout: float = 3.0) -> int | None:
        params = list(p) + [0.0] * (7 - len(p))
        for attempt in range(3):
            self.m.mav.command_long_send(self.m.target_system or 1, 1, c, attempt, *params)
            end = time.time() + timeout
            while time.time() < end:
                a = self.m.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.5)
                if a is not None and a.command == c and a.result != 5:
                    return int(a.result)
        return None

    def pos(self):  # type: ignore[no-untyped-def]
        return self.m.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=3)

    def heartbeat(self):  # type: ignore[no-untyped-def]
        return self.m.recv_match(type="HEARTBEAT", blocking=True, timeout=3)


@pytest.mark.parametrize("personality,layout", [("px4", "udp-server"), ("ardupilot", "ardupilot")])
def test_mavutil_flies_both_personalities(personality: str, layout: str) -> None:
    kw = {"layout": layout, "speedup": 4.0}
    if layout == "ardupilot":
        kw["base_port"] = 0  # ephemeral TCP port
    with sim_in_thread([VehicleConfig(sysid=1, autopilot=personality, ekf_delay_s=2.0)], **kw) as srv:
        url = f"tcp:127.0.0.1:{srv.ports[0]}" if layout == "ardupilot" else f"udpout:127.0.0.1:{srv.ports[0]}"
        g = Gcs(url)
        try:
            g.beat()
            hb = g.m.wait_heartbeat(timeout=5)
            assert hb is not None and hb.autopilot == (12 if personality == "px4" else 3)
            name = b"MIS_TAKEOFF_ALT" if personality == "px4" else b"FS_GCS_TIMEOUT"
            g.m.mav.param_request_read_send(1, 1, name, -1)
            pv = g.m.recv_match(type="PARAM_VALUE", blocking=True, timeout=3)
            assert pv is not None and pv.param_id == name.decode()
            assert g.cmd(511, 32, 50_000) == 0  # LOCAL_POSITION_NED at 20 Hz
            took_off = False
            for _ in range(40):  # retry mode, arm and take-off as a unit while the estimator settles
                g.beat()
                if personality == "ardupilot" and g.cmd(176, 1, 4) != 0:
                    time.sleep(0.25)
                    continue
                if g.cmd(400, 1) == 0 and g.cmd(22, 0, 0, 0, math.nan, math.nan, math.nan, 8 if personality == "ardupilot" else math.nan) == 0:
                    took_off = True
                    break
                time.sleep(0.25)
            assert took_off
            for _ in range(200):
                g.beat()
                p = g.pos()
                if p is not None and p.z < -2.0:
                    break
            acks = []
            for k in range(120):
                g.beat()
                g.m.mav.set_position_target_local_ned_send(0, 1, 1, 1, 0x0DF8, 12.0, -4.0, -9.0, 0, 0, 0, 0, 0, 0, 0, 0)
                if k == 10 and personality == "px4":
                    # keep streaming while the switch completes (IN_PROGRESS, then ACCEPTED)
                    g.m.mav.command_long_send(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0)
                time.sleep(0.05)
                while (a := g.m.recv_match(type="COMMAND_ACK", blocking=False)) is not None:
                    acks.append(a.result)
                p = g.pos()
            if personality == "px4":
                assert acks and acks[-1] == 0
            assert (p.x, p.y, p.z) == pytest.approx((12, -4, -9), abs=0.5)
            assert g.cmd(21) == 0
            disarmed = False
            for _ in range(400):
                g.beat()
                hb = g.heartbeat()
                if hb is not None and hb.get_srcSystem() == 1 and not hb.base_mode & 128:
                    disarmed = True
                    break
            assert disarmed
            assert g.pos().z == pytest.approx(0.0, abs=0.05)
        finally:
            g.close()


async def test_mavsdk_v4_offboard_position_flow() -> None:
    mavsdk_asyncio = pytest.importorskip("mavsdk.asyncio")
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync, PositionNedYaw
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    srv = FleetServer(FleetConfig([VehicleConfig(sysid=1, autopilot="px4")]), speedup=3.0)
    await srv.start()
    try:
        cfg = mavsdk_asyncio.Configuration.create_with_component_type(mavsdk_asyncio.ComponentType.GROUND_STATION)
        async with mavsdk_asyncio.Mavsdk(cfg) as m:
            await m.add_any_connection(f"udpout://127.0.0.1:{srv.ports[0]}")
            system = await m.first_autopilot(timeout_s=10.0)
            assert system is not None
            tel, act, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)

            async def first(gen, pred):  # type: ignore[no-untyped-def]
                async for item in gen:
                    if pred(item):
                        return item

            await asyncio.wait_for(first(tel.subscribe_health(), lambda h: h.is_global_position_ok and h.is_home_position_ok and h.is_armable), 15)
            await act.arm()
            await off.set_position_ned(PositionNedYaw(0.0, 0.0, 0.0, 0.0))
            await off.start()
            await off.set_position_ned(PositionNedYaw(6.0, -3.0, -7.0, 0.0))
            pv = await asyncio.wait_for(first(tel.subscribe_position_velocity_ned(), lambda p: abs(p.position.north_m - 6) < 0.2
                                              and abs(p.position.east_m + 3) < 0.2 and abs(p.position.down_m + 7) < 0.2), 30)
            assert pv is not None
            await off.stop()
            await act.land()
            await asyncio.wait_for(first(tel.subscribe_armed(), lambda a: not a), 40)
            ls = await asyncio.wait_for(first(tel.subscribe_landed_state(), lambda s: True), 5)
            assert int(ls) == 1 or getattr(ls, "name", "") == "ON_GROUND"
    finally:
        await srv.stop()
    ap = srv.fleet.autopilots[0]
    assert ap.on_ground and not ap.armed
