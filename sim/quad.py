"""Quadrotor translational dynamics with a cascaded position -> velocity -> acceleration controller.

Pure: no I/O, no clock. The physics steps of a control tick run as one compiled function
(numba; :class:`Stepper`), a loop over the vehicles, which do not interact (about 1 us per
vehicle-step against 100 us per fleet-step vectorised in numpy at 9 vehicles, where numpy's
per-call overhead is all the cost); the same numbers to the bit as the vectorised formulation
it replaced, and as the function run uncompiled (tested). Frames: local NED (x north, y east,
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

from ._jit import jit

__all__ = ("GRAVITY", "FleetState", "QuadParams", "Setpoints", "Stepper", "Wind", "perfect_step", "step")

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
    vel_i_xy: float = 0.4
    """Horizontal velocity integral gain [1/s^2] (MPC_XY_VEL_I_ACC): what holds the vehicle's
    track against a steady wind, which its controller does not know."""
    vel_i_z: float = 2.0
    """Vertical velocity integral gain [1/s^2] (MPC_Z_VEL_I_ACC)."""
    vel_i_max_m_s2: float = 4.0
    """The integral's largest acceleration [m/s^2] (anti-windup)."""
    drag_per_s: float = 0.2
    """Linear drag coefficient [1/s] (air-relative speed to deceleration; rotor drag of a
    2 kg quadrotor: 10 m/s of wind is 2 m/s^2, a tilt of about 12 degrees to hold against)."""
    land_speed_m_s: float = 0.7
    """Descent speed when landing, close to the ground [m/s] (MPC_LAND_SPEED)."""
    land_alt_slow_m: float = 5.0
    """Below this height a landing descends at ``land_speed_m_s`` [m] (MPC_LAND_ALT2)."""
    land_alt_fast_m: float = 10.0
    """Above this height a landing descends at the descent limit; between the two heights the
    speed blends linearly, as PX4's land task does [m] (MPC_LAND_ALT1)."""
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

    def velocities(self, rng: np.random.Generator, dt: float, count: int) -> FloatArray:
        """:meth:`velocity` ``count`` times, shape (count, 3): the same numbers from the same
        draws (one call to the generator for them all)."""
        out = np.empty((count, 3))
        mean = np.asarray(self.mean_ned, dtype=float)
        if self.gust_m_s > 0:
            a = math.exp(-dt / self.gust_tau_s)
            b = math.sqrt(1 - a * a) * self.gust_m_s
            draws = rng.standard_normal((count, 3))
            g = self.state
            for j in range(count):
                g = a * g + b * draws[j]
                out[j] = mean + g
            self.state = g
        else:
            out[:] = mean + self.state
        return out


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
    vel_int: FloatArray | None = None
    """The velocity controller's integral of the velocity error [m], shape (N, 3) (None: zero)."""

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


def step(
    state: FleetState,
    sp: Setpoints,
    params: QuadParams,
    dt: float,
    motors_on: BoolArray,
    wind_ned: FloatArray | None = None,
    speed_limits: FloatArray | None = None,
    land: FloatArray | None = None,
) -> FleetState:
    """Advance every vehicle by ``dt`` seconds (in place; returns ``state``).

    Args:
        state: the fleet's state.
        sp: set-points.
        params: airframe and controller parameters.
        dt: time step [s] (the simulator uses 1/250 s).
        motors_on: armed and spinning, shape (N,); off, a vehicle in the air falls.
        wind_ned: wind velocity [m/s, NED], shape (3,).
        speed_limits: each vehicle's own horizontal, climb and descent limits [m/s], shape
            (N, 3) (its autopilot's parameters); default ``params``'s for all.
        land: each vehicle's landing profile (slow speed [m/s], below [m], fast above [m]),
            shape (N, 3); default ``params``'s for all.
    """
    wind = np.zeros(3) if wind_ned is None else wind_ned
    return Stepper(sp, params, dt, motors_on, speed_limits, land).advance(state, wind)


@jit
def _physics(pos: FloatArray, vel: FloatArray, acc: FloatArray, yaw: FloatArray, on_ground: BoolArray,  # noqa: PLR0912, PLR0915
             energy: FloatArray, vel_int: FloatArray, sp_pos: FloatArray, has_pos: BoolArray, ff: FloatArray,
             has_vel: BoolArray, any_vel: bool, descend: BoolArray, yaw_sp: FloatArray, has_yaw: BoolArray,
             motors: BoolArray, lim: FloatArray, on_lim: FloatArray, land: FloatArray, winds: FloatArray,
             par: FloatArray, integrate: bool, dt: float) -> None:
    """Every physics step of a control tick for every vehicle, in place: the arithmetic of the
    cascaded controller and the airframe (see :class:`Stepper`), one vehicle at a time (the
    vehicles do not interact), in the order a vectorised step does it, so the numbers are the
    same to the bit.

    ``lim`` and ``on_lim``: per vehicle the horizontal limit, the lower and the upper vertical
    velocity bound of the set-point and of the flown velocity; ``land``: per vehicle the landing's
    slow descent speed, the height below which it applies and the height above which the landing
    descends at the descent limit (a blend between them); ``winds``: the wind at each
    step, shape (steps, 3); ``par``: pos_p, vel_p, a_xy_max, max_acc_z, k, drag,
    vel_i_xy, vel_i_z, the integral's xy and z bounds, yaw_lim, hover_power.
    """
    pos_p, vel_p, a_xy_max, acc_z_max, k, drag_k = par[0], par[1], par[2], par[3], par[4], par[5]
    gi_xy, gi_z, vi_xy_max, vi_z_max, yaw_lim, hover_w = par[6], par[7], par[8], par[9], par[10], par[11]
    two_pi = 2 * math.pi
    for i in range(pos.shape[0]):
        px, py, pz = pos[i, 0], pos[i, 1], pos[i, 2]
        vx, vy, vz = vel[i, 0], vel[i, 1], vel[i, 2]
        ax, ay, az = acc[i, 0], acc[i, 1], acc[i, 2]
        ix, iy, iz = vel_int[i, 0], vel_int[i, 1], vel_int[i, 2]
        h, grounded, e_used, on = yaw[i], on_ground[i], energy[i], motors[i]
        for s in range(winds.shape[0]):
            # position -> velocity set-point
            if has_pos[i]:
                sx, sy, sz = (sp_pos[i, 0] - px) * pos_p, (sp_pos[i, 1] - py) * pos_p, (sp_pos[i, 2] - pz) * pos_p
            else:
                sx, sy, sz = (px - px) * pos_p, (py - py) * pos_p, (pz - pz) * pos_p
            if any_vel:
                if has_pos[i] and has_vel[i]:
                    sx, sy, sz = sx + ff[i, 0], sy + ff[i, 1], sz + ff[i, 2]
                else:
                    sx, sy, sz = sx + 0.0, sy + 0.0, sz + 0.0
                if has_vel[i] and not has_pos[i]:
                    sx, sy, sz = ff[i, 0], ff[i, 1], ff[i, 2]
            if descend[i]:  # the landing's descent: fast high up, slow close to the ground
                slow, below, above, height = land[i, 0], land[i, 1], land[i, 2], -pz
                if height >= above:
                    sz = max(lim[i, 2], slow)
                elif height <= below:
                    sz = slow
                else:
                    sz = slow + (height - below) / (above - below) * (max(lim[i, 2], slow) - slow)
            n2 = sx * sx + sy * sy
            if n2 > lim[i, 0] * lim[i, 0]:
                scale = lim[i, 0] / math.sqrt(n2)
                sx *= scale
                sy *= scale
            if sz < lim[i, 1]:
                sz = lim[i, 1]
            if sz > lim[i, 2]:
                sz = lim[i, 2]
            # velocity -> acceleration set-point: a PI loop on the velocity error
            ex, ey, ez = sx - vx, sy - vy, sz - vz
            bx, by, bz = ex * vel_p, ey * vel_p, ez * vel_p
            if integrate:
                tx, ty, tz = ix * gi_xy + bx, iy * gi_xy + by, iz * gi_z + bz
                free_xy = 1.0 if math.hypot(tx, ty) < a_xy_max else 0.0
                free_z = 1.0 if abs(tz) < acc_z_max else 0.0
                ix, iy, iz = ix + ex * dt * free_xy, iy + ey * dt * free_xy, iz + ez * dt * free_z
                if not on or grounded:
                    ix, iy, iz = 0.0, 0.0, 0.0
                ix = min(max(ix, -vi_xy_max), vi_xy_max)
                iy = min(max(iy, -vi_xy_max), vi_xy_max)
                iz = min(max(iz, -vi_z_max), vi_z_max)
                bx, by, bz = bx + ix * gi_xy, by + iy * gi_xy, bz + iz * gi_z
            wx, wy, wz = winds[s, 0], winds[s, 1], winds[s, 2]
            dx, dy, dz = (vx - wx) * drag_k, (vy - wy) * drag_k, (vz - wz) * drag_k
            n2 = bx * bx + by * by
            if n2 > a_xy_max * a_xy_max:
                scale = a_xy_max / math.sqrt(n2)
                bx *= scale
                by *= scale
            bz = min(max(bz, -acc_z_max), acc_z_max)
            # attitude lag
            cx, cy, cz = (bx - ax) * k + ax, (by - ay) * k + ay, (bz - az) * k + az
            fx, fy, fz = cx - dx, cy - dy, cz - dz
            if not on:  # motors off: free fall (or rest)
                cx, cy, cz = 0.0, 0.0, 0.0
                fx, fy, fz = 0.0 - dx, 0.0 - dy, GRAVITY - dz
            # yaw
            ye = ((((yaw_sp[i] if has_yaw[i] else h) - h) + math.pi) % two_pi - math.pi) * 2.0
            ye = min(max(ye, -yaw_lim), yaw_lim)
            yaw_rate = ye if on and not grounded else 0.0
            # integrate; the controller never lets the speed exceed its limits
            nx, ny, nz = fx * dt + vx, fy * dt + vy, fz * dt + vz
            if on:
                n2 = nx * nx + ny * ny
                if n2 > on_lim[i, 0] * on_lim[i, 0]:
                    scale = on_lim[i, 0] / math.sqrt(n2)
                    nx *= scale
                    ny *= scale
                nz = min(max(nz, on_lim[i, 1]), on_lim[i, 2])
            qx, qy, qz = nx * dt + px, ny * dt + py, nz * dt + pz
            # ground contact: the ground holds a vehicle at z = 0 unless it climbs away
            ground = qz >= 0.0 and nz >= 0.0
            if ground:
                qz = 0.0
                nx, ny, nz = 0.0, 0.0, 0.0
                cx, cy, cz = 0.0, 0.0, 0.0
                if grounded:
                    qx, qy = px, py
            power = ((cx * cx + cy * cy) + cz * cz) * 0.05 + 1.0
            power *= hover_w if on else 0.0
            e_used = e_used + power * dt / 3600.0
            h = ((yaw_rate * dt + h) + math.pi) % two_pi - math.pi
            px, py, pz, vx, vy, vz, ax, ay, az = qx, qy, qz, nx, ny, nz, cx, cy, cz
            grounded = ground
        pos[i, 0], pos[i, 1], pos[i, 2] = px, py, pz
        vel[i, 0], vel[i, 1], vel[i, 2] = vx, vy, vz
        acc[i, 0], acc[i, 1], acc[i, 2] = ax, ay, az
        vel_int[i, 0], vel_int[i, 1], vel_int[i, 2] = ix, iy, iz
        yaw[i], on_ground[i], energy[i] = h, grounded, e_used


def warm_up() -> None:
    """Compile the physics kernel now, with the argument types a fleet's steps give it (seconds
    on a fresh numba cache): a simulator that compiled it at its first tick would stop for those
    seconds with its clock running."""
    state = FleetState.on_the_ground(1)
    Stepper(Setpoints.hold(1), QuadParams(), 1.0 / 250, np.zeros(1, dtype=bool)).run(state, np.zeros((1, 3)))


class Stepper:
    """:func:`step` for runs of physics steps (a control tick's five at a time) under one set of
    limits: what the limits give every step is worked out once (here), the set-points and
    motor flags are read at the start of each run, and the steps run compiled
    (:func:`_physics`). The fleet keeps one until the vehicles' limits change."""

    def __init__(self, sp: Setpoints, params: QuadParams, dt: float, motors_on: BoolArray,
                 speed_limits: FloatArray | None = None, land: FloatArray | None = None) -> None:
        self.params, self.dt = params, dt
        n = len(motors_on)
        self.sp, self.motors_on = sp, motors_on
        if speed_limits is None:
            own = np.tile([params.max_speed_xy_m_s, params.max_speed_up_m_s, params.max_speed_down_m_s], (n, 1))
        else:
            own = np.asarray(speed_limits, dtype=float).reshape(n, 3)
        if land is None:
            self.land = np.tile([params.land_speed_m_s, params.land_alt_slow_m, params.land_alt_fast_m], (n, 1))
        else:
            self.land = np.ascontiguousarray(np.asarray(land, dtype=float).reshape(n, 3))
        self.lim = np.column_stack([own[:, 0], -own[:, 1], own[:, 2]])
        self.on_lim = np.column_stack([own[:, 0], -own[:, 1], np.maximum(own[:, 2], self.land[:, 0])])
        a_xy_max = min(params.max_acc_xy_m_s2, GRAVITY * math.tan(math.radians(params.max_tilt_deg)))
        self.integrate = params.vel_i_xy > 0 or params.vel_i_z > 0
        vi_max = params.vel_i_max_m_s2 / np.maximum(np.array([params.vel_i_xy, params.vel_i_z]), 1e-9)
        k = min(1.0, dt / params.attitude_tau_s) if params.attitude_tau_s > 0 else 1.0
        self.par = np.array([params.pos_p, params.vel_p, a_xy_max, params.max_acc_z_m_s2, k, params.drag_per_s,
                             params.vel_i_xy, params.vel_i_z, vi_max[0], vi_max[1],
                             math.radians(params.max_yaw_rate_deg_s), params.hover_power_w])

    def _read_setpoints(self) -> None:
        sp = self.sp
        self.motors = np.ascontiguousarray(self.motors_on, dtype=np.bool_)
        self.sp_pos = np.ascontiguousarray(sp.pos_ned, dtype=float)
        self.has_pos = ~np.isnan(self.sp_pos[:, 0])
        self.ff = np.ascontiguousarray(sp.vel_ned, dtype=float)
        self.has_vel = ~np.isnan(self.ff[:, 0])
        self.any_vel = bool(self.has_vel.any())
        self.descend = np.ascontiguousarray(sp.descend, dtype=np.bool_)
        self.yaw_sp = np.ascontiguousarray(sp.yaw_rad, dtype=float)
        self.has_yaw = ~np.isnan(self.yaw_sp)

    def advance(self, state: FleetState, wind: FloatArray) -> FleetState:
        """One physics step of ``dt`` in wind ``wind`` [m/s, NED] (in place; returns ``state``)."""
        return self.run(state, np.asarray(wind, dtype=float).reshape(1, 3))

    def run(self, state: FleetState, winds: FloatArray) -> FleetState:
        """One physics step per row of ``winds`` (the wind at each [m/s, NED], shape (steps, 3);
        in place; returns ``state``), under the set-points and motor flags as they are now (a
        stepper may run again after they changed: it reads them each time)."""
        self._read_setpoints()
        for name in ("pos_ned", "vel_ned", "acc_ned", "yaw_rad", "energy_used_wh"):
            arr = getattr(state, name)
            if not (isinstance(arr, np.ndarray) and arr.dtype == np.float64 and arr.flags.c_contiguous and arr.flags.writeable):
                setattr(state, name, np.array(arr, dtype=float))
        if not (state.on_ground.dtype == np.bool_ and state.on_ground.flags.c_contiguous and state.on_ground.flags.writeable):
            state.on_ground = np.array(state.on_ground, dtype=np.bool_)
        if not self.integrate:
            vel_int = np.zeros_like(state.vel_ned)  # read as zero, never kept
        else:
            if state.vel_int is None:
                state.vel_int = np.zeros_like(state.vel_ned)
            elif not (state.vel_int.dtype == np.float64 and state.vel_int.flags.c_contiguous and state.vel_int.flags.writeable):
                state.vel_int = np.array(state.vel_int, dtype=float)
            vel_int = state.vel_int
        _physics(state.pos_ned, state.vel_ned, state.acc_ned, state.yaw_rad, state.on_ground, state.energy_used_wh,
                 vel_int, self.sp_pos, self.has_pos, self.ff, self.has_vel, self.any_vel, self.descend, self.yaw_sp,
                 self.has_yaw, self.motors, self.lim, self.on_lim, self.land, np.ascontiguousarray(winds, dtype=float), self.par,
                 self.integrate, self.dt)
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
