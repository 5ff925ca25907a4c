"""Per-vehicle flight states, tracking-lag detection and the controller watchdog (pure: time is passed in).

:class:`VehicleStateMachine` derives one state per vehicle from its telemetry and from what the
ground station last asked of it; every change is a transition the flight logs.

=============  ===============================================================================
state          meaning
=============  ===============================================================================
unknown        configured, no autopilot heartbeat yet
discovered     heartbeat heard; not ready (no position, no local origin)
healthy        position and local origin known, disarmed: ready to arm
armed          armed, on the ground
airborne       armed and in the air, not (yet) in the ground station's control mode
offboard       in the control mode (PX4 OFFBOARD, ArduPilot GUIDED) and flying: MBC drives it
landing        descending in LAND / RTL because the ground station asked for it
landed         back on the ground and disarmed after a flight
failsafe       in the air in a mode the ground station did not ask for (the autopilot's failsafe,
               a pilot), or reporting a critical / emergency system status
lost           silent longer than ``lost_after_s``, or no valid position for that long after it had
               one; sticky: it is not re-added silently
=============  ===============================================================================

:class:`LagDetector` reports vehicles that do not follow their set-points: after an iteration
period a vehicle should have covered most of the step it was given. :class:`Watchdog` is the
controller's pulse: the ground-station heartbeat and the set-point stream are sent only while it
beats, so a stalled controller lets every vehicle's own failsafe take over.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

import numpy as np

from .protocol import mavlink

__all__ = ("LagDetector", "VState", "VehicleStateMachine", "Watchdog")

CONTROL_MODES = frozenset({"OFFBOARD", "GUIDED"})
LANDING_MODES = frozenset({"LAND", "RTL", "SMART_RTL"})
TROUBLE_STATES = frozenset({mavlink.MAV_STATE_CRITICAL, mavlink.MAV_STATE_EMERGENCY})
"""HEARTBEAT.system_status values that mean the vehicle is in a failsafe."""


class VState(str, Enum):  # noqa: UP042 - a str mixin, kept: StrEnum would change str() of the members
    UNKNOWN = "unknown"
    DISCOVERED = "discovered"
    HEALTHY = "healthy"
    ARMED = "armed"
    AIRBORNE = "airborne"
    OFFBOARD = "offboard"
    LANDING = "landing"
    LANDED = "landed"
    FAILSAFE = "failsafe"
    LOST = "lost"


_FLOWN = frozenset({VState.AIRBORNE, VState.OFFBOARD, VState.LANDING, VState.FAILSAFE})


@dataclass
class VehicleStateMachine:
    """One vehicle's state, updated from its telemetry.

    Args:
        sysid: the vehicle's system id.
        lost_after_s: silence [s] after which the vehicle is lost.
    """

    sysid: int
    lost_after_s: float = 3.0
    state: VState = VState.UNKNOWN
    requested: str | None = None
    """What the ground station last asked: ``"control"`` (OFFBOARD / GUIDED), ``"land"``,
    ``"rtl"``, ``"hold"``, or None (bring-up: take-off modes are expected)."""
    flown: bool = False
    history: list[tuple[float, str, str]] = field(default_factory=list)
    """Transitions: (time, from, to)."""

    def request(self, what: str | None) -> None:
        self.requested = what

    def update(self, tel: Any, now: float) -> tuple[VState, VState] | None:
        """Derive the state from ``tel`` (a :class:`~mbc_gcs.telemetry.VehicleTelemetry` or
        None); returns ``(old, new)`` on a transition, None otherwise."""
        new = self._derive(tel, now)
        if new is self.state:
            return None
        old, self.state = self.state, new
        if new in _FLOWN:
            self.flown = True
        self.history.append((now, old.value, new.value))
        return old, new

    def _derive(self, tel: Any, now: float) -> VState:
        if self.state is VState.LOST:
            return VState.LOST
        if tel is None or tel.heartbeat_t is None:
            return VState.UNKNOWN
        if tel.age(now) > self.lost_after_s:
            return VState.LOST
        if tel.pos_t is not None and now - tel.pos_t > self.lost_after_s:
            return VState.LOST  # no valid fresh position: as good as silent
        if not tel.armed:
            if self.flown:
                return VState.LANDED
            return VState.HEALTHY if tel.pos_ned is not None and tel.origin is not None else VState.DISCOVERED
        if tel.landed:
            # armed on the ground: before take-off, or touched down and not yet disarmed
            return VState.LANDING if self.flown else VState.ARMED
        critical = tel.system_status in TROUBLE_STATES
        if self.requested in ("land", "rtl"):
            # still in the control mode: the command is on its way
            return VState.LANDING if tel.mode in LANDING_MODES | CONTROL_MODES else VState.FAILSAFE
        if self.requested == "hold":
            return VState.AIRBORNE
        if self.requested == "control":
            if critical or tel.mode not in CONTROL_MODES:
                return VState.FAILSAFE
            return VState.OFFBOARD
        if critical:
            return VState.FAILSAFE
        return VState.OFFBOARD if tel.mode in CONTROL_MODES else VState.AIRBORNE


@dataclass
class LagDetector:
    """Reports vehicles that fall behind their set-points.

    After each iteration the distance between a vehicle's measured position and the target it
    was given one iteration before is compared with that target's step: a vehicle lags when it
    is still more than ``fraction`` of the step (and more than ``tolerance_m``) away, i.e. it
    hardly moved towards its target or moved away, for ``iterations`` iterations in a row; it has
    caught up after as many iterations back inside. A vehicle slower than the step cap (climbing
    at 3 m/s towards 5 m steps) is not lagging; one that holds, or follows late, is.

    Args:
        n: number of agents.
    """

    n: int
    tolerance_m: float = 1.0
    fraction: float = 0.9
    iterations: int = 3
    _prev_target: np.ndarray | None = None
    _prev_step: np.ndarray | None = None
    _over: np.ndarray = field(init=False)
    _under: np.ndarray = field(init=False)
    lagging: np.ndarray = field(init=False)
    error_m: np.ndarray = field(init=False)
    """The latest tracking error per agent [m] (NaN before the first comparison)."""

    def __post_init__(self) -> None:
        self._over = np.zeros(self.n, dtype=int)
        self._under = np.zeros(self.n, dtype=int)
        self.lagging = np.zeros(self.n, dtype=bool)
        self.error_m = np.full(self.n, math.nan)

    def update(self, measured: np.ndarray, targets: np.ndarray, active: np.ndarray) -> tuple[list[int], list[int]]:
        """Feed the measured positions and the new targets (agent rows); returns the agent
        indices that started lagging and those that caught up at this iteration."""
        started: list[int] = []
        caught: list[int] = []
        if self._prev_target is not None and self._prev_step is not None:
            err = np.linalg.norm(measured - self._prev_target, axis=1)
            self.error_m = np.where(active, err, math.nan)
            over = active & (err > np.maximum(self.tolerance_m, self.fraction * self._prev_step))
            self._over = np.where(over, self._over + 1, 0)
            self._under = np.where(over | ~active, 0, self._under + 1)
            for k in np.flatnonzero(~self.lagging & (self._over >= self.iterations)):
                self.lagging[k] = True
                started.append(int(k))
            for k in np.flatnonzero(self.lagging & ((self._under >= self.iterations) | ~active)):
                self.lagging[k] = False
                caught.append(int(k))
        self._prev_target = np.array(targets, dtype=float)
        self._prev_step = np.linalg.norm(self._prev_target - measured, axis=1)
        return started, caught


@dataclass
class Watchdog:
    """The controller's pulse. Until armed it is always healthy (bring-up, landing); once armed,
    healthy while the controller beat within ``timeout_s``."""

    timeout_s: float
    armed: bool = False
    last_beat: float = -math.inf

    def arm(self, now: float) -> None:
        self.armed = True
        self.last_beat = now

    def disarm(self) -> None:
        self.armed = False

    def beat(self, now: float) -> None:
        self.last_beat = now

    def healthy(self, now: float) -> bool:
        return not self.armed or now - self.last_beat <= self.timeout_s
