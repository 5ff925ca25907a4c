"""Set-point builders: masks, frames, refusal of non-finite values; accepted by the simulator."""

from __future__ import annotations

import math

import pytest
from test_sim_autopilot import Harness

from mbc_gcs.setpoints import POSITION_ONLY, POSITION_YAW, position_target_global_int, position_target_local_ned


def test_masks_match_the_documented_presets() -> None:
    assert int(POSITION_ONLY) == 3576 == 0x0DF8
    assert int(POSITION_YAW) == 2552 == 0x09F8


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, 1e9])
def test_non_finite_or_absurd_values_are_refused(bad: float) -> None:
    with pytest.raises(ValueError):
        position_target_local_ned(1, bad, 0.0, -10.0)
    with pytest.raises(ValueError):
        position_target_global_int(1, 47.0, 8.0, bad, relative_alt=True)


def test_the_simulator_flies_to_a_built_setpoint() -> None:
    h = Harness("px4")
    h.run(1.5)
    h.command(400, 1)
    name, fields = position_target_local_ned(1, 4.0, -2.0, -6.0, yaw_deg=90.0)

    def stream(seconds: float) -> None:
        end = h.now + seconds
        while h.now < end:
            h.send(name, **fields)
            h.run(0.1, rate_hz=10)

    stream(1.5)
    h.command(176, 1, 6, 0)
    stream(8.0)
    p = h.last("LOCAL_POSITION_NED")
    assert (p.x, p.y, p.z) == pytest.approx((4, -2, -6), abs=0.2)
    assert h.last("ATTITUDE").yaw == pytest.approx(math.pi / 2, abs=0.05)


def test_global_setpoint_relative_altitude_for_ardupilot() -> None:
    h = Harness("ardupilot", ekf_delay_s=1.0)
    h.run(1.5)
    assert h.guided_takeoff(5) == (0, 0, 0)
    h.command(511, 32, 100_000)
    h.run(4.0)
    lat, lon = h.ap.ned_to_global(10.0, 5.0)
    name, fields = position_target_global_int(1, lat, lon, 8.0, relative_alt=True)
    assert fields["coordinate_frame"] == 3
    for _ in range(100):
        h.send(name, **fields)
        h.run(0.1, rate_hz=10)
    p = h.last("LOCAL_POSITION_NED")
    assert (p.x, p.y, p.z) == pytest.approx((10, 5, -8), abs=0.3)


def test_a_position_with_a_velocity_feed_forward() -> None:
    from mbc_gcs.setpoints import POSITION_VELOCITY, position_target_local_ned

    name, f = position_target_local_ned(3, 1.0, 2.0, -10.0, velocity_ned=(0.5, -1.0, -3.0))
    assert name == "set_position_target_local_ned" and f["type_mask"] == int(POSITION_VELOCITY) == 0x0DC0
    assert (f["x"], f["y"], f["z"], f["vx"], f["vy"], f["vz"]) == (1.0, 2.0, -10.0, 0.5, -1.0, -3.0)
    for bad in [(math.nan, 0.0, 0.0), (0.0, math.inf, 0.0), (0.0, 0.0, 60.0)]:
        with pytest.raises(ValueError):
            position_target_local_ned(3, 1.0, 2.0, -10.0, velocity_ned=bad)
    with pytest.raises(ValueError, match="no yaw"):
        position_target_local_ned(3, 1.0, 2.0, -10.0, 90.0, velocity_ned=(0.0, 0.0, 0.0))


def test_a_ramp_flies_the_step_in_its_iteration_and_slows_before_the_target() -> None:
    from mbc_gcs.flight.context import Targets
    from mbc_gcs.setpoints import FEEDFORWARD_TAPER, Ramp

    r = Ramp((0.0, 0.0, -10.0), (4.0, 0.0, -13.0), t0=100.0, period_s=1.0)
    pos, ff = r.at(100.0)
    assert pos == (0.0, 0.0, -10.0) and ff == (4.0, 0.0, -3.0)
    pos, ff = r.at(100.5)
    assert pos == pytest.approx((2.0, 0.0, -11.5)) and ff == pytest.approx((4.0, 0.0, -3.0))
    pos, ff = r.at(100.0 + 1.0 - FEEDFORWARD_TAPER / 2)  # halfway down the taper: half the horizontal feed-forward
    assert ff == pytest.approx((2.0, 0.0, -3.0))
    assert r.at(101.0) == ((4.0, 0.0, -13.0), None) and r.at(99.0)[0] == (0.0, 0.0, -10.0)
    t = Targets()
    t.ramp(1, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0), 0.0, 1.0)
    assert t.setpoint(1, 0.5) == ((0.5, 0.0, 0.0), (1.0, 0.0, 0.0))
    t.hold(1, (2.0, 2.0, 2.0))  # a hold ends the ramp
    assert t.setpoint(1, 0.5) == ((2.0, 2.0, 2.0), None) and t.setpoint(2, 0.5) is None
