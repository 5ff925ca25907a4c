"""Vehicle model fidelity: step response, limits, ground, falling, battery."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.quad import GRAVITY, FleetState, QuadParams, Setpoints, perfect_step, step

DT = 1 / 250


def fly(sp_pos: tuple[float, float, float], seconds: float, start: tuple[float, float, float] = (0, 0, -10), params: QuadParams | None = None):
    p = params or QuadParams()
    s = FleetState.on_the_ground(1)
    s.pos_ned[0] = start
    s.on_ground[:] = start[2] >= 0
    sp = Setpoints.hold(1)
    sp.pos_ned[0] = sp_pos
    on = np.ones(1, dtype=bool)
    hist, tilt, speed_xy, speed_z = [], [], [], []
    for _ in range(int(seconds / DT)):
        step(s, sp, p, DT, on)
        hist.append(s.pos_ned[0].copy())
        # tilt of the thrust vector: atan(|a_xy| / g)
        tilt.append(math.degrees(math.atan2(float(np.hypot(*s.acc_ned[0, :2])), GRAVITY)))
        speed_xy.append(float(np.hypot(*s.vel_ned[0, :2])))
        speed_z.append(float(s.vel_ned[0, 2]))
    return np.array(hist), np.array(tilt), np.array(speed_xy), np.array(speed_z)


def test_ten_metre_step_settles_within_5s_without_overshoot() -> None:
    h, *_ = fly((10, 0, -10), 8.0)
    x = h[:, 0]
    t = np.arange(len(x)) * DT
    outside = np.flatnonzero(np.abs(x - 10) > 0.2)
    settle = t[outside[-1] + 1]
    assert settle <= 5.0
    assert (x.max() - 10) / 10 < 0.10


def test_speed_and_tilt_limits_hold() -> None:
    p = QuadParams(max_speed_xy_m_s=6.0, max_tilt_deg=20.0)
    h, tilt, sxy, sz = fly((200, 100, -10), 30.0, params=p)
    assert sxy.max() <= 6.0 + 1e-6
    assert sxy.max() > 5.9  # it does reach the limit
    assert tilt.max() <= 20.0 + 1e-6
    _, _, _, sz = fly((0, 0, -60), 30.0, start=(0, 0, 0), params=p)
    assert -sz.min() <= p.max_speed_up_m_s + 1e-6
    _, _, _, sz = fly((0, 0, -1), 30.0, start=(0, 0, -60), params=p)
    assert sz.max() <= p.max_speed_down_m_s + 1e-6


def test_ground_holds_and_motors_off_falls() -> None:
    p = QuadParams()
    s = FleetState.on_the_ground(2)
    s.pos_ned[1] = (0, 0, -50)
    s.on_ground[1] = False
    sp = Setpoints.hold(2)
    off = np.zeros(2, dtype=bool)
    for _ in range(int(1.0 / DT)):
        step(s, sp, p, DT, off)
    assert s.pos_ned[0, 2] == 0.0 and s.on_ground[0]
    # free fall with a little drag: about g t^2 / 2 = 4.9 m in 1 s
    assert 4.0 < 50 + s.pos_ned[1, 2] < 5.0
    assert s.vel_ned[1, 2] == pytest.approx(GRAVITY, rel=0.05)
    for _ in range(int(5.0 / DT)):
        step(s, sp, p, DT, off)
    assert s.on_ground[1] and s.pos_ned[1, 2] == 0.0


def test_battery_drains_only_with_motors_on() -> None:
    h, *_ = fly((0, 0, -10), 60.0)
    s = FleetState.on_the_ground(1)
    sp = Setpoints.hold(1)
    on = np.ones(1, dtype=bool)
    for _ in range(int(60 / DT)):
        step(s, sp, QuadParams(), DT, on)
    assert s.energy_used_wh[0] == pytest.approx(180 / 60, rel=0.1)  # 180 W for a minute
    s2 = FleetState.on_the_ground(1)
    for _ in range(250):
        step(s2, sp, QuadParams(), DT, np.zeros(1, dtype=bool))
    assert s2.energy_used_wh[0] == 0.0


def test_perfect_tracking_double() -> None:
    s = FleetState.on_the_ground(2)
    sp = Setpoints.hold(2)
    sp.pos_ned[0] = (3, 4, -5)
    perfect_step(s, sp, np.array([True, False]))
    np.testing.assert_array_equal(s.pos_ned[0], [3, 4, -5])
    np.testing.assert_array_equal(s.pos_ned[1], [0, 0, 0])
