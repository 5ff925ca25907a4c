"""What the vehicles can fly: speed limits per axis, and the step caps per iteration they give.

A quadrotor's position controller limits the horizontal speed and the climb and descent rates
separately (PX4: MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_UP, MPC_Z_VEL_MAX_DN; ArduCopter in GUIDED:
WPNAV_SPEED, WPNAV_SPEED_UP, WPNAV_SPEED_DN in cm/s, renamed WP_SPD, WP_SPD_UP, WP_SPD_DN in m/s
by 4.7). A controller step longer than what the vehicle flies in one iteration is a promise the
flight cannot keep: the plan runs ahead of the aircraft. So every step the engine commands lies in

    |step| <= step_cap_m,  |step_xy| <= horizontal x period,  -down x period <= step_z <= up x period

(:class:`StepCaps`), and a step outside it is replaced by the nearest step inside
(:meth:`StepCaps.project`, a Euclidean projection onto that convex set: the same direction as
before when only the norm binds, so missions whose limits never bind plan as they did).

Where the limits come from (:func:`speed_limits`): ``controller.speed_limits`` in the mission
where given, else the autopilot's default for every axis; a flight lowers each axis to the
smallest value its vehicles report at preflight (:func:`from_params`), never above the
mission's. Pure: no sockets, no clock.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from .mission import Mission

__all__ = ("AUTOPILOT_DEFAULTS", "AXES", "PARAM_NAMES", "SpeedLimits", "StepCaps", "caps_summary", "fleet_limits",
           "from_params", "param_names", "speed_limits", "step_caps", "with_speed_limits")

FloatArray = NDArray[np.float64]

AXES = ("horizontal_m_s", "up_m_s", "down_m_s")
"""The three limits, in this order everywhere."""

AUTOPILOT_DEFAULTS: dict[str, tuple[float, float, float]] = {
    # PX4 parameter reference: MPC_XY_VEL_MAX 12, MPC_Z_VEL_MAX_UP 3, MPC_Z_VEL_MAX_DN 1.5 m/s
    "px4": (12.0, 3.0, 1.5),
    # ArduCopter: WPNAV_SPEED 1000, WPNAV_SPEED_UP 250, WPNAV_SPEED_DN 150 cm/s
    "ardupilot": (10.0, 2.5, 1.5),
}
"""Each autopilot's default limits [m/s] (horizontal, up, down)."""

PARAM_NAMES: dict[str, tuple[tuple[tuple[str, float], ...], ...]] = {
    "px4": ((("MPC_XY_VEL_MAX", 1.0),), (("MPC_Z_VEL_MAX_UP", 1.0),), (("MPC_Z_VEL_MAX_DN", 1.0),)),
    # 4.7 names in m/s first, then the older names in cm/s
    "ardupilot": ((("WP_SPD", 1.0), ("WPNAV_SPEED", 0.01)),
                  (("WP_SPD_UP", 1.0), ("WPNAV_SPEED_UP", 0.01)),
                  (("WP_SPD_DN", 1.0), ("WPNAV_SPEED_DN", 0.01))),
}
"""Per autopilot and axis: the parameters that hold the limit, with the factor to m/s."""

MIN_SPEED_M_S = 0.05
"""A parameter below this [m/s] is not taken as a limit (0 means 'unset' for some of them)."""


@dataclass(frozen=True)
class SpeedLimits:
    """Speed limits [m/s]."""

    horizontal_m_s: float
    up_m_s: float
    down_m_s: float

    def as_dict(self) -> dict[str, float]:
        return {k: float(getattr(self, k)) for k in AXES}

    def lower(self, other: Mapping[str, float]) -> SpeedLimits:
        """These limits lowered axis by axis to ``other``'s (missing axes unchanged)."""
        return SpeedLimits(*(min(getattr(self, k), other[k]) if k in other else getattr(self, k) for k in AXES))


def param_names(autopilot: str) -> list[str]:
    """Every parameter :func:`from_params` reads for this autopilot."""
    return [name for axis in PARAM_NAMES[autopilot] for name, _ in axis]


def from_params(autopilot: str, params: Mapping[str, float]) -> tuple[dict[str, float], dict[str, str]]:
    """The limits a vehicle's parameters give [m/s] per axis, and the parameter each came from;
    an axis whose parameters are missing, not finite or below :data:`MIN_SPEED_M_S` is left out."""
    out: dict[str, float] = {}
    src: dict[str, str] = {}
    for axis, names in zip(AXES, PARAM_NAMES[autopilot]):
        for name, factor in names:
            raw = params.get(name)
            if raw is None or not math.isfinite(raw):
                continue
            value = float(raw) * factor
            if value >= MIN_SPEED_M_S:
                out[axis], src[axis] = value, name
                break
    return out, src


def speed_limits(mission: Mission) -> tuple[SpeedLimits, dict[str, str]]:
    """The mission's limits and where each axis comes from: ``controller.speed_limits`` where
    given, else the lowest default of the mission's autopilots."""
    given = mission.controller.speed_limits
    autopilots = sorted({a.autopilot for a in mission.agent_list()}) or ["px4"]
    values = []
    src = {}
    for k, axis in enumerate(AXES):
        v = getattr(given, axis)
        if v is not None:
            values.append(float(v))
            src[axis] = "mission"
        else:
            best = min(autopilots, key=lambda ap: AUTOPILOT_DEFAULTS[ap][k])
            values.append(AUTOPILOT_DEFAULTS[best][k])
            src[axis] = f"{best} default"
    return SpeedLimits(*values), src


def with_speed_limits(mission: Mission, limits: SpeedLimits) -> Mission:
    """The mission with every axis of ``controller.speed_limits`` set (what a flight uses after
    reading its vehicles)."""
    from .mission import SpeedLimitsSpec

    c = mission.controller.model_copy(update={"speed_limits": SpeedLimitsSpec(**limits.as_dict())})
    out = mission.model_copy(update={"controller": c})
    if mission._raw:  # so that a mission derived from this one keeps them
        raw = copy.deepcopy(mission._raw)
        if not isinstance(raw.get("controller"), dict):
            raw["controller"] = {}
        raw["controller"]["speed_limits"] = limits.as_dict()
        out._raw = raw
    return out


def caps_summary(mission: Mission, sources: Mapping[str, str] | None = None) -> dict[str, Any]:
    """What summary.json says of the caps a run used: the speed limits with the source of each
    axis (``sources``, default :func:`speed_limits`'s), and the step caps of one iteration."""
    lim, src = speed_limits(mission)
    return {"speed_limits": {**lim.as_dict(), "source": dict(sources if sources is not None else src)},
            "step_caps_m": step_caps(mission, lim).as_dict()}


@dataclass(frozen=True)
class StepCaps:
    """The longest steps of one iteration [m]: in any direction, horizontally, up and down."""

    norm_m: float
    horizontal_m: float
    up_m: float
    down_m: float

    @property
    def vertical_m(self) -> tuple[float, float]:
        """The largest climb and descent of one step [m], the norm cap included."""
        return min(self.up_m, self.norm_m), min(self.down_m, self.norm_m)

    def scaled(self, factor: float, extra_m: float = 0.0) -> StepCaps:
        """Every cap times ``factor`` plus ``extra_m`` (a tolerance for checking others' steps)."""
        return StepCaps(*(c * factor + extra_m for c in (self.norm_m, self.horizontal_m, self.up_m, self.down_m)))

    def as_dict(self) -> dict[str, float]:
        return {"norm_m": self.norm_m, "horizontal_m": self.horizontal_m, "up_m": self.up_m, "down_m": self.down_m}

    def outside(self, d: FloatArray, tol: float = 1e-9) -> NDArray[np.bool_]:
        """Which steps (rows of ``d``, 2 or 3 columns) break a cap by more than ``tol``.

        (Written out column by column: called three times per engine step, numpy's per-call
        cost was most of it.)"""
        x, y = d[:, 0], d[:, 1]
        r2 = x * x + y * y
        out: NDArray[np.bool_]
        if d.shape[1] > 2:
            z = d[:, 2]
            out = ((r2 + z * z > (self.norm_m + tol) ** 2) | (r2 > (self.horizontal_m + tol) ** 2)
                   | (z > self.up_m + tol) | (z < -self.down_m - tol))
        else:
            out = (r2 > (self.norm_m + tol) ** 2) | (r2 > (self.horizontal_m + tol) ** 2)
        return out

    def project(self, d: FloatArray) -> FloatArray:
        """The nearest step inside the caps to each row of ``d`` (shape (N, 2) or (N, 3)); rows
        already inside are returned unchanged (so projecting twice changes nothing)."""
        out = np.array(d, dtype=float)
        bad = self.outside(out, tol=0.0)
        if not np.any(bad):
            return out
        rows = out[bad]
        xy = rows[:, :2]
        r0 = np.sqrt(np.sum(xy * xy, axis=1))
        z0 = rows[:, 2] if rows.shape[1] > 2 else np.zeros(len(rows))
        r, z = _project_rz(r0, z0, self.norm_m, self.horizontal_m, self.up_m if rows.shape[1] > 2 else math.inf,
                           self.down_m if rows.shape[1] > 2 else math.inf)
        scale = np.where(r0 > 0, r / np.maximum(r0, 1e-300), 0.0)
        rows[:, :2] = xy * scale[:, None]
        if rows.shape[1] > 2:
            rows[:, 2] = z
        out[bad] = rows
        return out

    def shrink(self, d: FloatArray) -> FloatArray:
        """Each step (a row of ``d``, shape (N, 3)) scaled down just into the caps, its direction
        kept (a straight line flown at the speed its slowest axis allows); rows inside unchanged."""
        r = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])
        z = d[:, 2]
        n = np.sqrt(r * r + z * z)
        scale = np.ones(len(d))
        with np.errstate(divide="ignore", invalid="ignore"):
            for length, cap in ((n, self.norm_m), (r, self.horizontal_m), (z, self.up_m), (-z, self.down_m)):
                scale = np.where(length > cap, np.minimum(scale, cap / length), scale)
        out: FloatArray = d * scale[:, None]
        return out

    def regulate(self, dz: FloatArray) -> FloatArray:
        """An altitude regulator's step ``dz`` [m] clipped to the vertical caps."""
        up, down = self.vertical_m
        return np.clip(dz, -down, up)

    def horizontal_budget(self, uz: FloatArray) -> FloatArray:
        """The longest horizontal step beside a vertical one of ``uz`` [m]."""
        return np.minimum(self.horizontal_m, np.sqrt(np.maximum(self.norm_m * self.norm_m - uz * uz, 0.0)))


def _project_rz(r0: FloatArray, z0: FloatArray, big_r: float, h: float, up: float, down: float) -> tuple[FloatArray, FloatArray]:
    """Project the points (r0 >= 0, z0) onto {r^2 + z^2 <= R^2, r <= h, -down <= z <= up}.

    The set is the intersection of a disk and a box. The projection onto one of them is the
    answer when it lies in the other; else the answer lies on both boundaries, at one of the
    (at most four) points where the circle meets the box's sides: the nearest feasible one."""
    tol = 1e-12 * max(big_r, 1.0)

    def feasible(r: FloatArray, z: FloatArray) -> NDArray[np.bool_]:
        ok: NDArray[np.bool_] = (r * r + z * z <= big_r * big_r * (1 + 1e-12) + tol) & (r <= h + tol) & (z <= up + tol) & (z >= -down - tol)
        return ok

    r_box, z_box = np.minimum(r0, h), np.clip(z0, -down, up)
    n = np.sqrt(r0 * r0 + z0 * z0)
    s = np.where(n > big_r, big_r / np.maximum(n, 1e-300), 1.0)
    r_disk, z_disk = r0 * s, z0 * s
    corners: list[tuple[float, float]] = []
    for zc in (up, -down):
        if abs(zc) < big_r:
            corners.append((math.sqrt(big_r * big_r - zc * zc), zc))
    if h < big_r:
        zh = math.sqrt(big_r * big_r - h * h)
        corners += [(h, zh), (h, -zh)]
    cand_r = [r_box, r_disk] + [np.full_like(r0, c[0]) for c in corners]
    cand_z = [z_box, z_disk] + [np.full_like(r0, c[1]) for c in corners]
    best_r, best_z = np.zeros_like(r0), np.zeros_like(r0)  # the origin is always feasible
    best_d = r0 * r0 + z0 * z0
    for k, (cr, cz) in enumerate(zip(cand_r, cand_z)):
        ok = feasible(cr, cz)
        d = (cr - r0) ** 2 + (cz - z0) ** 2
        # the two one-set projections (k < 2) are exact when feasible: a tie with the origin goes to them
        take = ok & ((d <= best_d) if k < 2 else (d < best_d))
        best_r = np.where(take, cr, best_r)
        best_z = np.where(take, cz, best_z)
        best_d = np.where(take, d, best_d)
    return best_r, best_z


def step_caps(mission: Mission, limits: SpeedLimits | None = None) -> StepCaps:
    """The step caps of one iteration: ``controller.step_cap_m`` and the speed limits (the
    mission's, :func:`speed_limits`, unless given) times ``timing.iteration_period_s``."""
    lim = limits if limits is not None else speed_limits(mission)[0]
    period = mission.timing.iteration_period_s
    return StepCaps(float(mission.controller.step_cap_m), lim.horizontal_m_s * period, lim.up_m_s * period,
                    lim.down_m_s * period)


def fleet_limits(mission: Mission, read: Iterable[tuple[int, str, Mapping[str, float]]]) -> tuple[SpeedLimits, dict[str, str], list[str]]:
    """A flight's limits: the mission's (:func:`speed_limits`), lowered per axis to the lowest
    value any vehicle reports. ``read`` holds (vehicle id, autopilot, parameters) per vehicle.
    Returns the limits, each axis's source, and one note per vehicle whose limits could not all
    be read (its axes then stay at the mission's value, a default if the mission gives none)."""
    lim, src = speed_limits(mission)
    notes = []
    for aid, autopilot, params in read:
        got, names = from_params(autopilot, params)
        missing = [a for a in AXES if a not in got]
        if missing:
            want = ", ".join("/".join(n for n, _ in PARAM_NAMES[autopilot][AXES.index(a)]) for a in missing)
            notes.append(f"vehicle {aid}: no speed limit read from {want}: using {src[missing[0]]} for it")
        for axis, value in got.items():
            cur = getattr(lim, axis)
            # a vehicle that reports the value in use confirms it: it becomes the source
            if value < cur or (value == cur and not src[axis].startswith("vehicle")):
                lim = lim.lower({axis: value})
                src[axis] = f"vehicle {aid} {names[axis]}"
    return lim, src, notes
