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
    # free fall with linear drag k: v = g (1 - e^-kt) / k, z = g (t - (1 - e^-kt) / k) / k
    k = p.drag_per_s
    assert 50 + s.pos_ned[1, 2] == pytest.approx(GRAVITY * (1.0 - (1.0 - math.exp(-k)) / k) / k, rel=0.02)
    assert s.vel_ned[1, 2] == pytest.approx(GRAVITY * (1.0 - math.exp(-k)) / k, rel=0.02)
    for _ in range(int(5.0 / DT)):
        step(s, sp, p, DT, off)
    assert s.on_ground[1] and s.pos_ned[1, 2] == 0.0


def test_a_steady_wind_is_held_by_the_integral_without_knowing_it() -> None:
    """10 m/s of wind from the north: the vehicle is pushed off, then its velocity integral takes
    up the drag (the controller is not told the wind) and it holds its set-point."""
    p = QuadParams()
    s = FleetState.on_the_ground(1)
    s.pos_ned[0] = (0, 0, -20)
    s.on_ground[:] = False
    sp = Setpoints.hold(1)
    sp.pos_ned[0] = (0, 0, -20)
    on = np.ones(1, dtype=bool)
    wind = np.array([-10.0, 0.0, 0.0])  # blowing towards the south
    worst = 0.0
    for _ in range(int(30.0 / DT)):
        step(s, sp, p, DT, on, wind)
        worst = max(worst, abs(float(s.pos_ned[0, 0])))
    assert worst > 0.3  # the gust of the start pushes it off: the controller does not know the wind
    assert abs(float(s.pos_ned[0, 0])) < 0.05  # and the integral holds it
    tilt = math.degrees(math.atan2(float(np.hypot(*s.acc_ned[0, :2])), GRAVITY))
    assert tilt == pytest.approx(math.degrees(math.atan(10.0 * p.drag_per_s / GRAVITY)), abs=0.5)
    # without the integral, a steady error remains
    p0 = QuadParams(vel_i_xy=0.0, vel_i_z=0.0)
    s = FleetState.on_the_ground(1)
    s.pos_ned[0] = (0, 0, -20)
    s.on_ground[:] = False
    for _ in range(int(30.0 / DT)):
        step(s, sp, p0, DT, on, wind)
    off = -float(s.pos_ned[0, 0])
    assert off == pytest.approx(10.0 * p0.drag_per_s / (p0.vel_p * p0.pos_p), rel=0.1)


@pytest.mark.parametrize("profile", ["px4", "ardupilot"])
def test_a_landing_descends_fast_high_up_and_slowly_close_to_the_ground(profile: str) -> None:
    """PX4's land task: the descent limit (1.5 m/s) above MPC_LAND_ALT1 (10 m), MPC_LAND_SPEED
    (0.7 m/s) below MPC_LAND_ALT2 (5 m), a linear blend between. ArduCopter's LAND: the descent
    limit above LAND_ALT_LOW (10 m), LAND_SPEED (0.5 m/s) below it. From 40 m, a landing at the
    slow speed all the way took 57 s; this one about 29 s (PX4)."""
    p = QuadParams()
    land = None if profile == "px4" else np.array([[0.5, 10.0, 10.0]])
    s = FleetState.on_the_ground(1)
    s.pos_ned[0] = (0, 0, -40)
    s.on_ground[:] = False
    sp = Setpoints.hold(1)
    sp.descend[:] = True
    on = np.ones(1, dtype=bool)
    speed_at: dict[float, float] = {}
    t = 0.0
    while not s.on_ground[0] and t < 120:
        step(s, sp, p, DT, on, land=land)
        t += DT
        height = -float(s.pos_ned[0, 2])
        for mark in (30.0, 12.0, 7.5, 3.0):
            if mark not in speed_at and height <= mark:
                speed_at[mark] = float(s.vel_ned[0, 2])
    assert speed_at[30.0] == pytest.approx(1.5, abs=0.02) and speed_at[12.0] == pytest.approx(1.5, abs=0.02)
    if profile == "px4":
        assert speed_at[7.5] == pytest.approx(1.1, abs=0.1)  # halfway through the blend
        assert speed_at[3.0] == pytest.approx(0.7, abs=0.02)
        assert 25.0 < t < 33.0
    else:
        assert speed_at[7.5] == pytest.approx(0.5, abs=0.02) and speed_at[3.0] == pytest.approx(0.5, abs=0.02)
        assert 33.0 < t < 42.0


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


def _random_fleet(seed: int) -> tuple[FleetState, Setpoints, np.ndarray, np.ndarray | None]:
    """A fleet in every situation the physics branches on: on the ground and in the air, motors
    off, landing, position-only, velocity-only and both, no yaw set-point, own speed limits."""
    r = np.random.default_rng(seed)
    n = int(r.integers(1, 24))
    s = FleetState.on_the_ground(n)
    s.pos_ned = r.uniform(-20, 5, (n, 3))
    s.pos_ned[:, 2] = np.minimum(s.pos_ned[:, 2], 0.0)
    s.vel_ned = r.uniform(-3, 3, (n, 3))
    s.on_ground = r.random(n) < 0.3
    s.pos_ned[s.on_ground, 2] = 0.0
    s.vel_ned[s.on_ground] = 0.0
    s.yaw_rad = r.uniform(-3, 3, n)
    s.vel_int = r.uniform(-1, 1, (n, 3)) if seed % 3 else None
    sp = Setpoints.hold(n)
    sp.pos_ned[:] = r.uniform(-50, 50, (n, 3))
    sp.pos_ned[r.random(n) < 0.2] = np.nan
    if seed % 2:
        sp.vel_ned[:] = r.uniform(-3, 3, (n, 3))
        sp.vel_ned[r.random(n) < 0.3] = np.nan
    sp.yaw_rad[:] = np.where(r.random(n) < 0.5, r.uniform(-3, 3, n), np.nan)
    sp.descend[:] = r.random(n) < 0.15
    motors = r.random(n) < (0.8 if seed % 5 else 1.0)
    limits = np.column_stack([r.uniform(2, 12, n), r.uniform(1, 4, n), r.uniform(0.5, 2, n)]) if seed % 2 else None
    return s, sp, motors, limits


def test_the_compiled_physics_is_the_python_physics_bit_for_bit() -> None:
    """The physics runs compiled (numba); the same function interpreted gives the same numbers
    to the bit, in every branch (NaN set-points, motors off, landing, the ground)."""
    import sim.quad as quad

    compiled = quad._physics
    python = getattr(compiled, "py_func", None)
    if python is None:
        pytest.skip("numba is not installed: the physics runs as Python")
    for seed in range(60):
        states = []
        for fn in (compiled, python):
            s, sp, motors, limits = _random_fleet(seed)
            r = np.random.default_rng(seed + 1000)
            below = r.uniform(0, 8, len(motors))
            land = np.column_stack([r.uniform(0.3, 1.0, len(motors)), below, below + r.uniform(0, 8, len(motors))])
            stepper = quad.Stepper(sp, QuadParams(), DT, motors, limits, land if seed % 3 == 1 else None)
            winds = np.random.default_rng(seed).uniform(-6, 6, (5, 3))
            quad._physics = fn
            try:
                stepper.run(s, winds)
            finally:
                quad._physics = compiled
            states.append(s)
        a, b = states
        for name in ("pos_ned", "vel_ned", "acc_ned", "yaw_rad", "on_ground", "energy_used_wh"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), (seed, name)
        assert (a.vel_int is None) == (b.vel_int is None) and (a.vel_int is None or np.array_equal(a.vel_int, b.vel_int))


def test_a_tick_of_steps_at_once_is_the_steps_one_by_one() -> None:
    """The fleet runs a control tick's five physics steps in one call, with the wind drawn for
    the five at once: the same state as five calls of step() with the wind drawn each time."""
    from sim.quad import Stepper, Wind

    for seed in range(20):
        s1, sp, motors, limits = _random_fleet(seed)
        s2, _, _, _ = _random_fleet(seed)
        w1, w2 = Wind(mean_ned=(2.0, -1.0, 0.3), gust_m_s=1.5), Wind(mean_ned=(2.0, -1.0, 0.3), gust_m_s=1.5)
        r1, r2 = np.random.default_rng(seed), np.random.default_rng(seed)
        for _ in range(3):
            for _ in range(5):
                step(s1, sp, QuadParams(), DT, motors, w1.velocity(r1, DT), limits)
            Stepper(sp, QuadParams(), DT, motors, limits).run(s2, w2.velocities(r2, DT, 5))
        for name in ("pos_ned", "vel_ned", "acc_ned", "yaw_rad", "on_ground", "energy_used_wh"):
            assert np.array_equal(getattr(s1, name), getattr(s2, name)), (seed, name)
        assert np.array_equal(w1.state, w2.state)
