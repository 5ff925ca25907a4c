"""The telemetry cache on real ArduCopter SITL telemetry (shared/data) and on the simulator."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from pymavlink import mavutil
from test_sim_autopilot import Harness

from mbc_gcs.telemetry import TelemetryCache, mode_name

TLOG = Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "arducopter-3x-guided.tlog"


def replay_tlog() -> TelemetryCache:
    cache = TelemetryCache(gcs_sysid=246)
    log = mavutil.mavlink_connection(str(TLOG))
    try:
        while (m := log.recv_match()) is not None:
            cache.feed(m, log.timestamp)
    finally:
        log.close()
    return cache


@pytest.mark.skipif(not TLOG.exists(), reason="shared/data is not beside the checkout")
def test_three_real_arducopters_from_their_tlog() -> None:
    cache = replay_tlog()
    assert sorted(cache.vehicles) == [1, 2, 3]
    for v in cache.vehicles.values():
        assert v.autopilot == 3
        modes = [m for _, m in v.mode_changes]
        assert "GUIDED" in modes and modes[-1] == "LAND"
        # armed once, disarmed after landing
        flips = [a for _, a in v.arm_changes]
        assert flips[0] is False and True in flips and flips[-1] is False
        assert v.landed and not v.armed
        # the refusals while the EKF settled were recorded
        texts = " ".join(t for _, _, t in v.texts)
        assert "PreArm" in texts or "Arm:" in texts or "Need Position Estimate" in texts
        assert v.origin is not None and v.home is not None
        assert abs(v.origin.lat_deg - v.home.lat_deg) < 1e-3
        assert v.acks  # take-off, arm, mode commands were acknowledged


@pytest.mark.skipif(not TLOG.exists(), reason="shared/data is not beside the checkout")
def test_real_vehicle_reached_the_guided_target() -> None:
    """The recorded flight went to (15, -5, -12) NED; the cache saw it pass there."""
    cache = TelemetryCache(gcs_sysid=246)
    log = mavutil.mavlink_connection(str(TLOG))
    best = {1: math.inf, 2: math.inf, 3: math.inf}
    try:
        while (m := log.recv_match()) is not None:
            v = cache.feed(m, log.timestamp)
            if v is not None and m.get_type() == "LOCAL_POSITION_NED":
                d = math.dist(v.pos_ned, (15.0, -5.0, -12.0))
                best[v.sysid] = min(best[v.sysid], d)
    finally:
        log.close()
    assert all(d < 1.0 for d in best.values()), best


def test_px4_modes_armed_landed_from_the_simulator() -> None:
    h = Harness("px4")
    cache = TelemetryCache()
    h.run(1.5)
    h.command(400, 1)
    h.command(22)
    h.run(6.0)
    for m in h.inbox:
        cache.feed(m, h.now)
    v = cache.vehicles[1]
    assert v.autopilot == 12 and v.mode == "HOLD" and v.armed
    assert not v.landed and v.landed_state == 2
    assert v.pos_ned is not None and v.pos_ned[2] == pytest.approx(-2.5, abs=0.2)
    assert v.home is not None and v.origin == v.home
    assert v.battery_pct is not None and v.gps_fix == 3
    assert [m for _, m in v.mode_changes][-2:] == ["TAKEOFF", "HOLD"]


def test_mode_names() -> None:
    assert mode_name(12, 1, (6 << 16)) == "OFFBOARD"
    assert mode_name(12, 1, (4 << 16) | (6 << 24)) == "LAND"
    assert mode_name(3, 1, 4) == "GUIDED"
    assert mode_name(3, 0, 4) == "UNKNOWN"
