"""Quadrotor translational dynamics with a cascaded position -> velocity -> acceleration controller.

Pure numpy, vectorised over a fleet: no I/O, no clock. Frames: local NED (x north, y east,
z down) metres from each vehicle's home, as PX4 and ArduPilot report LOCAL_POSITION_NED. The
attitude is reduced to what translation needs: the tilt that produces the horizontal
acceleration, with a first-order lag, and the yaw.

The controller mirrors the structure of the PX4 multicopter position controller (MPC_XY_P,
MPC_XY_VEL_P_ACC, MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_UP/DN, MPC_TILTMAX_AIR, MPC_ACC_HOR_MAX): the
position error gives a velocity set-point (limited), the velocity error an acceleration set-point
(limited in tilt and magnitude), which the airframe follows with the attitude lag. With motors
off a vehicle in the air falls.

Arrays: positions and velocities have shape (N, 3); per-vehicle flags and angles shape (N,).
A NaN in a set-point array means "not controlled".
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

__all__ = ("GRAVITY", "FleetState", "QuadParams", "Setpoints", "Wind", "perfect_step", "step")

GRAVITY = 9.80665
"""Standard gravity [m/s^2]."""

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class QuadParams:
    """Airframe and controller parameters (defaults: a PX4 x500-class quadrotor)."""

    pos_p: float = 1.0
    """Position gain [1/s] (MPC_XY_P, MPC_Z_P)."""
    vel_p: float = 4.0
    """Velocity gain [1/s] (MPC_XY_VEL_P_ACC)."""
    max_speed_xy_m_s: float = 12.0
    """Horizontal speed limit [m/s] (MPC_XY_VEL_MAX)."""
    max_speed_up_m_s: float = 3.0
    """Climb rate limit [m/s] (MPC_Z_VEL_MAX_UP)."""
    max_speed_down_m_s: float = 1.5
    """Descent rate limit [m/s] (MPC_Z_VEL_MAX_DN)."""
    max_acc_xy_m_s2: float = 5.0
    """Horizontal acceleration limit [m/s^2] (MPC_ACC_HOR_MAX)."""
    max_acc_z_m_s2: float = 4.0
    """Vertical acceleration limit [m/s^2]."""
    max_tilt_deg: float = 35.0
    """Tilt limit [deg] (MPC_TILTMAX_AIR); bounds the horizontal acceleration by g tan(tilt)."""
    attitude_tau_s: float = 0.08
    """Time constant of the attitude (tilt) response [s]."""
    max_yaw_rate_deg_s: float = 60.0
    """Yaw rate limit [deg/s]."""
    drag_per_s: float = 0.05
    """Linear drag coefficient [1/s] (air-relative speed to deceleration)."""
    land_speed_m_s: float = 0.7
    """Descent speed when landing [m/s] (MPC_LAND_SPEED)."""
    hover_power_w: float = 180.0
    """Electrical power in hover [W] (battery drain)."""
    battery_wh: float = 80.0
    """Battery energy when full [Wh]."""


@dataclass
class Wind:
    """Steady wind with gusts (first-order Gauss-Markov), the same for the whole fleet."""

    mean_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Mean wind velocity [m/s, NED]."""
    gust_m_s: float = 0.0
    """Standard deviation of the gust velocity [m/s]."""
    gust_tau_s: float = 2.0
    """Correlation time of the gusts [s]."""
    state: FloatArray = field(default_factory=lambda: np.zeros(3))
    """Current gust velocity [m/s, NED]."""

    def velocity(self, rng: np.random.Generator, dt: float) -> FloatArray:
        """Advance the gust and return the wind velocity [m/s, NED], shape (3,)."""
        if self.gust_m_s > 0:
            a = math.exp(-dt / self.gust_tau_s)
            self.state = a * self.state + math.sqrt(1 - a * a) * self.gust_m_s * rng.standard_normal(3)
        return np.asarray(self.mean_ned, dtype=float) + self.state


@dataclass
class Setpoints:
    """What each vehicle's controller tracks."""

    pos_ned: FloatArray
    """Position set-points [m, NED], shape (N, 3); NaN rows: no position control."""
    vel_ned: FloatArray
    """Velocity set-points or feed-forward [m/s, NED], shape (N, 3); NaN: none."""
    yaw_rad: FloatArray
    """Yaw set-points [rad], shape (N,); NaN keeps the yaw."""
    descend: BoolArray
    """Landing: hold the horizontal position and descend at land speed, shape (N,)."""

    @classmethod
    def hold(cls, n: int) -> Setpoints:
        """No set-point for any vehicle (each holds its position)."""
        return cls(np.full((n, 3), np.nan), np.full((n, 3), np.nan), np.full(n, np.nan), np.zeros(n, dtype=bool))


@dataclass
class FleetState:
    """The physical state of N vehicles."""

    pos_ned: FloatArray
    """Positions [m, NED from each home], shape (N, 3)."""
    vel_ned: FloatArray
    """Velocities [m/s, NED], shape (N, 3)."""
    acc_ned: FloatArray
    """Thrust acceleration without gravity [m/s^2, NED], shape (N, 3) (gives the tilt)."""
    yaw_rad: FloatArray
    """Heading [rad], 0 north, clockwise positive, shape (N,)."""
    on_ground: BoolArray
    """Resting on the ground, shape (N,)."""
    energy_used_wh: FloatArray
    """Battery energy used [Wh], shape (N,)."""
    snapshot: tuple[list[list[float]], list[list[float]]] | None = None
    """Positions and velocities as Python lists, taken by the fleet once per control tick for the
    telemetry (None: read the arrays)."""

    @classmethod
    def on_the_ground(cls, n: int) -> FleetState:
        """N vehicles at rest at their homes."""
        return cls(np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(n), np.ones(n, dtype=bool), np.zeros(n))

    def roll_pitch_rad(self) -> tuple[FloatArray, FloatArray]:
        """Roll and pitch [rad] that produce the horizontal acceleration, shape (N,) each."""
        an, ae = self.acc_ned[:, 0], self.acc_ned[:, 1]
        c, s = np.cos(self.yaw_rad), np.sin(self.yaw_rad)
        fwd = c * an + s * ae
        right = -s * an + c * ae
        return np.arctan2(right, GRAVITY), -np.arctan2(fwd, GRAVITY)


def _limit_xy(v: FloatArray, limit: float) -> FloatArray:
    """Scale the horizontal part of each row down to at most ``limit`` (in place)."""
    n2 = v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1]
    over = n2 > limit * limit
    if over.any():
        scale = limit / np.sqrt(n2[over])
        v[over, 0] *= scale
        v[over, 1] *= scale
    return v


def step(
    state: FleetState,
    sp: Setpoints,
    params: QuadParams,
    dt: float,
    motors_on: BoolArray,
    wind_ned: FloatArray | None = None,
) -> FleetState:
    """Advance every vehicle by ``dt`` seconds (in place; returns ``state``).

    Args:
        state: the fleet's state.
        sp: set-points.
        params: airframe and controller parameters.
        dt: time step [s] (the simulator uses 1/250 s).
        motors_on: armed and spinning, shape (N,); off, a vehicle in the air falls.
        wind_ned: wind velocity [m/s, NED], shape (3,).
    """
    p, v = state.pos_ned, state.vel_ned
    wind = np.zeros(3) if wind_ned is None else wind_ned
    # position -> velocity set-point
    has_pos = ~np.isnan(sp.pos_ned[:, 0])
    has_vel = ~np.isnan(sp.vel_ned[:, 0])
    all_pos, any_vel = bool(has_pos.all()), bool(has_vel.any())
    if all_pos and not any_vel:  # the common case: position set-points only
        v_sp = sp.pos_ned - p
        v_sp *= params.pos_p
    else:
        target = np.where(has_pos[:, None], sp.pos_ned, p)
        ff = np.where(has_vel[:, None], sp.vel_ned, 0.0)
        v_sp = params.pos_p * (target - p)
        v_sp = np.where((has_vel & ~has_pos)[:, None], ff, v_sp + np.where(has_pos[:, None], ff, 0.0))
    if sp.descend.any():
        v_sp[sp.descend, 2] = params.land_speed_m_s
    v_sp = _limit_xy(v_sp, params.max_speed_xy_m_s)
    np.clip(v_sp[:, 2], -params.max_speed_up_m_s, params.max_speed_down_m_s, out=v_sp[:, 2])
    # velocity -> acceleration set-point (tilt and magnitude limits)
    drag = v - wind
    drag *= params.drag_per_s
    a_sp = v_sp - v
    a_sp *= params.vel_p
    a_sp += drag
    a_xy_max = min(params.max_acc_xy_m_s2, GRAVITY * math.tan(math.radians(params.max_tilt_deg)))
    a_sp = _limit_xy(a_sp, a_xy_max)
    np.clip(a_sp[:, 2], -params.max_acc_z_m_s2, params.max_acc_z_m_s2, out=a_sp[:, 2])
    # attitude lag
    k = min(1.0, dt / params.attitude_tau_s) if params.attitude_tau_s > 0 else 1.0
    acc_cmd = a_sp - state.acc_ned
    acc_cmd *= k
    acc_cmd += state.acc_ned
    acc = acc_cmd - drag
    # motors off: free fall (or rest)
    off = ~motors_on
    if off.any():
        acc_cmd[off] = 0.0
        acc[off] = np.array([0.0, 0.0, GRAVITY]) - drag[off]
    # yaw
    has_yaw = ~np.isnan(sp.yaw_rad)
    err = (np.where(has_yaw, sp.yaw_rad, state.yaw_rad) - state.yaw_rad + math.pi) % (2 * math.pi) - math.pi
    lim = math.radians(params.max_yaw_rate_deg_s)
    yaw_rate = np.where(motors_on & ~state.on_ground, np.clip(2.0 * err, -lim, lim), 0.0)
    # integrate; the controller never lets the speed exceed its limits
    v_new = v + acc * dt
    if np.any(motors_on):
        v_on = _limit_xy(v_new[motors_on].copy(), params.max_speed_xy_m_s)
        v_on[:, 2] = np.clip(v_on[:, 2], -params.max_speed_up_m_s, max(params.max_speed_down_m_s, params.land_speed_m_s))
        v_new[motors_on] = v_on
    p_new = p + v_new * dt
    # ground contact: the ground holds a vehicle at z = 0 unless it climbs away
    ground = (p_new[:, 2] >= 0.0) & (v_new[:, 2] >= 0.0)
    if np.any(ground):
        p_new[ground, 2] = 0.0
        v_new[ground] = 0.0
        acc_cmd[ground] = 0.0
        was = ground & state.on_ground
        p_new[was, :2] = p[was, :2]
    power = np.where(motors_on, params.hover_power_w * (1.0 + 0.05 * np.sum(acc_cmd * acc_cmd, axis=1)), 0.0)
    state.pos_ned = p_new
    state.vel_ned = v_new
    state.acc_ned = acc_cmd
    state.yaw_rad = (state.yaw_rad + yaw_rate * dt + math.pi) % (2 * math.pi) - math.pi
    state.on_ground = ground
    state.energy_used_wh = state.energy_used_wh + power * dt / 3600.0
    return state


def perfect_step(state: FleetState, sp: Setpoints, motors_on: BoolArray) -> FleetState:
    """Vehicles that reach their position set-points at once (a test double; in place)."""
    go = motors_on & ~np.isnan(sp.pos_ned[:, 0])
    state.pos_ned[go] = sp.pos_ned[go]
    down = motors_on & sp.descend
    state.pos_ned[down, 2] = 0.0
    state.vel_ned[go | down] = 0.0
    state.on_ground = state.pos_ned[:, 2] >= 0.0
    return state
