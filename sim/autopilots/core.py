"""What every simulated autopilot does, whatever its personality (sans-IO).

:class:`Autopilot` is the shared core: parameters, commands and their ACKs, set-point acceptance,
the arming checks, the streams asked for (the fleet schedules them), battery, failsafes on GPS
and battery, the landed detection and the packing of every telemetry message (the position,
attitude and set-point messages as records that the fleet packs for many vehicles at once).
What differs between PX4 and ArduPilot (modes and their encodings, arming and take-off rules, the
frames accepted, fence parameters, the data-link and offboard failsafes, status texts, default
streams, parameter names) is left to one subclass per personality (:mod:`sim.autopilots.px4`,
:mod:`sim.autopilots.ardupilot`), which fills in the class attributes and the few hooks below. The core never asks which personality it
is: a mode is a ``(main, sub)`` pair and the subclass says which pair means hold, land, RTL,
offboard or take-off.

The autopilot writes its row of the fleet's set-points and motor flags; :mod:`sim.quad` moves
the fleet. Time is passed in (simulation seconds); nothing here reads a clock or touches a
socket. MAVLink numbers come from pymavlink's dialect module (``mavlink.*``).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from .._jit import jit
from ..codec import MessageSpec, mavlink, payload_dtype
from ..quad import FleetState, QuadParams, Setpoints

__all__ = ("ACCEPTED", "DENIED", "FAILED", "IN_PROGRESS", "STREAM_IDS", "TEMPORARILY_REJECTED", "UNSUPPORTED", "Autopilot", "Mode",
           "VehicleConfig", "attitude_records", "global_position_records", "local_position_records", "position_target_records")

EARTH_RADIUS_M = 6378137.0
UINT16_MAX = 65535

FORCE_MAGIC = 21196
"""MAV_CMD_COMPONENT_ARM_DISARM param2 that forces arming/disarming (common.xml names it only in
the command's description, pymavlink has no constant for it)."""

SENSORS_PRESENT = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_PREARM_CHECK
)
SENSORS_ALWAYS_HEALTHY = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
)

CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)
"""What AUTOPILOT_VERSION announces (no FTP, no missions)."""

TM_POSITION = (
    mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE
)
TM_VELOCITY = (
    mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE
)
TM_POSITION_ONLY = (
    TM_VELOCITY | mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
)
"""The type mask POSITION_TARGET_LOCAL_NED reports: position and yaw used, the rest ignored."""

OFFSET_FRAMES = (mavlink.MAV_FRAME_LOCAL_OFFSET_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED)
AMSL_FRAMES = (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT)

# MAV_RESULT, typed (pymavlink's module is untyped)
ACCEPTED: int = mavlink.MAV_RESULT_ACCEPTED
TEMPORARILY_REJECTED: int = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
DENIED: int = mavlink.MAV_RESULT_DENIED
UNSUPPORTED: int = mavlink.MAV_RESULT_UNSUPPORTED
FAILED: int = mavlink.MAV_RESULT_FAILED
IN_PROGRESS: int = mavlink.MAV_RESULT_IN_PROGRESS

BATTERY_RTL = 0.12
"""Below this battery fraction a flying vehicle returns (the low-battery failsafe)."""
BATTERY_LAND = 0.07
"""Below this it lands where it is."""

MAX_SETPOINT_M = 1.0e5
"""Set-points farther than this from home are rejected as garbage [m]."""

Mode = tuple[int, int]
"""A flight mode as (main, sub): PX4's custom main and sub mode, ArduCopter's mode number and 0."""


@dataclass
class VehicleConfig:
    """One simulated vehicle."""

    sysid: int = 1
    """MAVLink system id (1-250)."""
    autopilot: str = "px4"
    """Personality: a name in :data:`sim.autopilots.PERSONALITIES` ('px4', 'ardupilot')."""
    home_lat_deg: float = 47.397742
    home_lon_deg: float = 8.545594
    home_alt_m: float = 488.0
    """Home altitude [m AMSL]."""
    quad: QuadParams = field(default_factory=QuadParams)
    ekf_delay_s: float | None = None
    """Seconds from boot until the position estimate is ready (default: the personality's)."""
    position_noise_m: float = 0.0
    """Standard deviation of the reported position noise [m]."""
    seed: int = 0
    params: dict[str, float] = field(default_factory=dict)
    """Parameter overrides."""


def _finite(*values: float) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


class Autopilot:
    """One simulated autopilot: the shared core of every personality.

    Args:
        cfg: the vehicle.
        fleet, setpoints, motors: the fleet arrays this vehicle's row lives in (default: its own
            single-row arrays).
        index: the row.
        now: boot time [s, simulation clock].
    """

    # -- what a personality declares ---------------------------------------------------------
    name: ClassVar[str] = ""
    """The registry name (``VehicleConfig.autopilot``)."""
    mav_autopilot: ClassVar[int] = mavlink.MAV_AUTOPILOT_GENERIC
    """HEARTBEAT.autopilot."""
    default_params: ClassVar[dict[str, float]] = {}
    sysid_param: ClassVar[str] = ""
    """The parameter that holds the system id."""
    default_ekf_delay_s: ClassVar[float] = 1.0
    default_rates_hz: ClassVar[dict[int, float]] = {mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0}
    """The streams sent from boot: message id -> rate [Hz]."""
    local_frames: ClassVar[tuple[int, ...]] = (mavlink.MAV_FRAME_LOCAL_NED,)
    """Frames SET_POSITION_TARGET_LOCAL_NED is obeyed in."""
    global_frames: ClassVar[tuple[int, ...]] = (mavlink.MAV_FRAME_GLOBAL_INT,)
    """Frames SET_POSITION_TARGET_GLOBAL_INT is obeyed in."""
    refused: ClassVar[int] = mavlink.MAV_RESULT_DENIED
    """The result of a command refused in the vehicle's current state."""
    flight_sw_version: ClassVar[int] = 0
    texts: ClassVar[dict[str, str]] = {}
    """Status texts by situation: no_estimate, outside_fence, low_battery, armed, disarm_in_air,
    disarmed, idle_disarm, landed_disarm."""
    pre_takeoff_disarm_param: ClassVar[str] = ""
    """Seconds armed on the ground without a take-off before the vehicle disarms."""
    initial_mode: ClassVar[Mode] = (0, 0)
    mode_hold: ClassVar[Mode] = (0, 0)
    """The mode the vehicle brakes and holds in (failsafes, ``hold``)."""
    hold_modes: ClassVar[frozenset[Mode]] = frozenset()
    """Modes that hold the position where they were entered."""
    mode_land: ClassVar[Mode] = (0, 0)
    mode_rtl: ClassVar[Mode] = (0, 0)
    mode_offboard: ClassVar[Mode] = (0, 0)
    """The mode in which set-points from the ground station are flown (PX4 OFFBOARD, ArduPilot GUIDED)."""
    mode_takeoff: ClassVar[Mode | None] = None
    """A mode of its own for the take-off climb, if the autopilot has one."""
    mode_names: ClassVar[dict[Mode, str]] = {}
    sitl_layout: ClassVar[str] = "udp-server"
    """The port layout of this autopilot's SITL, which ``sim`` copies by default (sim.server)."""

    def __init__(
        self,
        cfg: VehicleConfig,
        fleet: FleetState | None = None,
        setpoints: Setpoints | None = None,
        motors: np.ndarray | None = None,
        index: int = 0,
        now: float = 0.0,
    ) -> None:
        self.cfg = cfg
        self.fleet = fleet if fleet is not None else FleetState.on_the_ground(1)
        self.sp = setpoints if setpoints is not None else Setpoints.hold(1)
        self.motors = motors if motors is not None else np.zeros(1, dtype=bool)
        self.i = index
        self.boot = now
        self.rng = np.random.default_rng(cfg.seed + 7919 * cfg.sysid)
        self.params: dict[str, float] = dict(self.default_params)
        self.params[self.sysid_param] = float(cfg.sysid)
        self.params.update(cfg.params)
        self.params_version = 0
        """Counts PARAM_SETs taken (the fleet re-reads the speed limits when it changes)."""
        self.ekf_ready_at = now + (cfg.ekf_delay_s if cfg.ekf_delay_s is not None else self.default_ekf_delay_s)
        self._now = now
        self.armed = False
        self.armed_at = 0.0
        self.landed_at: float | None = None
        self.taken_off = False
        self._takeoff_started = now
        self._enter_mode(*self.initial_mode)
        self.hold_ned: tuple[float, float, float] | None = None
        self.takeoff_alt_m = 0.0
        self.rtl_phase = 0
        self._rtl_alt = 0.0
        # set-points from the GCS
        self.target: dict[str, Any] | None = None
        self.target_time = -math.inf
        self.sp_times: deque[float] = deque(maxlen=64)
        # links
        self.gcs_heartbeat_at: float | None = None
        self.gcs_lost = False
        self.offboard_lost = False
        # faults
        self.gps_ok = True
        self.failed = False
        self.battery_override: float | None = None
        # streams: message id -> interval [s]; the fleet schedules them (sim.fleet)
        self._intervals: dict[int, float] = {mid: 1.0 / hz for mid, hz in self.default_rates_hz.items()}
        self.streams_version = 0
        """Counts changes of :attr:`intervals` (the fleet re-reads them when it changes)."""
        self.stream_restarts: set[int] = set()
        """Streams whose schedule starts again (due at once), taken by the fleet."""
        self.statustext_queue: list[MessageSpec] = []
        self.in_progress: tuple[int, int, int, float] | None = None
        """A command answered IN_PROGRESS that completes later: (command, sysid, compid, since)."""
        self.announcing = True
        """:meth:`announcements` has something left to say."""
        self._last_sp: tuple[Any, ...] | None = None
        self._sp_written = False
        self._settled = False
        """The last update changed nothing (no text, no reply, the same set-point)."""
        self.home_ned = (0.0, 0.0, 0.0)
        """Home in the local frame (the origin is where the vehicle booted, ``cfg.home_*``). Both
        autopilots move home to where the vehicle arms; PX4 also to where it lands."""

    @property
    def intervals(self) -> dict[int, float]:
        """The streams sent: message id -> interval [s]. Change it by assigning a new dict (or
        through :meth:`handle`), so the fleet sees the change."""
        return self._intervals

    @intervals.setter
    def intervals(self, value: dict[int, float]) -> None:
        self._intervals = dict(value)
        self.streams_version += 1

    # -- the hooks a personality fills in ----------------------------------------------------
    def custom_mode(self) -> int:
        """HEARTBEAT.custom_mode of the current mode."""
        raise NotImplementedError

    def decode_custom_mode(self, custom_mode: int) -> Mode:
        """The mode a SET_MODE's custom_mode asks for."""
        raise NotImplementedError

    def request_mode(self, msg: Any, mode: Mode, now: float) -> int:
        """A ground station asks for ``mode``: switch (or not) and return the MAV_RESULT."""
        raise NotImplementedError

    def takeoff(self, p: list[float], now: float) -> int:
        """MAV_CMD_NAV_TAKEOFF with params ``p``: the personality's rules, then :meth:`_start_takeoff`."""
        raise NotImplementedError

    speed_params: ClassVar[tuple[tuple[str, float], ...]] = ()
    """The parameters that limit the horizontal speed, the climb and the descent rate, each with
    its factor to m/s."""

    def speed_limits(self) -> tuple[float, float, float] | None:
        """(horizontal, climb, descent) [m/s] from the parameters; None when one is missing or
        not positive (the airframe's own limits apply)."""
        out = self._scaled_params(self.speed_params)
        if out is None or not all(v > 0 for v in out):
            return None
        return out

    land_params: ClassVar[tuple[tuple[str, float], ...]] = ()
    """The parameters of a landing's descent, each with its factor to m/s or m: the slow speed
    close to the ground, the height below which it applies, the height above which the
    landing descends at the descent limit."""

    def land_profile(self) -> tuple[float, float, float] | None:
        """(slow speed [m/s], below [m], fast above [m]) from the parameters; None when one is
        missing or out of order (the airframe's own profile applies)."""
        out = self._scaled_params(self.land_params)
        if out is None or not out[0] > 0 or out[1] < 0 or out[1] > out[2]:
            return None
        return out

    def _scaled_params(self, specs: tuple[tuple[str, float], ...]) -> tuple[float, float, float] | None:
        """Three parameters, each times its factor; None unless there are three, all set and finite."""
        out = []
        for name, factor in specs:
            v = self.params.get(name)
            if v is None or not _finite(v):
                return None
            out.append(v * factor)
        return (out[0], out[1], out[2]) if len(out) == 3 else None

    def fence_limits(self) -> tuple[float, float]:
        """(radius from home, ceiling) [m]; 0 means no limit."""
        raise NotImplementedError

    def fence_enabled(self) -> bool:
        return True

    def rtl_alt_m(self) -> float:
        raise NotImplementedError

    def arm_refusal(self, now: float) -> tuple[int, str] | None:
        """A personality's own reason not to arm, as (MAV_RESULT, text), or None."""
        return None

    def counts_gcs_heartbeat(self, msg: Any) -> bool:
        """Whether a ground station's HEARTBEAT feeds the data-link failsafe."""
        return True

    def datalink_timeout_s(self) -> float:
        raise NotImplementedError

    def datalink_lost(self, prefix: str) -> None:
        """The data-link failsafe's action."""
        raise NotImplementedError

    def offboard_failsafe(self, now: float) -> None:
        """Checked every update while armed in the control mode (PX4: set-point stream loss in OFFBOARD)."""

    def offboard_deadline(self) -> float:
        """The simulation time after which :meth:`offboard_failsafe` may act, with no new
        set-point (inf: it never acts on time alone)."""
        return math.inf

    def progress(self, now: float) -> list[MessageSpec]:
        """Called each update while :attr:`in_progress` is set: finish (or fail) the command and
        clear it, returning its final COMMAND_ACK (PX4: OFFBOARD once the stream lasted a second)."""
        self.in_progress = None
        return []

    def landed_disarm_delay_s(self) -> float:
        raise NotImplementedError

    def after_landed_disarm(self) -> None:
        """What the autopilot does once it disarmed after landing."""

    def on_target(self) -> None:
        """A set-point was accepted."""

    def interval_ignored(self, mid: int) -> bool:
        """A SET_MESSAGE_INTERVAL that is accepted but has no effect."""
        return False

    def announcements(self, now: float) -> list[MessageSpec]:
        """Messages the autopilot sends once, unasked, when they become true: checked each
        telemetry tick while :attr:`announcing` is true (the personality clears it when done)."""
        self.announcing = False
        return []

    # -- state -------------------------------------------------------------------------------
    @property
    def pos_ned(self) -> np.ndarray:
        row: np.ndarray = self.fleet.pos_ned[self.i]
        return row

    @property
    def vel_ned(self) -> np.ndarray:
        row: np.ndarray = self.fleet.vel_ned[self.i]
        return row

    @property
    def on_ground(self) -> bool:
        return bool(self.fleet.on_ground[self.i])

    @property
    def estimate_ok(self) -> bool:
        return self.gps_ok and self._now >= self.ekf_ready_at

    def mode_name(self) -> str:
        """A readable mode name."""
        return self.mode_names.get(self.mode, f"MODE{self.main}.{self.sub}" if self.sub else f"MODE{self.main}")

    def _text(self, severity: int, text: str) -> None:
        self.statustext_queue.append(("statustext", {"severity": severity, "text": text[:50].encode()}))

    def _ack(self, msg: Any, command: int, result: int, progress: int = 0) -> MessageSpec:
        return (
            "command_ack",
            {"command": command, "result": result, "progress": progress, "target_system": msg.get_srcSystem(),
             "target_component": msg.get_srcComponent()},
        )

    def _enter_mode(self, main: int, sub: int) -> None:
        """The mode and what it means, worked out once per change (the control loop reads these
        flags 50 times a second per vehicle)."""
        self.main, self.sub = main, sub
        mode = self.mode = (main, sub)
        self._holding = mode in self.hold_modes
        self._offboard = mode == self.mode_offboard
        self._landing = mode == self.mode_land
        self._returning = mode == self.mode_rtl
        self._taking_off = mode == self.mode_takeoff

    def _set_mode(self, main: int, sub: int = 0, reason: str = "") -> None:
        if (main, sub) == self.mode:
            return
        self._enter_mode(main, sub)
        self.rtl_phase = 0
        if self._holding:
            p = self.pos_ned
            self.hold_ned = (float(p[0]), float(p[1]), float(p[2]))
        self._text(mavlink.MAV_SEVERITY_INFO, f"{reason}{self.mode_name()}" if reason else f"Mode: {self.mode_name()}")

    def _hold(self, reason: str = "") -> None:
        self._set_mode(*self.mode_hold, reason=reason)

    def _land(self, reason: str = "") -> None:
        self._set_mode(*self.mode_land, reason=reason)

    def _rtl(self, reason: str = "") -> None:
        self._set_mode(*self.mode_rtl, reason=reason)

    def _move_home(self) -> None:
        p = self.pos_ned
        self.home_ned = (float(p[0]), float(p[1]), float(p[2]))

    def _disarm(self, reason: str) -> None:
        if self.armed:
            self.armed = False
            self.motors[self.i] = False
            self.taken_off = False
            self._text(mavlink.MAV_SEVERITY_INFO, reason)

    def _inside_fence(self, ned: tuple[float, float, float] | np.ndarray) -> bool:
        if not self.fence_enabled():
            return True
        rmax, amax = self.fence_limits()
        r = math.hypot(ned[0], ned[1])
        return (rmax <= 0 or r <= rmax) and (amax <= 0 or -ned[2] <= amax)

    def _clamp_fence(self, ned: tuple[float, float, float]) -> tuple[float, float, float]:
        n, e, d = ned
        rmax, amax = self.fence_limits()
        r = math.hypot(n, e)
        if rmax > 0 and r > rmax:
            n, e = n * rmax / r, e * rmax / r
        if amax > 0 and -d > amax:
            d = -amax
        return (n, e, min(d, 0.0))

    def global_to_ned(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        """Flat-earth north/east [m] of a point from the local origin (where the vehicle booted)."""
        c = self.cfg
        north = math.radians(lat_deg - c.home_lat_deg) * EARTH_RADIUS_M
        east = math.radians(lon_deg - c.home_lon_deg) * EARTH_RADIUS_M * math.cos(math.radians(c.home_lat_deg))
        return north, east

    def ned_to_global(self, north: float, east: float) -> tuple[float, float]:
        c = self.cfg
        lat = c.home_lat_deg + math.degrees(north / EARTH_RADIUS_M)
        lon = c.home_lon_deg + math.degrees(east / (EARTH_RADIUS_M * math.cos(math.radians(c.home_lat_deg))))
        return lat, lon

    def battery_remaining(self) -> float:
        """Remaining battery fraction 0..1."""
        if self.battery_override is not None:
            return self.battery_override
        used = float(self.fleet.energy_used_wh[self.i])
        return max(0.0, 1.0 - used / self.cfg.quad.battery_wh)

    # -- faults ------------------------------------------------------------------------------
    def inject(self, fault: str, now: float) -> None:
        """Inject a fault: 'gps_loss', 'gps_restore', 'low_battery', 'failure'."""
        self._now = now
        if fault == "gps_loss":
            self.gps_ok = False
            self._text(mavlink.MAV_SEVERITY_CRITICAL, "GPS lost: position estimate invalid")
        elif fault == "gps_restore":
            self.gps_ok = True
        elif fault == "low_battery":
            self.battery_override = 0.1
        elif fault == "failure":
            self.failed = True
            self.armed = False
            self.motors[self.i] = False
        else:
            raise ValueError(f"unknown fault {fault!r}")

    # -- incoming ----------------------------------------------------------------------------
    def handle(self, msg: Any, now: float) -> list[MessageSpec]:
        """React to one received message; returns the replies."""
        self._now = now
        if self.failed:
            return []
        fn: Callable[[Any, float], list[MessageSpec]] | None = getattr(self, f"_on_{msg.get_type().lower()}", None)
        if fn is None:
            return []
        try:
            out = fn(msg, now)
        except (ValueError, OverflowError, TypeError):  # hostile field values: ignore the message
            out = []
        if self.statustext_queue:
            out.extend(self.statustext_queue)
            self.statustext_queue = []
        return out

    def _for_me(self, msg: Any) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.cfg.sysid) and tc in (0, mavlink.MAV_COMP_ID_AUTOPILOT1)

    def _on_heartbeat(self, msg: Any, now: float) -> list[MessageSpec]:
        if msg.type == mavlink.MAV_TYPE_GCS and self.counts_gcs_heartbeat(msg):
            self.gcs_heartbeat_at = now
            if self.gcs_lost:
                self.gcs_lost = False
                self._text(mavlink.MAV_SEVERITY_INFO, "Data link regained")
        return []

    def _on_command_long(self, msg: Any, now: float) -> list[MessageSpec]:
        if not self._for_me(msg):
            return []
        p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        return self._command(msg, int(msg.command), p, now)

    def _on_command_int(self, msg: Any, now: float) -> list[MessageSpec]:
        if not self._for_me(msg):
            return []
        p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z]
        return self._command(msg, int(msg.command), p, now)

    def _command(self, msg: Any, cmd: int, p: list[float], now: float) -> list[MessageSpec]:
        try:
            return self._command_inner(msg, cmd, p, now)
        except (ValueError, OverflowError, TypeError):
            # a parameter no conversion survives (inf where an integer is due): refuse, with an ack
            return [self._ack(msg, cmd, DENIED)]

    def _command_inner(self, msg: Any, cmd: int, p: list[float], now: float) -> list[MessageSpec]:
        m = mavlink
        if cmd == m.MAV_CMD_COMPONENT_ARM_DISARM:
            return [self._ack(msg, cmd, self._arm_disarm(p, now))]
        if cmd == m.MAV_CMD_NAV_TAKEOFF:
            return [self._ack(msg, cmd, self._takeoff(p, now))]
        if cmd in (m.MAV_CMD_NAV_LAND, m.MAV_CMD_NAV_RETURN_TO_LAUNCH):
            if not self.armed or self.on_ground:
                return [self._ack(msg, cmd, self.refused)]
            self._land() if cmd == m.MAV_CMD_NAV_LAND else self._rtl()
            return [self._ack(msg, cmd, ACCEPTED)]
        if cmd == m.MAV_CMD_DO_SET_MODE:
            if not _finite(p[0], p[1]):
                return [self._ack(msg, cmd, DENIED)]
            if not int(p[0]) & m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return [self._ack(msg, cmd, UNSUPPORTED)]
            mode = (int(p[1]), int(p[2]) if _finite(p[2]) else 0)
            return [self._ack(msg, cmd, self.request_mode(msg, mode, now))]
        if cmd == m.MAV_CMD_DO_FLIGHTTERMINATION:
            if _finite(p[0]) and p[0] > 0.5:
                self._disarm("Flight termination")
            return [self._ack(msg, cmd, ACCEPTED)]
        if cmd == m.MAV_CMD_SET_MESSAGE_INTERVAL:
            return [self._ack(msg, cmd, self._set_interval(p))]
        if cmd == m.MAV_CMD_REQUEST_MESSAGE:
            if not _finite(p[0]):
                return [self._ack(msg, cmd, DENIED)]
            spec = self.stream_message(int(p[0]), now)
            return [self._ack(msg, cmd, ACCEPTED if spec else UNSUPPORTED)] + ([spec] if spec else [])
        if cmd == m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return [self._ack(msg, cmd, ACCEPTED), self._autopilot_version()]
        if cmd == m.MAV_CMD_GET_HOME_POSITION:
            return [self._ack(msg, cmd, ACCEPTED), self._home_position(now)]
        return [self._ack(msg, cmd, UNSUPPORTED)]

    def _refuse(self, key: str) -> int:
        self._text(mavlink.MAV_SEVERITY_CRITICAL, self.texts[key])
        return self.refused

    def _arm_disarm(self, p: list[float], now: float) -> int:
        if not _finite(p[0]):
            return DENIED
        force = _finite(p[1]) and int(p[1]) == FORCE_MAGIC
        if p[0] >= 0.5:
            if self.armed:
                return ACCEPTED
            if not force:
                if not self.estimate_ok:
                    return self._refuse("no_estimate")
                if not self._inside_fence(self.pos_ned):
                    return self._refuse("outside_fence")
                if self.battery_remaining() < 0.2:
                    return self._refuse("low_battery")
                refusal = self.arm_refusal(now)
                if refusal is not None:
                    self._text(mavlink.MAV_SEVERITY_CRITICAL, refusal[1])
                    return refusal[0]
            self.armed = True
            self.armed_at = now
            self.motors[self.i] = True
            self.taken_off = False
            self.landed_at = None
            self._move_home()
            self.hold_ned = self.home_ned
            self._text(mavlink.MAV_SEVERITY_INFO, self.texts["armed"])
            return ACCEPTED
        if not self.armed:
            return ACCEPTED
        if not self.on_ground and not force:
            return self._refuse("disarm_in_air")
        self._disarm(self.texts["disarmed"])
        return ACCEPTED

    def _takeoff(self, p: list[float], now: float) -> int:
        if not self.armed or not self.estimate_ok:
            return self.refused
        return self.takeoff(p, now)

    def _start_takeoff(self, alt_m: float, now: float) -> int:
        """Climb to ``alt_m`` above home [m] from where the vehicle stands."""
        self.takeoff_alt_m = alt_m
        self.taken_off = True
        self._takeoff_started = now
        pos = self.pos_ned
        self.hold_ned = (float(pos[0]), float(pos[1]), -alt_m)
        return ACCEPTED

    def _on_set_mode(self, msg: Any, now: float) -> list[MessageSpec]:
        if msg.target_system not in (0, self.cfg.sysid):
            return []
        self.request_mode(msg, self.decode_custom_mode(int(msg.custom_mode)), now)
        return []  # SET_MODE has no ACK

    def _stream_age(self, now: float) -> float:
        """How long set-points have been arriving without a gap longer than 0.5 s [s]."""
        times = [t for t in self.sp_times if t <= now]
        if not times or now - times[-1] > 0.5:
            return 0.0
        start = times[-1]
        for t in reversed(times[:-1]):
            if start - t > 0.5:
                break
            start = t
        return now - start

    def _set_interval(self, p: list[float]) -> int:
        if not _finite(p[0], p[1]):
            return DENIED
        mid, us = int(p[0]), float(p[1])
        if mid not in _STREAMABLE:
            return UNSUPPORTED
        if self.interval_ignored(mid):
            return ACCEPTED
        if us < 0:
            self.intervals.pop(mid, None)
        elif us == 0:
            default = self.default_rates_hz.get(mid)
            if default is None:
                self.intervals.pop(mid, None)
            else:
                self.intervals[mid] = 1.0 / default
        else:
            self.intervals[mid] = max(us * 1e-6, 0.002)
        self.streams_version += 1
        self.stream_restarts.add(mid)
        return ACCEPTED

    def _on_request_data_stream(self, msg: Any, now: float) -> list[MessageSpec]:
        # the legacy stream groups: all position-ish messages at the given rate
        if not self._for_me(msg):
            return []
        rate = int(msg.req_message_rate)
        ids = _DATA_STREAM_IDS if msg.req_stream_id in _DATA_STREAM_GROUPS else ()
        for mid in ids:
            if msg.start_stop and rate > 0:
                self.intervals[mid] = 1.0 / rate
            else:
                self.intervals.pop(mid, None)
        self.streams_version += 1
        return []

    def _target_frame(self, msg: Any, allowed: tuple[int, ...]) -> tuple[int, int] | None:
        """(frame, type mask) of a set-point addressed to this vehicle in a frame it obeys, else None."""
        if not self._for_me(msg) or msg.target_system == 0:
            return None
        frame = int(msg.coordinate_frame)
        return (frame, int(msg.type_mask)) if frame in allowed else None

    @staticmethod
    def _velocity_yaw(msg: Any, mask: int) -> tuple[Any, Any]:
        vel = None if mask & TM_VELOCITY else (msg.vx, msg.vy, msg.vz)
        yaw = None if mask & mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE else msg.yaw
        return vel, yaw

    def _on_set_position_target_local_ned(self, msg: Any, now: float) -> list[MessageSpec]:
        fm = self._target_frame(msg, self.local_frames)
        if fm is None:
            return []
        frame, mask = fm
        pos = None if mask & TM_POSITION else (msg.x, msg.y, msg.z)
        cur = self.pos_ned
        if pos is not None and frame in OFFSET_FRAMES:
            pos = (cur[0] + pos[0], cur[1] + pos[1], cur[2] + pos[2])
        return self._accept_target(pos, *self._velocity_yaw(msg, mask), now, frame, mask)

    def _on_set_position_target_global_int(self, msg: Any, now: float) -> list[MessageSpec]:
        fm = self._target_frame(msg, self.global_frames)
        if fm is None:
            return []
        frame, mask = fm
        pos = None
        if not mask & TM_POSITION:
            lat, lon = msg.lat_int * 1e-7, msg.lon_int * 1e-7
            if not (-90 <= lat <= 90 and -180 <= lon <= 180) or not _finite(msg.alt):
                return []
            n, e = self.global_to_ned(lat, lon)
            alt_rel = msg.alt - self.cfg.home_alt_m if frame in AMSL_FRAMES else msg.alt
            pos = (n, e, -alt_rel)
        return self._accept_target(pos, *self._velocity_yaw(msg, mask), now, mavlink.MAV_FRAME_LOCAL_NED, mask)

    def _accept_target(self, pos: Any, vel: Any, yaw: Any, now: float, frame: int, mask: int) -> list[MessageSpec]:
        vals = [v for t in (pos, vel) if t is not None for v in t] + ([yaw] if yaw is not None else [])
        if not _finite(*vals) or (pos is None and vel is None):
            self._text(mavlink.MAV_SEVERITY_WARNING, "Rejected set-point: not finite")
            return []
        if pos is not None and max(abs(v) for v in pos) > MAX_SETPOINT_M:
            self._text(mavlink.MAV_SEVERITY_WARNING, "Rejected set-point: out of range")
            return []
        if vel is not None and max(abs(v) for v in vel) > 100.0:
            self._text(mavlink.MAV_SEVERITY_WARNING, "Rejected set-point: velocity out of range")
            return []
        if pos is not None:
            n, e, d = (float(v) for v in pos)
            pos = self._clamp_fence((n, e, d))
        self.on_target()
        self.target = {"pos": pos, "vel": vel, "yaw": yaw, "frame": frame, "mask": mask}
        self.target_time = now
        self.sp_times.append(now)
        return []

    def _param_name(self, raw: str | bytes) -> str:
        return (raw if isinstance(raw, str) else raw.decode(errors="ignore")).rstrip("\x00")

    def _on_param_request_read(self, msg: Any, now: float) -> list[MessageSpec]:
        if not self._for_me(msg):
            return []
        names = list(self.params)
        name = self._param_name(msg.param_id)
        if msg.param_index >= 0:
            if msg.param_index >= len(names):
                return []
            name = names[msg.param_index]
        if name not in self.params:
            return []
        return [self._param_value(name)]

    def _on_param_request_list(self, msg: Any, now: float) -> list[MessageSpec]:
        if not self._for_me(msg):
            return []
        return [self._param_value(n) for n in self.params]

    def _on_param_set(self, msg: Any, now: float) -> list[MessageSpec]:
        if not self._for_me(msg):
            return []
        name = self._param_name(msg.param_id)
        if name not in self.params or not _finite(msg.param_value):
            return []
        self.params[name] = float(msg.param_value)
        self.params_version += 1
        return [self._param_value(name)]

    def _param_value(self, name: str) -> MessageSpec:
        names = list(self.params)
        return ("param_value", {"param_id": name.encode(), "param_value": float(self.params[name]),
                                "param_type": mavlink.MAV_PARAM_TYPE_REAL32, "param_count": len(names),
                                "param_index": names.index(name)})

    def _on_timesync(self, msg: Any, now: float) -> list[MessageSpec]:
        if msg.tc1 != 0:
            return []
        return [("timesync", {"tc1": int(now * 1e9), "ts1": int(msg.ts1)})]

    def _on_ping(self, msg: Any, now: float) -> list[MessageSpec]:
        if msg.target_system != 0:
            return []
        return [("ping", {"time_usec": int(msg.time_usec), "seq": int(msg.seq), "target_system": msg.get_srcSystem(),
                          "target_component": msg.get_srcComponent()})]

    # -- time --------------------------------------------------------------------------------
    def update(self, now: float) -> list[MessageSpec]:
        """Mode logic and failsafes at simulation time ``now``; writes this vehicle's set-point.

        Returns messages to send now (command acks that completed, status texts).
        """
        self._now = now
        if self.failed:
            return []
        self._sp_written = False
        if not self.armed and self.in_progress is None and not self.statustext_queue:
            # idle on the ground: nothing to decide (the hot path for parked fleets)
            self._write_sp()
            self._settled = not self._sp_written
            return _NOTHING
        out = self.progress(now) if self.in_progress is not None else []
        self._failsafes(now)
        self._flight_logic(now)
        out.extend(self.statustext_queue)
        self.statustext_queue = []
        # nothing said and the set-point as it was: the state is what the next update sees
        self._settled = not out and not self._sp_written
        return out

    def quiet_until(self) -> float:
        """How long :meth:`update` has nothing to do, judged after it ran: the simulation time
        of its next deadline (a failsafe's timeout; inf: none), or -inf when it must run every
        control tick. Quiet states are the steady ones: failed, idle on the ground, or flying
        a set-point or a hold in the air. A quiet vehicle's update stays a no-op only while no
        message arrives, no fault is injected, it stays in the air and its battery stays above
        the failsafe's threshold: the fleet watches those (:meth:`sim.fleet.Fleet.step`)."""
        if self.failed:
            return math.inf
        if not self._settled or self.statustext_queue or self.in_progress is not None:
            return -math.inf  # it changed something (a mode, a set-point, a text): run once more
        if not self.armed:
            return math.inf
        if (self.on_ground or not self.taken_off or self._landing or self._returning or self._taking_off
                or not self.gps_ok or self.battery_remaining() < BATTERY_RTL):
            return -math.inf
        if self.hold_ned is None and not (self._offboard and self.target is not None):
            return -math.inf  # a hold where the vehicle is: the set-point follows it
        deadline = self.offboard_deadline() if self._offboard else math.inf
        if self.gcs_heartbeat_at is not None and not self.gcs_lost:
            deadline = min(deadline, self.gcs_heartbeat_at + self.datalink_timeout_s())
        return deadline - 1e-6  # a little early: the checks compare differences, not this sum

    def _failsafes(self, now: float) -> None:
        if not self.armed:
            return
        in_air = not self.on_ground
        if self._offboard:
            self.offboard_failsafe(now)
        if self.gcs_heartbeat_at is not None and in_air and not self.gcs_lost:
            if now - self.gcs_heartbeat_at > self.datalink_timeout_s():
                self.gcs_lost = True
                self.datalink_lost("Failsafe: no GCS, ")
        if in_air and not self.gps_ok and not self._landing:
            self._land("Failsafe: GPS lost, ")
        rem = self.battery_remaining()
        if in_air and rem < BATTERY_RTL and not self._landing and not self._returning:
            self._rtl("Failsafe: low battery, ") if rem >= BATTERY_LAND else self._land("Failsafe: battery critical, ")

    def _write_sp(self, pos: Any = None, vel: Any = None, yaw: Any = None, descend: bool = False) -> None:
        key = (pos, vel, yaw, descend)
        if key == self._last_sp:
            return  # unchanged: skip the array writes (the hot path at 50 Hz x N vehicles)
        self._last_sp = key
        self._sp_written = True
        i = self.i
        self.sp.pos_ned[i] = pos if pos is not None else (math.nan, math.nan, math.nan)
        self.sp.vel_ned[i] = vel if vel is not None else (math.nan, math.nan, math.nan)
        self.sp.yaw_rad[i] = yaw if yaw is not None else math.nan
        self.sp.descend[i] = descend

    def _flight_logic(self, now: float) -> None:
        p = self.pos_ned
        here = (float(p[0]), float(p[1]), float(p[2]))
        if not self.armed:
            self._write_sp()
            return
        on_ground = self.on_ground
        if on_ground and not self.taken_off:
            # spinning on the ground, waiting for a take-off
            self._write_sp(pos=(here[0], here[1], 0.0))
            delay = self.params[self.pre_takeoff_disarm_param]
            if delay > 0 and now - self.armed_at > delay:
                self._disarm(self.texts["idle_disarm"])
            return
        if self._landing:
            self._write_sp(pos=(here[0], here[1], 0.0), descend=True)
        elif self._returning:
            self._rtl_logic(here)
        elif self._taking_off:
            assert self.hold_ned is not None
            self._write_sp(pos=self.hold_ned)
            if abs(here[2] - self.hold_ned[2]) < 0.3:
                target = self.hold_ned
                self._hold()
                self.hold_ned = target  # hold the take-off point, not where the switch happened
        elif self._offboard and self.target is not None:
            t = self.target
            self._write_sp(pos=t["pos"], vel=t["vel"], yaw=t["yaw"])
        else:
            # hold modes, offboard before the first set-point, a take-off climb in GUIDED
            self._write_sp(pos=self.hold_ned or here)
        # landed detection and auto-disarm
        if on_ground and self.taken_off and (self._landing or now - self._takeoff_started > 2.0):
            if self.landed_at is None:
                self.landed_at = now
                self._text(mavlink.MAV_SEVERITY_INFO, "Landing detected")
            if now - self.landed_at >= self.landed_disarm_delay_s():
                self._disarm(self.texts["landed_disarm"])
                self.after_landed_disarm()
        elif not on_ground:
            self.landed_at = None

    def _rtl_logic(self, here: tuple[float, float, float]) -> None:
        climb_to = -max(self.rtl_alt_m(), -here[2])
        if self.rtl_phase == 0:
            self._rtl_alt = climb_to
            self.rtl_phase = 1
        if self.rtl_phase == 1:
            self._write_sp(pos=(here[0], here[1], self._rtl_alt))
            if abs(here[2] - self._rtl_alt) < 0.5:
                self.rtl_phase = 2
        elif self.rtl_phase == 2:
            hn, he, _ = self.home_ned
            self._write_sp(pos=(hn, he, self._rtl_alt))
            if math.hypot(here[0] - hn, here[1] - he) < 0.5:
                self.rtl_phase = 3
        else:
            self._write_sp(pos=self.home_ned, descend=True)

    # -- telemetry ---------------------------------------------------------------------------
    def landed_state(self) -> int:
        if not self.armed or self.on_ground:
            return int(mavlink.MAV_LANDED_STATE_ON_GROUND)
        if self._landing:
            return int(mavlink.MAV_LANDED_STATE_LANDING)
        if self._taking_off:
            return int(mavlink.MAV_LANDED_STATE_TAKEOFF)
        return int(mavlink.MAV_LANDED_STATE_IN_AIR)

    def _heartbeat(self) -> MessageSpec:
        m = mavlink
        base = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | m.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.armed:
            base |= m.MAV_MODE_FLAG_SAFETY_ARMED
        if self._offboard:
            base |= m.MAV_MODE_FLAG_GUIDED_ENABLED
        status = m.MAV_STATE_ACTIVE if self.armed else m.MAV_STATE_STANDBY
        if self.gcs_lost or self.offboard_lost or not self.gps_ok:
            status = m.MAV_STATE_CRITICAL
        return ("heartbeat", {"type": m.MAV_TYPE_QUADROTOR, "autopilot": self.mav_autopilot, "base_mode": base,
                              "custom_mode": self.custom_mode(), "system_status": status, "mavlink_version": 3})

    def _sys_status(self) -> MessageSpec:
        health = SENSORS_ALWAYS_HEALTHY
        if self.gps_ok and self.estimate_ok:
            health |= mavlink.MAV_SYS_STATUS_SENSOR_GPS
        if self.estimate_ok and self.battery_remaining() >= 0.2 and self._inside_fence(self.pos_ned):
            health |= mavlink.MAV_SYS_STATUS_PREARM_CHECK
        rem = self.battery_remaining()
        return ("sys_status", {"onboard_control_sensors_present": SENSORS_PRESENT, "onboard_control_sensors_enabled": SENSORS_PRESENT,
                               "onboard_control_sensors_health": health, "load": 200, "voltage_battery": int(self._voltage() * 1000),
                               "current_battery": 1500 if self.armed else 50, "battery_remaining": int(rem * 100),
                               "drop_rate_comm": 0, "errors_comm": 0, "errors_count1": 0, "errors_count2": 0,
                               "errors_count3": 0, "errors_count4": 0})

    def _voltage(self) -> float:
        return 14.0 + 2.8 * self.battery_remaining()

    def _noisy(self, p: np.ndarray) -> np.ndarray:
        if self.cfg.position_noise_m > 0.0:
            noisy: np.ndarray = p + self.rng.normal(0.0, self.cfg.position_noise_m, 3)
            return noisy
        return p

    def _boot_array(self) -> np.ndarray:
        return np.array([self.boot])

    def _local_position(self, now: float) -> MessageSpec | None:
        if not self.estimate_ok:
            return None
        i = self.i
        rec = local_position_records(now, self._boot_array(), self._noisy(self.pos_ned)[None, :], self.fleet.vel_ned[i:i + 1])
        return ("local_position_ned", {"__payload__": rec.tobytes()})

    def _global_position(self, now: float) -> MessageSpec | None:
        if not self.estimate_ok:
            return None
        i, c = self.i, self.cfg
        home = np.array([[c.home_lat_deg, c.home_lon_deg, c.home_alt_m]])
        rec = global_position_records(now, self._boot_array(), home, self._noisy(self.pos_ned)[None, :], self.fleet.vel_ned[i:i + 1],
                                      self.fleet.yaw_rad[i:i + 1])
        return ("global_position_int", {"__payload__": rec.tobytes()})

    def _attitude(self, now: float) -> MessageSpec:
        i = self.i
        rec = attitude_records(now, self._boot_array(), self.fleet.acc_ned[i:i + 1], self.fleet.yaw_rad[i:i + 1])
        return ("attitude", {"__payload__": rec.tobytes()})

    def _gps_raw(self, now: float) -> MessageSpec:
        p = self.pos_ned
        lat, lon = self.ned_to_global(float(p[0]), float(p[1]))
        ok = self.gps_ok
        return ("gps_raw_int", {"time_usec": int(now * 1e6),
                                "fix_type": mavlink.GPS_FIX_TYPE_3D_FIX if ok else mavlink.GPS_FIX_TYPE_NO_GPS,
                                "lat": int(round(lat * 1e7)) if ok else 0,
                                "lon": int(round(lon * 1e7)) if ok else 0, "alt": int(round((self.cfg.home_alt_m - p[2]) * 1000)),
                                "eph": 80 if ok else UINT16_MAX, "epv": 120 if ok else UINT16_MAX,
                                "vel": int(np.hypot(*self.vel_ned[:2]) * 100),
                                "cog": UINT16_MAX, "satellites_visible": 12 if ok else 0})

    def _battery(self, now: float) -> MessageSpec:
        rem = self.battery_remaining()
        cells = [int(self._voltage() * 1000 / 4)] * 4 + [UINT16_MAX] * 6
        used = float(self.fleet.energy_used_wh[self.i])
        return ("battery_status", {"id": 0, "battery_function": mavlink.MAV_BATTERY_FUNCTION_ALL,
                                   "type": mavlink.MAV_BATTERY_TYPE_LIPO, "temperature": 2500, "voltages": cells,
                                   "current_battery": 1500 if self.armed else 50, "current_consumed": int(used / 14.8 * 1000),
                                   "energy_consumed": int(used * 36), "battery_remaining": int(rem * 100)})

    def _home_position(self, now: float) -> MessageSpec:
        n, e, d = self.home_ned
        lat, lon = self.ned_to_global(n, e)
        return ("home_position", {"latitude": int(round(lat * 1e7)), "longitude": int(round(lon * 1e7)),
                                  "altitude": int(round((self.cfg.home_alt_m - d) * 1000)), "x": n, "y": e, "z": d,
                                  "q": [1.0, 0.0, 0.0, 0.0],
                                  "approach_x": 0.0, "approach_y": 0.0, "approach_z": 0.0, "time_usec": int(now * 1e6)})

    def _extended_sys_state(self) -> MessageSpec:
        return ("extended_sys_state", {"vtol_state": mavlink.MAV_VTOL_STATE_UNDEFINED, "landed_state": self.landed_state()})

    def _position_target(self, now: float) -> MessageSpec | None:
        i = self.i
        if np.isnan(self.sp.pos_ned[i, 0]):
            return None
        rec = position_target_records(now, self._boot_array(), self.sp.pos_ned[i:i + 1])
        return ("position_target_local_ned", {"__payload__": rec.tobytes()})

    def _autopilot_version(self) -> MessageSpec:
        return ("autopilot_version", {"capabilities": CAPABILITIES, "flight_sw_version": self.flight_sw_version, "middleware_sw_version": 0,
                                      "os_sw_version": 0, "board_version": 0, "flight_custom_version": [0] * 8,
                                      "middleware_custom_version": [0] * 8, "os_custom_version": [0] * 8, "vendor_id": 0,
                                      "product_id": 0, "uid": 1000 + self.cfg.sysid})

    def _gps_origin(self, now: float) -> MessageSpec:
        c = self.cfg
        return ("gps_global_origin", {"latitude": int(round(c.home_lat_deg * 1e7)), "longitude": int(round(c.home_lon_deg * 1e7)),
                                      "altitude": int(round(c.home_alt_m * 1000)), "time_usec": int(now * 1e6)})

    def stream_message(self, mid: int, now: float) -> MessageSpec | None:
        """Message ``mid`` as this vehicle would send it at ``now`` (None: nothing to say, as
        a position before the estimate is good)."""
        self._now = now
        fn = _MAKERS.get(mid)
        return fn(self, now) if fn else None


# -- telemetry of many vehicles at once: the records the fleet packs (sim.fleet) and that each
# vehicle's own makers above pack for one row, so both give the same bytes
_LPN = payload_dtype("local_position_ned")
_GPI = payload_dtype("global_position_int")
_ATT = payload_dtype("attitude")
_PTLN = payload_dtype("position_target_local_ned")


@jit
def _boot_ms(now: float, boot: float) -> int:
    """time_boot_ms at ``now`` of a vehicle booted at ``boot`` [s], wrapped to 32 bits."""
    return int(max(0.0, now - boot) * 1000.0) & 0xFFFFFFFF


@jit
def _clip_int(x: float, lo: int, hi: int) -> int:
    """``int(x)`` (towards zero) held to a field's range (NaN: 0)."""
    if x != x:
        return 0
    return int(min(max(x, float(lo)), float(hi)))


@jit
def _fill_local_position(rec: np.ndarray, now: float, boot: np.ndarray, pos: np.ndarray, vel: np.ndarray) -> None:
    for r in range(len(rec)):
        rec[r]["time_boot_ms"] = _boot_ms(now, boot[r])
        rec[r]["x"], rec[r]["y"], rec[r]["z"] = pos[r, 0], pos[r, 1], pos[r, 2]
        rec[r]["vx"], rec[r]["vy"], rec[r]["vz"] = vel[r, 0], vel[r, 1], vel[r, 2]


@jit
def _fill_global_position(rec: np.ndarray, now: float, boot: np.ndarray, home: np.ndarray, pos: np.ndarray, vel: np.ndarray,
                          yaw: np.ndarray) -> None:
    i32 = 2**31
    to_deg = 180.0 / math.pi
    for r in range(len(rec)):
        lat0, lon0, alt0 = home[r, 0], home[r, 1], home[r, 2]
        n, e, d = pos[r, 0], pos[r, 1], pos[r, 2]
        lat = lat0 + (n / EARTH_RADIUS_M) * to_deg
        lon = lon0 + (e / (EARTH_RADIUS_M * math.cos(lat0 * (math.pi / 180.0)))) * to_deg
        rec[r]["time_boot_ms"] = _boot_ms(now, boot[r])
        rec[r]["lat"] = _clip_int(lat * 1e7 + 0.5, -i32, i32 - 1)
        rec[r]["lon"] = _clip_int(lon * 1e7 + 0.5, -i32, i32 - 1)
        rec[r]["alt"] = _clip_int((alt0 - d) * 1000.0 + 0.5, -i32, i32 - 1)
        rec[r]["relative_alt"] = _clip_int(-d * 1000.0 + 0.5, -i32, i32 - 1)
        rec[r]["vx"] = _clip_int(vel[r, 0] * 100.0, -32768, 32767)
        rec[r]["vy"] = _clip_int(vel[r, 1] * 100.0, -32768, 32767)
        rec[r]["vz"] = _clip_int(vel[r, 2] * 100.0, -32768, 32767)
        deg = (yaw[r] * to_deg) % 360.0
        rec[r]["hdg"] = _clip_int(deg * 100.0 + 0.5, 0, 36000) % 36000


@jit
def _fill_attitude(rec: np.ndarray, now: float, boot: np.ndarray, acc: np.ndarray, yaw: np.ndarray) -> None:
    for r in range(len(rec)):
        an, ae = acc[r, 0], acc[r, 1]
        c, s = math.cos(yaw[r]), math.sin(yaw[r])
        rec[r]["time_boot_ms"] = _boot_ms(now, boot[r])
        rec[r]["roll"] = math.atan2(-s * an + c * ae, 9.80665)
        rec[r]["pitch"] = -math.atan2(c * an + s * ae, 9.80665)
        rec[r]["yaw"] = yaw[r]


@jit
def _fill_position_target(rec: np.ndarray, now: float, boot: np.ndarray, sp_pos: np.ndarray, frame: int, mask: int) -> None:
    for r in range(len(rec)):
        rec[r]["time_boot_ms"] = _boot_ms(now, boot[r])
        rec[r]["coordinate_frame"] = frame
        rec[r]["type_mask"] = mask
        rec[r]["x"], rec[r]["y"], rec[r]["z"] = sp_pos[r, 0], sp_pos[r, 1], sp_pos[r, 2]


def local_position_records(now: float, boot_s: np.ndarray, pos: np.ndarray, vel: np.ndarray) -> np.ndarray:
    """LOCAL_POSITION_NED payloads (records of :func:`sim.codec.payload_dtype`) for vehicles
    booted at ``boot_s`` [s] at ``pos``/``vel`` [m, m/s NED], shape (R, 3)."""
    rec = np.zeros(len(boot_s), dtype=_LPN)
    _fill_local_position(rec, float(now), boot_s, pos, vel)
    return rec


def global_position_records(now: float, boot_s: np.ndarray, home: np.ndarray, pos: np.ndarray, vel: np.ndarray,
                            yaw_rad: np.ndarray) -> np.ndarray:
    """GLOBAL_POSITION_INT payloads: ``home`` rows are each vehicle's origin (lat, lon [deg],
    alt [m AMSL]); flat earth about it, as the vehicle's own frame conversion."""
    rec = np.zeros(len(boot_s), dtype=_GPI)
    _fill_global_position(rec, float(now), boot_s, home, pos, vel, yaw_rad)
    return rec


def attitude_records(now: float, boot_s: np.ndarray, acc: np.ndarray, yaw_rad: np.ndarray) -> np.ndarray:
    """ATTITUDE payloads: the roll and pitch that give each vehicle's horizontal thrust
    acceleration ``acc`` [m/s^2 NED] at heading ``yaw_rad``; no rates."""
    rec = np.zeros(len(boot_s), dtype=_ATT)
    _fill_attitude(rec, float(now), boot_s, acc, yaw_rad)
    return rec


def position_target_records(now: float, boot_s: np.ndarray, sp_pos: np.ndarray) -> np.ndarray:
    """POSITION_TARGET_LOCAL_NED payloads for position set-points ``sp_pos`` [m NED]."""
    rec = np.zeros(len(boot_s), dtype=_PTLN)
    _fill_position_target(rec, float(now), boot_s, sp_pos, int(mavlink.MAV_FRAME_LOCAL_NED), int(TM_POSITION_ONLY))
    return rec


def warm_up() -> None:
    """Compile the record packers now (with the types a fleet gives them)."""
    one, z = np.zeros(1), np.zeros((1, 3))
    local_position_records(0.0, one, z, z)
    global_position_records(0.0, one, z, z, z, one)
    attitude_records(0.0, one, z, one)
    position_target_records(0.0, one, z)


_NOTHING: list[MessageSpec] = []
"""Shared empty reply (never mutated)."""

_MAKERS: dict[int, Callable[[Autopilot, float], MessageSpec | None]] = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: lambda a, now: a._heartbeat(),
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: lambda a, now: a._sys_status(),
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: Autopilot._gps_raw,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: Autopilot._attitude,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: Autopilot._local_position,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: Autopilot._global_position,
    mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: Autopilot._gps_origin,
    mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: Autopilot._position_target,
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: Autopilot._battery,
    mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: lambda a, now: a._autopilot_version(),
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: Autopilot._home_position,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: lambda a, now: a._extended_sys_state(),
}
"""Message id -> the method that makes it."""

STREAM_IDS: tuple[int, ...] = tuple(_MAKERS)
"""The streamable message ids, in the order a tick sends them."""
_STREAMABLE = set(_MAKERS)

_DATA_STREAM_GROUPS = (
    mavlink.MAV_DATA_STREAM_ALL, mavlink.MAV_DATA_STREAM_RAW_SENSORS, mavlink.MAV_DATA_STREAM_EXTENDED_STATUS,
    mavlink.MAV_DATA_STREAM_POSITION, mavlink.MAV_DATA_STREAM_EXTRA1, mavlink.MAV_DATA_STREAM_EXTRA2,
    mavlink.MAV_DATA_STREAM_EXTRA3,
)
"""REQUEST_DATA_STREAM groups that start the position streams."""
_DATA_STREAM_IDS = (
    mavlink.MAVLINK_MSG_ID_SYS_STATUS, mavlink.MAVLINK_MSG_ID_GPS_RAW_INT, mavlink.MAVLINK_MSG_ID_ATTITUDE,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS, mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, mavlink.MAVLINK_MSG_ID_HOME_POSITION,
)
