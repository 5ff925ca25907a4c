"""A fleet of simulated vehicles on one simulation clock (pure: time is passed in).

:class:`Fleet` owns the vectorised physics (:mod:`sim.quad`) and one :class:`~sim.autopilots.Autopilot`
per vehicle. :meth:`Fleet.step` moves simulation time forward in physics steps (250 Hz) and
control ticks (50 Hz), and returns what each vehicle sends. The asyncio server
(:mod:`sim.server`) only carries bytes.

What is the same for many vehicles is done for all of them at once, so a tick of a large fleet
costs little more than its physics:

- **Streams**: the fleet schedules every vehicle's streams in one table (the autopilots say
  which streams at which intervals); the position, attitude and set-point streams are packed
  for all the vehicles due at once (:class:`Block`, records from :mod:`sim.autopilots.core`),
  the rest by each vehicle.
- **Mode logic**: a vehicle in a steady state (flying a set-point or a hold, idle on the
  ground) says until when its update has nothing to do (:meth:`Autopilot.quiet_until`); the
  fleet calls it again at that time, on any message or fault for it, when it touches the
  ground, or when its battery falls to the failsafe's threshold.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from . import codec
from ._jit import jit
from .autopilots import Autopilot, VehicleConfig, create
from .autopilots import core as _core
from .autopilots.core import (
    BATTERY_RTL,
    STREAM_IDS,
    attitude_records,
    global_position_records,
    local_position_records,
    position_target_records,
)
from .codec import MessageSpec, mavlink
from .quad import FleetState, QuadParams, Setpoints, Stepper, Wind, perfect_step, warm_up

__all__ = ("Block", "Fleet", "FleetConfig", "enu_home")

PHYSICS_HZ = 250
CONTROL_HZ = 50


class Block(NamedTuple):
    """One message for several vehicles, packed at once: ``payloads[k]`` (a
    :func:`sim.codec.payload_dtype` record of ``name``) is what vehicle ``rows[k]`` sends."""

    name: str
    rows: list[int]
    payloads: np.ndarray


Outgoing = tuple[int, MessageSpec] | Block
"""What a tick sends: one vehicle's message, or a block of one message for many."""

_COL = {mid: k for k, mid in enumerate(STREAM_IDS)}
_LPN_ID = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
_GPI_ID = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
_ATT_ID = mavlink.MAVLINK_MSG_ID_ATTITUDE
_PTLN_ID = mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED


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

    A vehicle in a fleet is reached through the fleet (:meth:`handle`, :meth:`inject`), which
    then knows to run its mode logic.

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
        self._stepper: Stepper | None = None
        self._touched = True
        """A vehicle's logic ran or it took a message since the limits were last read."""
        self.land: np.ndarray | None = None
        """Each vehicle's landing profile from its parameters (slow speed [m/s], the height it
        applies below, the height above which it descends at its descent limit [m]), shape
        (N, 3), or None when none has one (the airframe's)."""
        self.speed_limits: np.ndarray | None = None
        """Each vehicle's horizontal, climb and descent limits [m/s] from its parameters, shape
        (N, 3) (a vehicle without them: the airframe's), or None when none has any."""
        # when each vehicle's mode logic runs next (-inf: every tick), and what else wakes it
        self._wake = np.full(n, -math.inf)
        self._watch_ground = np.zeros(n, dtype=bool)
        self._watch_battery = np.zeros(n, dtype=bool)
        self._battery_wh = np.array([v.quad.battery_wh for v in cfg.vehicles], dtype=float)
        # the stream table: interval [s] (inf: not sent) and next due time (-inf: at once, inf: never)
        m = len(STREAM_IDS)
        self._period = np.full((n, m), math.inf)
        self._due = np.full((n, m), math.inf)
        self._streams_seen: list[int] = [-1] * n
        self._announcing = [i for i, ap in enumerate(self.autopilots) if ap.announcing]
        # what the packed streams need of each vehicle, refreshed when its logic runs
        self._boot = np.array([ap.boot for ap in self.autopilots], dtype=float)
        self._home = np.array([[v.home_lat_deg, v.home_lon_deg, v.home_alt_m] for v in cfg.vehicles], dtype=float).reshape(n, 3)
        self._ekf_ready = np.array([ap.ekf_ready_at for ap in self.autopilots], dtype=float)
        self._noisy = np.array([v.position_noise_m > 0.0 for v in cfg.vehicles], dtype=bool)
        self._gps_ok = np.ones(n, dtype=bool)
        self._failed = np.zeros(n, dtype=bool)
        if not cfg.perfect:
            warm_up()
        codec.warm_up()
        _core.warm_up()
        _schedule(self._due, self._period, self._failed, now - 1.0)  # compiled now; nothing is due yet

    def __len__(self) -> int:
        return len(self.autopilots)

    # -- stepping ----------------------------------------------------------------------------
    def advance(self, now: float) -> list[tuple[int, MessageSpec]]:
        """:meth:`step`, each block unpacked into its vehicles' messages (their payloads
        packed: ``(name, {"__payload__": bytes})``, which :meth:`sim.codec.Codec.encode` sends)."""
        out: list[tuple[int, MessageSpec]] = []
        for item in self.step(now):
            if isinstance(item, Block):
                out.extend((i, (item.name, {"__payload__": item.payloads[k].tobytes()})) for k, i in enumerate(item.rows))
            else:
                out.append(item)
        return out

    def step(self, now: float) -> list[Outgoing]:
        """Run physics and control up to simulation time ``now``.

        Returns what the vehicles send, in time order: (vehicle index, message) pairs and
        blocks of one message for several vehicles.
        """
        out: list[Outgoing] = []
        dt = self._physics_dt
        while self._next_tick <= now + 1e-12:
            tick = self._next_tick
            self._logic(tick, out)
            self._streams(tick, out)
            self._read_limits()
            if self.cfg.perfect:
                for _ in range(self._steps_per_tick):
                    perfect_step(self.state, self.sp, self.motors)
            else:  # the tick's physics steps at once, under its set-points (the wind drawn step by step)
                winds = self.cfg.wind.velocities(self.rng, dt, self._steps_per_tick)
                if self._stepper is None:  # one per set of limits (it reads the set-points each run)
                    self._stepper = Stepper(self.sp, self.cfg.quad, dt, self.motors, self.speed_limits, self.land)
                self._stepper.run(self.state, winds)
            self.t = tick + self._steps_per_tick * dt
            self._next_tick = tick + self._steps_per_tick * dt
        return out

    def _logic(self, tick: float, out: list[Outgoing]) -> None:
        """The mode logic of every vehicle that has something to do this tick."""
        st = self.state
        due = self._wake <= tick
        due |= self._watch_ground & st.on_ground
        if self._watch_battery.any():
            remaining = np.maximum(0.0, 1.0 - st.energy_used_wh / self._battery_wh)
            due |= self._watch_battery & (remaining < BATTERY_RTL)
        if not due.any():
            return
        rows = np.flatnonzero(due).tolist()
        self._touched = True
        aps = self.autopilots
        for i in rows:
            ap = aps[i]
            for spec in ap.update(tick):
                out.append((i, spec))
            wake = ap.quiet_until()
            self._wake[i] = wake
            flying = wake != -math.inf and ap.armed and not ap.failed
            self._watch_ground[i] = flying
            self._watch_battery[i] = flying and ap.battery_override is None
            self._gps_ok[i] = ap.gps_ok
            self._failed[i] = ap.failed

    def _streams(self, tick: float, out: list[Outgoing]) -> None:
        """Every stream due at ``tick``: the position, attitude and set-point streams packed
        for all their vehicles at once, the others by each vehicle."""
        aps = self.autopilots
        versions = [ap.streams_version for ap in aps]
        if versions != self._streams_seen:
            self._read_streams(versions)
        for i in list(self._announcing):
            ap = aps[i]
            if ap.failed:
                continue
            ap._now = tick
            specs = ap.announcements(tick)
            specs.extend(ap.statustext_queue)
            ap.statustext_queue = []
            out.extend((i, spec) for spec in specs)
            if not ap.announcing:
                self._announcing.remove(i)
        hit = _schedule(self._due, self._period, self._failed, tick)
        if hit is None:
            return
        st = self.state
        estimate = self._gps_ok & (tick >= self._ekf_ready)
        for k in np.flatnonzero(hit.any(axis=0)).tolist():
            mid = STREAM_IDS[k]
            col = hit[:, k]
            if mid == _PTLN_ID:
                col = col & ~np.isnan(self.sp.pos_ned[:, 0])
                packed = col
            elif mid in (_LPN_ID, _GPI_ID):
                col = col & estimate
                packed = col & ~self._noisy
            elif mid == _ATT_ID:
                packed = col
            else:
                packed = None
            if packed is not None and packed.any():
                idx = np.flatnonzero(packed)
                boot = self._boot[idx]
                if mid == _LPN_ID:
                    rec = local_position_records(tick, boot, st.pos_ned[idx], st.vel_ned[idx])
                elif mid == _GPI_ID:
                    rec = global_position_records(tick, boot, self._home[idx], st.pos_ned[idx], st.vel_ned[idx], st.yaw_rad[idx])
                elif mid == _ATT_ID:
                    rec = attitude_records(tick, boot, st.acc_ned[idx], st.yaw_rad[idx])
                else:
                    rec = position_target_records(tick, boot, self.sp.pos_ned[idx])
                out.append(Block(_NAMES[mid], idx.tolist(), rec))
                col = col & ~packed
            for i in np.flatnonzero(col).tolist():
                spec = aps[i].stream_message(mid, tick)
                if spec is not None:
                    out.append((i, spec))

    def _read_streams(self, versions: list[int]) -> None:
        """Each changed vehicle's streams into the table (a stream restarted by
        SET_MESSAGE_INTERVAL is due at once)."""
        for i, v in enumerate(versions):
            if v == self._streams_seen[i]:
                continue
            self._streams_seen[i] = v
            ap = self.autopilots[i]
            row = np.full(len(STREAM_IDS), math.inf)
            for mid, interval in ap.intervals.items():
                k = _COL.get(mid)
                if k is not None:
                    row[k] = interval
            due = self._due[i]
            due[np.isinf(row)] = math.inf  # not sent
            due[np.isinf(self._period[i]) & ~np.isinf(row)] = -math.inf  # started: due at once
            self._period[i] = row
            for mid in ap.stream_restarts:
                k = _COL.get(mid)
                if k is not None:
                    self._due[i, k] = -math.inf
            ap.stream_restarts.clear()

    def _read_limits(self) -> None:
        """Each vehicle flies the speed limits and lands by the profile its parameters say
        (re-read after a PARAM_SET)."""
        if not self._touched:
            return
        self._touched = False
        version = sum(ap.params_version for ap in self.autopilots)
        if version == self._limits_version:
            return
        self._limits_version = version
        self._stepper = None
        q = self.cfg.quad
        self.land = _per_vehicle([ap.land_profile() for ap in self.autopilots],
                                 (q.land_speed_m_s, q.land_alt_slow_m, q.land_alt_fast_m))
        self.speed_limits = _per_vehicle([ap.speed_limits() for ap in self.autopilots],
                                         (q.max_speed_xy_m_s, q.max_speed_up_m_s, q.max_speed_down_m_s))

    # -- the vehicles' inputs ----------------------------------------------------------------
    def handle(self, index: int, msg: Any, now: float) -> list[MessageSpec]:
        """Deliver a received message to vehicle ``index``."""
        self._wake[index] = -math.inf
        self._touched = True
        return self.autopilots[index].handle(msg, now)

    def inject(self, index: int, fault: str, now: float) -> None:
        """Inject a fault into vehicle ``index`` (:meth:`Autopilot.inject`)."""
        self._wake[index] = -math.inf
        self.autopilots[index].inject(fault, now)
        self._gps_ok[index] = self.autopilots[index].gps_ok
        self._failed[index] = self.autopilots[index].failed


@jit
def _schedule(due: np.ndarray, period: np.ndarray, failed: np.ndarray, tick: float) -> np.ndarray | None:
    """Which streams are due at ``tick`` (a failed vehicle's none), each then scheduled one
    interval on (from now, with no burst, if it fell behind); None: none is due."""
    n, m = due.shape
    hit = np.zeros((n, m), dtype=np.bool_)
    anyhit = False
    for i in range(n):
        if failed[i]:
            continue
        for k in range(m):
            d = due[i, k]
            if tick + 1e-9 >= d:
                hit[i, k] = True
                anyhit = True
                nxt = d + period[i, k]
                due[i, k] = nxt if nxt > tick else tick + period[i, k]
    return hit if anyhit else None


_NAMES = {_LPN_ID: "local_position_ned", _GPI_ID: "global_position_int", _ATT_ID: "attitude", _PTLN_ID: "position_target_local_ned"}


def _per_vehicle(own: list[tuple[float, float, float] | None], airframe: tuple[float, float, float]) -> np.ndarray | None:
    """A row per vehicle: its own values, or the airframe's where it has none; None when no
    vehicle has its own (the physics then uses the airframe's for all)."""
    if all(v is None for v in own):
        return None
    return np.array([v if v is not None else airframe for v in own], dtype=float)
