"""A fleet of simulated vehicles on one simulation clock (pure: time is passed in).

:class:`Fleet` owns the vectorised physics (:mod:`sim.quad`) and one :class:`~sim.autopilots.Autopilot`
per vehicle. :meth:`Fleet.advance` moves simulation time forward in physics steps (250 Hz) and
control ticks (50 Hz), and returns what each vehicle sends. The asyncio server
(:mod:`sim.server`) only carries bytes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .autopilots import Autopilot, VehicleConfig, create
from .codec import MessageSpec, mavlink
from .quad import FleetState, QuadParams, Setpoints, Stepper, Wind, perfect_step, warm_up

__all__ = ("Fleet", "FleetConfig", "enu_home")

PHYSICS_HZ = 250
CONTROL_HZ = 50

_LPN = np.dtype([("t", "<u4"), ("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("vx", "<f4"), ("vy", "<f4"), ("vz", "<f4")])
"""LOCAL_POSITION_NED's payload in wire order (32: time_boot_ms, x, y, z, vx, vy, vz)."""


def enu_home(
    origin_lat: float, origin_lon: float, origin_alt: float, east_m: float, north_m: float, up_m: float
) -> tuple[float, float, float]:
    """The latitude, longitude [deg] and altitude [m AMSL] of an ENU offset from an origin."""
    r = 6378137.0
    lat = origin_lat + math.degrees(north_m / r)
    lon = origin_lon + math.degrees(east_m / (r * math.cos(math.radians(origin_lat))))
    return lat, lon, origin_alt + up_m


@dataclass
class FleetConfig:
    """The fleet's vehicles and shared conditions."""

    vehicles: list[VehicleConfig]
    quad: QuadParams = field(default_factory=QuadParams)
    wind: Wind = field(default_factory=Wind)
    perfect: bool = False
    """Perfect tracking (a fast test double) instead of the dynamics."""
    seed: int = 0

    def __post_init__(self) -> None:
        ids = [v.sysid for v in self.vehicles]
        bad = [i for i in ids if not 1 <= i <= 254]
        if bad:
            raise ValueError(f"MAVLink system ids are 1-254 (255 is the ground station's): {bad[:5]}")
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ValueError(f"system ids used twice: {dup[:5]}")


class Fleet:
    """N vehicles stepped together.

    Args:
        cfg: the fleet.
        now: the simulation time at boot [s].
    """

    def __init__(self, cfg: FleetConfig, now: float = 0.0) -> None:
        n = len(cfg.vehicles)
        self.cfg = cfg
        self.state = FleetState.on_the_ground(n)
        self.sp = Setpoints.hold(n)
        self.motors = np.zeros(n, dtype=bool)
        self.autopilots: list[Autopilot] = [create(v, self.state, self.sp, self.motors, i, now) for i, v in enumerate(cfg.vehicles)]
        self.t = now
        self._physics_dt = 1.0 / PHYSICS_HZ
        self._steps_per_tick = PHYSICS_HZ // CONTROL_HZ
        self._next_tick = now
        self.rng = np.random.default_rng(cfg.seed)
        self._limits_version = -1
        self.land: np.ndarray | None = None
        """Each vehicle's landing profile from its parameters (slow speed [m/s], the height it
        applies below, the height above which it descends at its descent limit [m]), shape
        (N, 3), or None when none has one (the airframe's)."""
        self.speed_limits: np.ndarray | None = None
        """Each vehicle's horizontal, climb and descent limits [m/s] from its parameters, shape
        (N, 3) (a vehicle without them: the airframe's), or None when none has any."""
        if not cfg.perfect:
            warm_up()

    def __len__(self) -> int:
        return len(self.autopilots)

    def advance(self, now: float) -> list[tuple[int, MessageSpec]]:
        """Run physics and control up to simulation time ``now``.

        Returns (vehicle index, message) pairs to send, in time order.
        """
        out: list[tuple[int, MessageSpec]] = []
        dt = self._physics_dt
        while self._next_tick <= now + 1e-12:
            tick = self._next_tick
            self.state.snapshot = (self.state.pos_ned.tolist(), self.state.vel_ned.tolist())
            append = out.append
            bulk = self._bulk_local_position(tick, out)
            for i, ap in enumerate(self.autopilots):
                for spec in ap.update(tick):
                    append((i, spec))
                for spec in ap.telemetry(tick, skip_local_position=i in bulk):
                    append((i, spec))
            self._read_limits()
            if self.cfg.perfect:
                for _ in range(self._steps_per_tick):
                    perfect_step(self.state, self.sp, self.motors)
            else:  # the tick's physics steps at once, under its set-points (the wind drawn step by step)
                winds = self.cfg.wind.velocities(self.rng, dt, self._steps_per_tick)
                Stepper(self.sp, self.cfg.quad, dt, self.motors, self.speed_limits, self.land).run(self.state, winds)
            self.state.snapshot = None
            self.t = tick + self._steps_per_tick * dt
            self._next_tick = tick + self._steps_per_tick * dt
        return out

    def _read_limits(self) -> None:
        """Each vehicle flies the speed limits and lands by the profile its parameters say
        (re-read after a PARAM_SET)."""
        version = sum(ap.params_version for ap in self.autopilots)
        if version == self._limits_version:
            return
        self._limits_version = version
        q = self.cfg.quad
        self.land = _per_vehicle([ap.land_profile() for ap in self.autopilots],
                                 (q.land_speed_m_s, q.land_alt_slow_m, q.land_alt_fast_m))
        self.speed_limits = _per_vehicle([ap.speed_limits() for ap in self.autopilots],
                                         (q.max_speed_xy_m_s, q.max_speed_up_m_s, q.max_speed_down_m_s))

    def _bulk_local_position(self, tick: float, out: list[tuple[int, MessageSpec]]) -> set[int]:
        """LOCAL_POSITION_NED for every vehicle that streams it at the control rate, packed from
        the fleet arrays at once (the same payload the per-vehicle path builds, tested).

        Returns the vehicles served, which skip the stream in their own telemetry this tick.
        """
        period = self._steps_per_tick * self._physics_dt
        idx = [
            i
            for i, ap in enumerate(self.autopilots)
            if (iv := ap.intervals.get(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED)) is not None and abs(iv - period) < 1e-9 and not ap.failed
            and ap.gps_ok and tick >= ap.ekf_ready_at and ap.cfg.position_noise_m <= 0.0
        ]
        if not idx:
            return set()
        rows = np.asarray(idx)
        rec = np.empty(len(idx), dtype=_LPN)
        boot = np.fromiter((self.autopilots[i].boot for i in idx), dtype=float, count=len(idx))
        rec["t"] = (np.maximum(tick - boot, 0.0) * 1000).astype(np.uint64) & 0xFFFFFFFF
        pos = self.state.pos_ned[rows]
        vel = self.state.vel_ned[rows]
        rec["x"], rec["y"], rec["z"] = pos[:, 0], pos[:, 1], pos[:, 2]
        rec["vx"], rec["vy"], rec["vz"] = vel[:, 0], vel[:, 1], vel[:, 2]
        raw = rec.tobytes()
        size = _LPN.itemsize
        for k, i in enumerate(idx):
            out.append((i, ("local_position_ned", {"__payload__": raw[k * size : (k + 1) * size]})))
        return set(idx)

    def handle(self, index: int, msg: Any, now: float) -> list[MessageSpec]:
        """Deliver a received message to vehicle ``index``."""
        return self.autopilots[index].handle(msg, now)


def _per_vehicle(own: list[tuple[float, float, float] | None], airframe: tuple[float, float, float]) -> np.ndarray | None:
    """A row per vehicle: its own values, or the airframe's where it has none; None when no
    vehicle has its own (the physics then uses the airframe's for all)."""
    if all(v is None for v in own):
        return None
    return np.array([v if v is not None else airframe for v in own], dtype=float)
