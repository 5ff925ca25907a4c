"""Autopilot emulation, sans-IO: MAVLink messages in, MAVLink message specs and state out.

Two personalities, chosen per vehicle:

- ``px4`` (HEARTBEAT.autopilot 12): custom main/sub modes; OFFBOARD only once a set-point stream
  has lasted about a second (answered IN_PROGRESS until then); offboard-loss failsafe after
  COM_OF_LOSS_T, then COM_OBL_RC_ACT; data-link loss after COM_DL_LOSS_T, then NAV_DLL_ACT;
  take-off to MIS_TAKEOFF_ALT; HOLD, LAND, RTL; streams at PX4 SITL rates.
- ``ardupilot`` (autopilot 3): modes GUIDED 4, LAND 9, RTL 6, BRAKE 17, LOITER 5, STABILIZE 0;
  take-off with p7 in GUIDED only; streams only when requested; arming and take-off refused until
  the position estimate is ready; position targets while landed do not take off (the vehicle
  disarms after DISARM_DELAY); GCS failsafe after FS_GCS_TIMEOUT (mavlink.md section 7).

:class:`Autopilot` holds one vehicle's logic and writes its row of the fleet's set-points and
motor flags; :mod:`sim.quad` moves the fleet. Time is passed in (simulation seconds); nothing
here reads a clock or touches a socket.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from .codec import MessageSpec, mavlink
from .quad import FleetState, QuadParams, Setpoints

__all__ = ("Autopilot", "VehicleConfig")

EARTH_RADIUS_M = 6378137.0
UINT16_MAX = 65535

# MAVLink enums (common.xml)
MAV_TYPE_QUADROTOR = 2
MAV_TYPE_GCS = 6
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
MODE_FLAG_CUSTOM = 1
MODE_FLAG_GUIDED = 8
MODE_FLAG_STABILIZE = 16
MODE_FLAG_ARMED = 128
STATE_STANDBY, STATE_ACTIVE, STATE_CRITICAL = 3, 4, 5
RESULT_ACCEPTED, RESULT_TEMP_REJECTED, RESULT_DENIED, RESULT_UNSUPPORTED, RESULT_FAILED, RESULT_IN_PROGRESS = 0, 1, 2, 3, 4, 5
LANDED_UNDEFINED, LANDED_ON_GROUND, LANDED_IN_AIR, LANDED_TAKEOFF, LANDED_LANDING = 0, 1, 2, 3, 4
SENSOR_GYRO, SENSOR_ACCEL, SENSOR_MAG, SENSOR_BARO, SENSOR_GPS = 1, 2, 4, 8, 32
SENSOR_PREARM = 268435456
FORCE_MAGIC = 21196
SEV_CRITICAL, SEV_WARNING, SEV_NOTICE, SEV_INFO = 2, 4, 5, 6

CMD_NAV_RTL, CMD_NAV_LAND, CMD_NAV_TAKEOFF = 20, 21, 22
CMD_DO_SET_MODE, CMD_DO_FLIGHTTERMINATION, CMD_DO_REPOSITION = 176, 185, 192
CMD_ARM_DISARM = 400
CMD_GET_HOME = 410
CMD_REQUEST_CAPABILITIES = 520
CMD_SET_MESSAGE_INTERVAL, CMD_REQUEST_MESSAGE = 511, 512

# POSITION_TARGET_TYPEMASK
TM_X, TM_Y, TM_Z, TM_VX, TM_VY, TM_VZ = 1, 2, 4, 8, 16, 32
TM_YAW = 1024
FRAME_GLOBAL, FRAME_LOCAL_NED, FRAME_GLOBAL_REL = 0, 1, 3
FRAME_GLOBAL_INT, FRAME_GLOBAL_REL_INT = 5, 6
FRAME_LOCAL_OFFSET_NED, FRAME_BODY_NED, FRAME_BODY_OFFSET_NED = 7, 8, 9
FRAME_TERRAIN, FRAME_TERRAIN_INT = 10, 11

CAPABILITIES = 4 | 8 | 128 | 256 | 2048 | 8192
"""MAV_PROTOCOL_CAPABILITY: MISSION_INT 4, COMMAND_INT 8, SET_POSITION_TARGET_LOCAL_NED 128,
SET_POSITION_TARGET_GLOBAL_INT 256, FLIGHT_TERMINATION 2048, MAVLINK2 8192 (no FTP, no missions)."""

# PX4 custom modes: (main, sub)
PX4_MANUAL, PX4_POSCTL, PX4_AUTO, PX4_OFFBOARD = 1, 3, 4, 6
PX4_SUB_TAKEOFF, PX4_SUB_LOITER, PX4_SUB_RTL, PX4_SUB_LAND = 2, 3, 5, 6
# ArduCopter modes
AP_STABILIZE, AP_GUIDED, AP_LOITER, AP_RTL, AP_LAND, AP_BRAKE = 0, 4, 5, 6, 9, 17

MAX_SETPOINT_M = 1.0e5
"""Set-points farther than this from home are rejected as garbage [m]."""

PX4_PARAMS: dict[str, float] = {
    "MIS_TAKEOFF_ALT": 2.5,
    "COM_OF_LOSS_T": 1.0,
    "COM_OBL_RC_ACT": 5.0,  # 5 Hold (PX4 default 0 Position needs RC; the simulator has none)
    "COM_DL_LOSS_T": 10.0,
    "NAV_DLL_ACT": 3.0,  # 3 Land
    "COM_DISARM_LAND": 2.0,
    "COM_DISARM_PRFLT": 10.0,
    "RTL_RETURN_ALT": 30.0,
    "MPC_XY_VEL_MAX": 12.0,
    "MPC_Z_VEL_MAX_UP": 3.0,
    "MPC_Z_VEL_MAX_DN": 1.5,
    "MPC_TILTMAX_AIR": 35.0,
    "MPC_LAND_SPEED": 0.7,
    "GF_MAX_HOR_DIST": 2000.0,
    "GF_MAX_VER_DIST": 500.0,
    "MAV_SYS_ID": 1.0,
    "BAT_LOW_THR": 0.15,
    "BAT_CRIT_THR": 0.07,
}

AP_PARAMS: dict[str, float] = {
    # ArduPilot 4.7 names (4.6 and older: SYSID_THISMAV, SYSID_MYGCS; the personality emulates 4.7)
    "MAV_SYSID": 1.0,
    "MAV_GCS_SYSID": 255.0,
    "FS_GCS_ENABLE": 1.0,  # 1 RTL
    "FS_GCS_TIMEOUT": 5.0,
    "DISARM_DELAY": 10.0,
    "RTL_ALT": 1500.0,  # cm
    "WPNAV_SPEED": 1000.0,  # cm/s
    "LAND_SPEED": 50.0,  # cm/s
    "FENCE_ENABLE": 1.0,
    "FENCE_RADIUS": 2000.0,
    "FENCE_ALT_MAX": 500.0,
    "BATT_LOW_VOLT": 14.0,
    "BATT_CAPACITY": 5300.0,
}


@dataclass
class VehicleConfig:
    """One simulated vehicle."""

    sysid: int = 1
    """MAVLink system id (1-250)."""
    autopilot: str = "px4"
    """Personality: 'px4' or 'ardupilot'."""
    home_lat_deg: float = 47.397742
    home_lon_deg: float = 8.545594
    home_alt_m: float = 488.0
    """Home altitude [m AMSL]."""
    quad: QuadParams = field(default_factory=QuadParams)
    ekf_delay_s: float | None = None
    """Seconds from boot until the position estimate is ready (default: px4 1 s, ardupilot 8 s)."""
    position_noise_m: float = 0.0
    """Standard deviation of the reported position noise [m]."""
    seed: int = 0
    params: dict[str, float] = field(default_factory=dict)
    """Parameter overrides."""


def _finite(*values: float) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


class Autopilot:
    """One simulated autopilot.

    Args:
        cfg: the vehicle.
        fleet, setpoints, motors: the fleet arrays this vehicle's row lives in (default: its own
            single-row arrays).
        index: the row.
        now: boot time [s, simulation clock].
    """

    def __init__(
        self,
        cfg: VehicleConfig,
        fleet: FleetState | None = None,
        setpoints: Setpoints | None = None,
        motors: np.ndarray | None = None,
        index: int = 0,
        now: float = 0.0,
    ) -> None:
        if cfg.autopilot not in ("px4", "ardupilot"):
            raise ValueError(f"unknown autopilot personality {cfg.autopilot!r}")
        self.cfg = cfg
        self.px4 = cfg.autopilot == "px4"
        self.fleet = fleet if fleet is not None else FleetState.on_the_ground(1)
        self.sp = setpoints if setpoints is not None else Setpoints.hold(1)
        self.motors = motors if motors is not None else np.zeros(1, dtype=bool)
        self.i = index
        self.boot = now
        self.rng = np.random.default_rng(cfg.seed + 7919 * cfg.sysid)
        self.params: dict[str, float] = dict(PX4_PARAMS if self.px4 else AP_PARAMS)
        self.params["MAV_SYS_ID" if self.px4 else "MAV_SYSID"] = float(cfg.sysid)
        self.params.update(cfg.params)
        self.ekf_ready_at = now + (cfg.ekf_delay_s if cfg.ekf_delay_s is not None else (1.0 if self.px4 else 8.0))
        self.armed = False
        self.armed_at = 0.0
        self.landed_at: float | None = None
        self.taken_off = False
        # mode
        self.main, self.sub = (PX4_AUTO, PX4_SUB_LOITER) if self.px4 else (AP_STABILIZE, 0)
        self.hold_ned: tuple[float, float, float] | None = None
        self.takeoff_alt_m = 0.0
        self.rtl_phase = 0
        # set-points from the GCS
        self.target: dict[str, Any] | None = None
        self.target_time = -math.inf
        self.sp_times: deque[float] = deque(maxlen=64)
        self.pending_offboard: tuple[int, int, float] | None = None  # (sysid, compid, since)
        # links
        self.gcs_heartbeat_at: float | None = None
        self.gcs_lost = False
        self.offboard_lost = False
        # faults
        self.gps_ok = True
        self.failed = False
        self.battery_override: float | None = None
        # streams: message id -> interval [s]
        self.intervals: dict[int, float] = {}
        self.next_due: dict[int, float] = {}
        self._default_streams()
        self.statustext_queue: list[MessageSpec] = []
        self._last_sp: tuple[Any, ...] | None = None
        self.home_sent = False
        self.origin_sent = False
        self.home_ned = (0.0, 0.0, 0.0)
        self.user_offboard = False
        """PX4: the last mode a ground station selected was OFFBOARD (it returns there after landing)."""
        """Home in the local frame (the origin is where the vehicle booted, ``cfg.home_*``). PX4
        and ArduPilot move home to where the vehicle arms; PX4 also to where it lands."""

    # -- helpers -----------------------------------------------------------------------------
    @property
    def pos_ned(self) -> np.ndarray:
        return self.fleet.pos_ned[self.i]

    @property
    def vel_ned(self) -> np.ndarray:
        return self.fleet.vel_ned[self.i]

    @property
    def on_ground(self) -> bool:
        return bool(self.fleet.on_ground[self.i])

    @property
    def estimate_ok(self) -> bool:
        return self.gps_ok and self._now >= self.ekf_ready_at

    _now: float = 0.0

    def _time_boot_ms(self, now: float) -> int:
        return int(max(0.0, now - self.boot) * 1000) & 0xFFFFFFFF

    def _text(self, severity: int, text: str) -> None:
        self.statustext_queue.append(("statustext", {"severity": severity, "text": text[:50].encode()}))

    def _ack(self, msg: Any, command: int, result: int, progress: int = 0) -> MessageSpec:
        return (
            "command_ack",
            {"command": command, "result": result, "progress": progress, "target_system": msg.get_srcSystem(),
             "target_component": msg.get_srcComponent()},
        )

    def _default_streams(self) -> None:
        if self.px4:
            rates = {0: 1.0, 1: 2.0, 32: 50.0, 33: 50.0, 30: 50.0, 85: 50.0, 147: 1.0, 242: 0.5, 245: 5.0, 24: 5.0}
        else:
            rates = {0: 1.0}
        self.intervals = {mid: 1.0 / hz for mid, hz in rates.items()}

    def mode_name(self) -> str:
        """A readable mode name."""
        if self.px4:
            if self.main == PX4_OFFBOARD:
                return "OFFBOARD"
            if self.main == PX4_AUTO:
                return {PX4_SUB_TAKEOFF: "TAKEOFF", PX4_SUB_LOITER: "HOLD", PX4_SUB_RTL: "RTL", PX4_SUB_LAND: "LAND"}.get(self.sub, f"AUTO.{self.sub}")
            return {PX4_MANUAL: "MANUAL", PX4_POSCTL: "POSCTL"}.get(self.main, f"MODE{self.main}")
        return {AP_STABILIZE: "STABILIZE", AP_GUIDED: "GUIDED", AP_LOITER: "LOITER", AP_RTL: "RTL", AP_LAND: "LAND", AP_BRAKE: "BRAKE"}.get(self.main, f"MODE{self.main}")

    def _set_mode(self, main: int, sub: int = 0, reason: str = "") -> None:
        if (main, sub) == (self.main, self.sub):
            return
        self.main, self.sub = main, sub
        self.rtl_phase = 0
        p = self.pos_ned
        if self._is_hold_like():
            self.hold_ned = (float(p[0]), float(p[1]), float(p[2]))
        self._text(SEV_INFO, f"{reason}{self.mode_name()}" if reason else f"Mode: {self.mode_name()}")

    def _is_hold_like(self) -> bool:
        if self.px4:
            return self.main == PX4_AUTO and self.sub == PX4_SUB_LOITER
        return self.main in (AP_LOITER, AP_BRAKE)

    def _in_offboard(self) -> bool:
        return self.main == PX4_OFFBOARD if self.px4 else self.main == AP_GUIDED

    def _hold(self, reason: str) -> None:
        if self.px4:
            self._set_mode(PX4_AUTO, PX4_SUB_LOITER, reason)
        else:
            self._set_mode(AP_BRAKE, 0, reason)

    def _land(self, reason: str = "") -> None:
        if self.px4:
            self._set_mode(PX4_AUTO, PX4_SUB_LAND, reason)
        else:
            self._set_mode(AP_LAND, 0, reason)

    def _rtl(self, reason: str = "") -> None:
        if self.px4:
            self._set_mode(PX4_AUTO, PX4_SUB_RTL, reason)
        else:
            self._set_mode(AP_RTL, 0, reason)

    def _move_home(self) -> None:
        p = self.pos_ned
        self.home_ned = (float(p[0]), float(p[1]), float(p[2]))

    def _disarm(self, reason: str) -> None:
        if self.armed:
            self.armed = False
            self.motors[self.i] = False
            self.taken_off = False
            self._text(SEV_INFO, reason)

    def _inside_fence(self, ned: tuple[float, float, float] | np.ndarray) -> bool:
        r = math.hypot(ned[0], ned[1])
        alt = -ned[2]
        if self.px4:
            rmax, amax = self.params["GF_MAX_HOR_DIST"], self.params["GF_MAX_VER_DIST"]
        else:
            if self.params.get("FENCE_ENABLE", 1.0) == 0:
                return True
            rmax, amax = self.params["FENCE_RADIUS"], self.params["FENCE_ALT_MAX"]
        return (rmax <= 0 or r <= rmax) and (amax <= 0 or alt <= amax)

    def _clamp_fence(self, ned: tuple[float, float, float]) -> tuple[float, float, float]:
        n, e, d = ned
        rmax = self.params["GF_MAX_HOR_DIST"] if self.px4 else self.params["FENCE_RADIUS"]
        amax = self.params["GF_MAX_VER_DIST"] if self.px4 else self.params["FENCE_ALT_MAX"]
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
            self._text(SEV_CRITICAL, "GPS lost: position estimate invalid")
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
        kind = msg.get_type()
        fn: Callable[[Any, float], list[MessageSpec]] | None = getattr(self, f"_on_{kind.lower()}", None)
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
        return ts in (0, self.cfg.sysid) and tc in (0, 1)

    def _on_heartbeat(self, msg: Any, now: float) -> list[MessageSpec]:
        if msg.type == MAV_TYPE_GCS:
            if not self.px4:
                mygcs = int(self.params.get("MAV_GCS_SYSID", 255))
                if msg.get_srcSystem() != mygcs and mygcs != 0:
                    return []  # ArduPilot counts only its own GCS (MAV_GCS_SYSID) for the failsafe
            self.gcs_heartbeat_at = now
            if self.gcs_lost:
                self.gcs_lost = False
                self._text(SEV_INFO, "Data link regained")
        return []

    def _on_command_long(self, msg: Any, now: float) -> list[MessageSpec]:
        if not self._for_me(msg):
            return []
        p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        return self._command(msg, int(msg.command), p, now, frame=None)

    def _on_command_int(self, msg: Any, now: float) -> list[MessageSpec]:
        if not self._for_me(msg):
            return []
        p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z]
        return self._command(msg, int(msg.command), p, now, frame=int(msg.frame))

    def _command(self, msg: Any, cmd: int, p: list[float], now: float, frame: int | None) -> list[MessageSpec]:
        try:
            return self._command_inner(msg, cmd, p, now)
        except (ValueError, OverflowError, TypeError):
            # a parameter no conversion survives (inf where an integer is due): refuse, with an ack
            return [self._ack(msg, cmd, RESULT_DENIED)]

    def _command_inner(self, msg: Any, cmd: int, p: list[float], now: float) -> list[MessageSpec]:
        out: list[MessageSpec] = []
        if cmd == CMD_ARM_DISARM:
            out.append(self._ack(msg, cmd, self._arm_disarm(p, now)))
        elif cmd == CMD_NAV_TAKEOFF:
            out.append(self._ack(msg, cmd, self._takeoff(p, now)))
        elif cmd == CMD_NAV_LAND:
            if not self.armed or self.on_ground:
                out.append(self._ack(msg, cmd, RESULT_DENIED if self.px4 else RESULT_FAILED))
            else:
                self._land()
                out.append(self._ack(msg, cmd, RESULT_ACCEPTED))
        elif cmd == CMD_NAV_RTL:
            if not self.armed or self.on_ground:
                out.append(self._ack(msg, cmd, RESULT_DENIED if self.px4 else RESULT_FAILED))
            else:
                self._rtl()
                out.append(self._ack(msg, cmd, RESULT_ACCEPTED))
        elif cmd == CMD_DO_SET_MODE:
            out.extend(self._set_mode_command(msg, p, now))
        elif cmd == CMD_DO_FLIGHTTERMINATION:
            if _finite(p[0]) and p[0] > 0.5:
                self._disarm("Flight termination")
            out.append(self._ack(msg, cmd, RESULT_ACCEPTED))
        elif cmd == CMD_SET_MESSAGE_INTERVAL:
            out.append(self._ack(msg, cmd, self._set_interval(p)))
        elif cmd == CMD_REQUEST_MESSAGE:
            if not _finite(p[0]):
                out.append(self._ack(msg, cmd, RESULT_DENIED))
            else:
                spec = self._one_message(int(p[0]), now)
                out.append(self._ack(msg, cmd, RESULT_ACCEPTED if spec else RESULT_UNSUPPORTED))
                if spec:
                    out.append(spec)
        elif cmd == CMD_REQUEST_CAPABILITIES:
            out.append(self._ack(msg, cmd, RESULT_ACCEPTED))
            out.append(self._autopilot_version())
        elif cmd == CMD_GET_HOME:
            out.append(self._ack(msg, cmd, RESULT_ACCEPTED))
            out.append(self._home_position(now))
        else:
            out.append(self._ack(msg, cmd, RESULT_UNSUPPORTED))
        return out

    def _arm_disarm(self, p: list[float], now: float) -> int:
        if not _finite(p[0]):
            return RESULT_DENIED
        force = _finite(p[1]) and int(p[1]) == FORCE_MAGIC
        if p[0] >= 0.5:
            if self.armed:
                return RESULT_ACCEPTED
            if not force:
                if not self.estimate_ok:
                    self._text(SEV_CRITICAL, "Arming denied: no position estimate" if self.px4 else "PreArm: Need Position Estimate")
                    return RESULT_DENIED if self.px4 else RESULT_FAILED
                if not self._inside_fence(self.pos_ned):
                    self._text(SEV_CRITICAL, "Arming denied: outside geofence" if self.px4 else "PreArm: vehicle outside fence")
                    return RESULT_DENIED if self.px4 else RESULT_FAILED
                if self.battery_remaining() < 0.2:
                    self._text(SEV_CRITICAL, "Arming denied: low battery" if self.px4 else "PreArm: Battery low")
                    return RESULT_DENIED if self.px4 else RESULT_FAILED
                if self.px4 and self.main == PX4_OFFBOARD and now - self.target_time >= 0.5:
                    # disarmed in OFFBOARD without set-points: "No offboard signal", not armable
                    self._text(SEV_CRITICAL, "Arming denied: Resolve system health failures first")
                    return RESULT_TEMP_REJECTED
            self.armed = True
            self.armed_at = now
            self.motors[self.i] = True
            self.taken_off = False
            self.landed_at = None
            p0 = self.pos_ned
            self.hold_ned = (float(p0[0]), float(p0[1]), float(p0[2]))
            self._move_home()
            self._text(SEV_INFO, "Armed by external command" if self.px4 else "Arming motors")
            return RESULT_ACCEPTED
        if not self.armed:
            return RESULT_ACCEPTED
        if not self.on_ground and not force:
            self._text(SEV_CRITICAL, "Disarming denied: not landed" if self.px4 else "Disarm: vehicle in the air")
            return RESULT_DENIED if self.px4 else RESULT_FAILED
        self._disarm("Disarmed by external command" if self.px4 else "Disarming motors")
        return RESULT_ACCEPTED

    def _takeoff(self, p: list[float], now: float) -> int:
        if not self.armed:
            return RESULT_DENIED if self.px4 else RESULT_FAILED
        if not self.estimate_ok:
            return RESULT_DENIED if self.px4 else RESULT_FAILED
        if self.px4:
            alt = self.params["MIS_TAKEOFF_ALT"]
            if _finite(p[6]) and p[6] - self.cfg.home_alt_m > 0.5:
                alt = p[6] - self.cfg.home_alt_m  # p7 is AMSL on PX4
            self.takeoff_alt_m = min(alt, self.params["GF_MAX_VER_DIST"] or alt)
            self._set_mode(PX4_AUTO, PX4_SUB_TAKEOFF)
        else:
            if self.main != AP_GUIDED:
                self._text(SEV_WARNING, "Takeoff: not in GUIDED")
                return RESULT_FAILED
            if not _finite(p[6]) or p[6] <= 0:
                return RESULT_FAILED
            if not self.on_ground:
                return RESULT_FAILED
            self.takeoff_alt_m = min(p[6], self.params["FENCE_ALT_MAX"] or p[6])
            self.target = None
        self.taken_off = True
        self._takeoff_started = now
        pos = self.pos_ned
        self.hold_ned = (float(pos[0]), float(pos[1]), -self.takeoff_alt_m)
        return RESULT_ACCEPTED

    def _set_mode_command(self, msg: Any, p: list[float], now: float) -> list[MessageSpec]:
        cmd = CMD_DO_SET_MODE
        if not _finite(p[0], p[1]):
            return [self._ack(msg, cmd, RESULT_DENIED)]
        if not int(p[0]) & MODE_FLAG_CUSTOM:
            return [self._ack(msg, cmd, RESULT_UNSUPPORTED)]
        main, sub = int(p[1]), int(p[2]) if _finite(p[2]) else 0
        return self._request_mode(msg, main, sub, now)

    def _on_set_mode(self, msg: Any, now: float) -> list[MessageSpec]:
        if msg.target_system not in (0, self.cfg.sysid):
            return []
        if self.px4:
            main = (msg.custom_mode >> 16) & 0xFF
            sub = (msg.custom_mode >> 24) & 0xFF
        else:
            main, sub = msg.custom_mode, 0
        return self._request_mode(msg, main, sub, now, ack=False)

    def _request_mode(self, msg: Any, main: int, sub: int, now: float, ack: bool = True) -> list[MessageSpec]:
        cmd = CMD_DO_SET_MODE

        def reply(result: int) -> list[MessageSpec]:
            return [self._ack(msg, cmd, result)] if ack else []

        if self.px4:
            if main == PX4_OFFBOARD:
                alive = now - self.target_time < 0.5
                if not alive:
                    self._text(SEV_WARNING, "Switching to Offboard rejected: no setpoints")
                    return reply(RESULT_TEMP_REJECTED)
                if self._stream_age(now) >= 1.0:
                    self._enter_offboard(now)
                    return reply(RESULT_ACCEPTED)
                self.pending_offboard = (msg.get_srcSystem(), msg.get_srcComponent(), now)
                return reply(RESULT_IN_PROGRESS)
            if main == PX4_AUTO and sub in (PX4_SUB_LOITER, PX4_SUB_RTL, PX4_SUB_LAND, PX4_SUB_TAKEOFF):
                if sub in (PX4_SUB_RTL, PX4_SUB_LAND) and (not self.armed or self.on_ground):
                    return reply(RESULT_DENIED)
                if sub == PX4_SUB_TAKEOFF:
                    return reply(self._takeoff([math.nan] * 7, now))
                self._set_mode(main, sub)
                if sub == PX4_SUB_LOITER:
                    self.user_offboard = False
                return reply(RESULT_ACCEPTED)
            if main in (PX4_POSCTL, PX4_MANUAL):
                self.user_offboard = False
                self._set_mode(main, 0)
                return reply(RESULT_ACCEPTED)
            return reply(RESULT_UNSUPPORTED)
        if main in (AP_GUIDED, AP_LOITER, AP_BRAKE, AP_STABILIZE):
            if main in (AP_GUIDED, AP_LOITER) and not self.estimate_ok:
                self._text(SEV_WARNING, "Flight mode change failed: need position estimate")
                return reply(RESULT_FAILED)
            self._set_mode(main, 0)
            if main == AP_GUIDED:
                self.target = None
            return reply(RESULT_ACCEPTED)
        if main in (AP_LAND, AP_RTL):
            if not self.estimate_ok and main == AP_RTL:
                return reply(RESULT_FAILED)
            self._set_mode(main, 0)
            return reply(RESULT_ACCEPTED)
        return reply(RESULT_UNSUPPORTED)

    def _enter_offboard(self, now: float) -> None:
        self._set_mode(PX4_OFFBOARD, 0)
        self.user_offboard = True
        self.offboard_lost = False
        if self.armed and self.on_ground and not self.taken_off:
            # PX4 flies off the ground in offboard when the set-point climbs
            self.taken_off = True
            self._takeoff_started = now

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
            return RESULT_DENIED
        mid, us = int(p[0]), float(p[1])
        if mid not in _STREAMABLE:
            return RESULT_UNSUPPORTED
        if mid == 49 and self.px4:
            # as PX4 (release/1.16 SITL, measured): accepted, but GPS_GLOBAL_ORIGIN comes only
            # when asked for with REQUEST_MESSAGE
            return RESULT_ACCEPTED
        if us < 0:
            self.intervals.pop(mid, None)
        elif us == 0:
            self._default_streams_for(mid)
        else:
            self.intervals[mid] = max(us * 1e-6, 0.002)
        self.next_due.pop(mid, None)
        return RESULT_ACCEPTED

    def _default_streams_for(self, mid: int) -> None:
        saved = dict(self.intervals)
        self._default_streams()
        default = self.intervals.get(mid)
        self.intervals = saved
        if default is None:
            self.intervals.pop(mid, None)
        else:
            self.intervals[mid] = default

    def _on_request_data_stream(self, msg: Any, now: float) -> list[MessageSpec]:
        # ArduPilot's legacy stream groups: all position-ish messages at the given rate
        if not self._for_me(msg):
            return []
        rate = int(msg.req_message_rate)
        ids = (1, 24, 30, 32, 33, 147, 245, 242) if msg.req_stream_id in (0, 1, 2, 6, 10, 11, 12) else ()
        for mid in ids:
            if msg.start_stop and rate > 0:
                self.intervals[mid] = 1.0 / rate
            else:
                self.intervals.pop(mid, None)
        return []

    def _on_set_position_target_local_ned(self, msg: Any, now: float) -> list[MessageSpec]:
        if not self._for_me(msg) or msg.target_system == 0:
            return []
        frame = int(msg.coordinate_frame)
        allowed = (FRAME_LOCAL_NED, FRAME_BODY_NED) if self.px4 else (FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED, FRAME_BODY_NED, FRAME_BODY_OFFSET_NED)
        if frame not in allowed:
            return []
        mask = int(msg.type_mask)
        pos = None if mask & (TM_X | TM_Y | TM_Z) else (msg.x, msg.y, msg.z)
        vel = None if mask & (TM_VX | TM_VY | TM_VZ) else (msg.vx, msg.vy, msg.vz)
        yaw = None if mask & TM_YAW else msg.yaw
        cur = self.pos_ned
        if pos is not None and frame in (FRAME_LOCAL_OFFSET_NED, FRAME_BODY_OFFSET_NED):
            pos = (cur[0] + pos[0], cur[1] + pos[1], cur[2] + pos[2])
        return self._accept_target(pos, vel, yaw, now, frame, mask)

    def _on_set_position_target_global_int(self, msg: Any, now: float) -> list[MessageSpec]:
        if not self._for_me(msg) or msg.target_system == 0:
            return []
        frame = int(msg.coordinate_frame)
        allowed = (FRAME_GLOBAL, FRAME_GLOBAL_INT) if self.px4 else (FRAME_GLOBAL, FRAME_GLOBAL_INT, FRAME_GLOBAL_REL, FRAME_GLOBAL_REL_INT, FRAME_TERRAIN, FRAME_TERRAIN_INT)
        if frame not in allowed:
            return []
        mask = int(msg.type_mask)
        pos = None
        if not mask & (TM_X | TM_Y | TM_Z):
            lat, lon = msg.lat_int * 1e-7, msg.lon_int * 1e-7
            if not (-90 <= lat <= 90 and -180 <= lon <= 180) or not _finite(msg.alt):
                return []
            n, e = self.global_to_ned(lat, lon)
            alt_rel = msg.alt - self.cfg.home_alt_m if frame in (FRAME_GLOBAL, FRAME_GLOBAL_INT) else msg.alt
            pos = (n, e, -alt_rel)
        vel = None if mask & (TM_VX | TM_VY | TM_VZ) else (msg.vx, msg.vy, msg.vz)
        yaw = None if mask & TM_YAW else msg.yaw
        return self._accept_target(pos, vel, yaw, now, FRAME_LOCAL_NED, mask)

    def _accept_target(self, pos: Any, vel: Any, yaw: Any, now: float, frame: int, mask: int) -> list[MessageSpec]:
        vals = [v for t in (pos, vel) if t is not None for v in t] + ([yaw] if yaw is not None else [])
        if not _finite(*vals) or (pos is None and vel is None):
            self._text(SEV_WARNING, "Rejected set-point: not finite")
            return []
        if pos is not None and max(abs(v) for v in pos) > MAX_SETPOINT_M:
            self._text(SEV_WARNING, "Rejected set-point: out of range")
            return []
        if vel is not None and max(abs(v) for v in vel) > 100.0:
            self._text(SEV_WARNING, "Rejected set-point: velocity out of range")
            return []
        if pos is not None:
            pos = self._clamp_fence(tuple(float(v) for v in pos))
        if not self.px4 and self.armed and self.on_ground and self.taken_off:
            # observed on ArduCopter: a position target while still landed replaces the take-off
            self.taken_off = False
            self._text(SEV_WARNING, "Takeoff cancelled by position target")
        self.target = {"pos": pos, "vel": vel, "yaw": yaw, "frame": frame, "mask": mask}
        self.target_time = now
        self.sp_times.append(now)
        return []

    def _on_param_request_read(self, msg: Any, now: float) -> list[MessageSpec]:
        if not self._for_me(msg):
            return []
        names = list(self.params)
        name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="ignore")
        name = name.rstrip("\x00")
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
        name = (msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="ignore")).rstrip("\x00")
        if name not in self.params or not _finite(msg.param_value):
            return []
        self.params[name] = float(msg.param_value)
        return [self._param_value(name)]

    def _param_value(self, name: str) -> MessageSpec:
        names = list(self.params)
        return ("param_value", {"param_id": name.encode(), "param_value": float(self.params[name]), "param_type": 9,
                                "param_count": len(names), "param_index": names.index(name)})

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
        if not self.armed and self.pending_offboard is None and not self.statustext_queue:
            # idle on the ground: nothing to decide (the hot path for parked fleets)
            self._write_sp()
            return _NOTHING
        out: list[MessageSpec] = []
        if self.px4 and self.pending_offboard is not None:
            sysid, compid, since = self.pending_offboard
            if now - self.target_time >= 0.5:
                self.pending_offboard = None
                out.append(("command_ack", {"command": CMD_DO_SET_MODE, "result": RESULT_TEMP_REJECTED, "progress": 0,
                                            "target_system": sysid, "target_component": compid}))
            elif self._stream_age(now) >= 1.0:
                self.pending_offboard = None
                self._enter_offboard(now)
                out.append(("command_ack", {"command": CMD_DO_SET_MODE, "result": RESULT_ACCEPTED, "progress": 100,
                                            "target_system": sysid, "target_component": compid}))
        self._failsafes(now)
        self._flight_logic(now)
        out.extend(self.statustext_queue)
        self.statustext_queue = []
        return out

    def _failsafes(self, now: float) -> None:
        if not self.armed:
            return
        in_air = not self.on_ground
        if self.px4 and self._in_offboard() and now - self.target_time > self.params["COM_OF_LOSS_T"]:
            self.offboard_lost = True
            act = int(self.params["COM_OBL_RC_ACT"])
            msg = "Failsafe: offboard control lost, "
            if act == 4:
                self._land(msg)
            elif act == 3:
                self._rtl(msg)
            elif act in (6, 7):
                self._disarm(msg + "terminate")
            else:
                self._hold(msg)
        if self.gcs_heartbeat_at is not None and in_air and not self.gcs_lost:
            timeout = self.params["COM_DL_LOSS_T"] if self.px4 else self.params["FS_GCS_TIMEOUT"]
            if now - self.gcs_heartbeat_at > timeout:
                self.gcs_lost = True
                act = int(self.params["NAV_DLL_ACT"] if self.px4 else self.params["FS_GCS_ENABLE"])
                msg = "Failsafe: no GCS, "
                if self.px4:
                    if act == 1:
                        self._hold(msg)
                    elif act == 2:
                        self._rtl(msg)
                    elif act == 3:
                        self._land(msg)
                else:
                    if act in (1, 3):
                        self._rtl(msg)
                    elif act in (4, 5):
                        self._land(msg)
        if in_air and not self.gps_ok and not self._is_landing():
            self._land("Failsafe: GPS lost, ")
        rem = self.battery_remaining()
        if in_air and rem < 0.12 and not self._is_landing() and not self._is_rtl():
            self._rtl("Failsafe: low battery, ") if rem >= 0.07 else self._land("Failsafe: battery critical, ")

    def _is_landing(self) -> bool:
        return (self.main, self.sub) == (PX4_AUTO, PX4_SUB_LAND) if self.px4 else self.main == AP_LAND

    def _is_rtl(self) -> bool:
        return (self.main, self.sub) == (PX4_AUTO, PX4_SUB_RTL) if self.px4 else self.main == AP_RTL

    def _write_sp(self, pos: Any = None, vel: Any = None, yaw: Any = None, descend: bool = False) -> None:
        key = (pos, vel, yaw, descend)
        if key == self._last_sp:
            return  # unchanged: skip the array writes (the hot path at 50 Hz x N vehicles)
        self._last_sp = key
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
        if self.on_ground and not self.taken_off:
            # spinning on the ground, waiting for a take-off
            self._write_sp(pos=(here[0], here[1], 0.0))
            delay = self.params["COM_DISARM_PRFLT"] if self.px4 else self.params["DISARM_DELAY"]
            if delay > 0 and now - self.armed_at > delay:
                self._disarm("Disarming: no take-off" if self.px4 else "Disarming motors")
            return
        if self._is_landing():
            self._write_sp(pos=(here[0], here[1], 0.0), descend=True)
        elif self._is_rtl():
            self._rtl_logic(here)
        elif self.px4 and (self.main, self.sub) == (PX4_AUTO, PX4_SUB_TAKEOFF):
            assert self.hold_ned is not None
            self._write_sp(pos=self.hold_ned)
            if abs(here[2] - self.hold_ned[2]) < 0.3:
                target = self.hold_ned
                self._set_mode(PX4_AUTO, PX4_SUB_LOITER)
                self.hold_ned = target  # hold the take-off point, not where the switch happened
        elif self._in_offboard() and self.target is not None:
            t = self.target
            self._write_sp(pos=t["pos"], vel=t["vel"], yaw=t["yaw"])
        else:
            # hold modes, offboard before the first set-point, ArduPilot's take-off climb
            self._write_sp(pos=self.hold_ned or here)
        # landed detection and auto-disarm
        if self.on_ground and self.taken_off and (self._is_landing() or now - getattr(self, "_takeoff_started", now) > 2.0):
            if self.landed_at is None:
                self.landed_at = now
                self._text(SEV_INFO, "Landing detected")
            delay = self.params["COM_DISARM_LAND"] if self.px4 else 0.5
            if now - self.landed_at >= delay:
                self._disarm("Disarmed after landing" if self.px4 else "Disarming motors")
                if self.px4:
                    self._move_home()  # PX4 sets home where it lands
                    if self.user_offboard:
                        # and returns to the last mode a user selected that allows arming: OFFBOARD
                        # after an offboard flight (release/1.16 SITL, measured)
                        self._set_mode(PX4_OFFBOARD, 0)
        elif not self.on_ground:
            self.landed_at = None

    def _rtl_logic(self, here: tuple[float, float, float]) -> None:
        ret_alt = self.params["RTL_RETURN_ALT"] if self.px4 else self.params["RTL_ALT"] / 100.0
        climb_to = -max(ret_alt, -here[2])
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
            return LANDED_ON_GROUND
        if self._is_landing():
            return LANDED_LANDING
        if self.px4 and (self.main, self.sub) == (PX4_AUTO, PX4_SUB_TAKEOFF):
            return LANDED_TAKEOFF
        return LANDED_IN_AIR

    def _heartbeat(self) -> MessageSpec:
        base = MODE_FLAG_CUSTOM | MODE_FLAG_STABILIZE | (MODE_FLAG_ARMED if self.armed else 0)
        if self._in_offboard():
            base |= MODE_FLAG_GUIDED
        custom = (self.main << 16) | (self.sub << 24) if self.px4 else self.main
        status = STATE_ACTIVE if self.armed else STATE_STANDBY
        if self.gcs_lost or self.offboard_lost or not self.gps_ok:
            status = STATE_CRITICAL
        return ("heartbeat", {"type": MAV_TYPE_QUADROTOR, "autopilot": MAV_AUTOPILOT_PX4 if self.px4 else MAV_AUTOPILOT_ARDUPILOTMEGA,
                              "base_mode": base, "custom_mode": custom, "system_status": status, "mavlink_version": 3})

    def _sys_status(self) -> MessageSpec:
        present = SENSOR_GYRO | SENSOR_ACCEL | SENSOR_MAG | SENSOR_BARO | SENSOR_GPS | SENSOR_PREARM
        health = SENSOR_GYRO | SENSOR_ACCEL | SENSOR_MAG | SENSOR_BARO
        if self.gps_ok and self.estimate_ok:
            health |= SENSOR_GPS
        if self.estimate_ok and self.battery_remaining() >= 0.2 and self._inside_fence(self.pos_ned):
            health |= SENSOR_PREARM
        rem = self.battery_remaining()
        return ("sys_status", {"onboard_control_sensors_present": present, "onboard_control_sensors_enabled": present,
                               "onboard_control_sensors_health": health, "load": 200, "voltage_battery": int(self._voltage() * 1000),
                               "current_battery": 1500 if self.armed else 50, "battery_remaining": int(rem * 100),
                               "drop_rate_comm": 0, "errors_comm": 0, "errors_count1": 0, "errors_count2": 0,
                               "errors_count3": 0, "errors_count4": 0})

    def _voltage(self) -> float:
        return 14.0 + 2.8 * self.battery_remaining()

    def _noisy(self, p: np.ndarray) -> np.ndarray:
        if self.cfg.position_noise_m > 0.0:
            return p + self.rng.normal(0.0, self.cfg.position_noise_m, 3)
        return p

    def _local_position(self, now: float) -> MessageSpec | None:
        if not self.estimate_ok:
            return None
        snap = self.fleet.snapshot
        if snap is not None and self.cfg.position_noise_m <= 0.0:
            x, y, z = snap[0][self.i]
            vx, vy, vz = snap[1][self.i]
        else:
            x, y, z = self._noisy(self.pos_ned).tolist()
            vx, vy, vz = self.vel_ned.tolist()
        return ("local_position_ned", {"time_boot_ms": int((now - self.boot) * 1000) & 0xFFFFFFFF, "x": x, "y": y, "z": z,
                                       "vx": vx, "vy": vy, "vz": vz})

    def _global_position(self, now: float) -> MessageSpec | None:
        if not self.estimate_ok:
            return None
        n, e, d = self._noisy(self.pos_ned).tolist()
        vn, ve, vd = self.vel_ned.tolist()
        lat, lon = self.ned_to_global(n, e)
        hdg = int(math.degrees(float(self.fleet.yaw_rad[self.i])) % 360 * 100 + 0.5) % 36000
        return ("global_position_int", {"time_boot_ms": self._time_boot_ms(now), "lat": int(lat * 1e7 + 0.5), "lon": int(lon * 1e7 + 0.5),
                                        "alt": int((self.cfg.home_alt_m - d) * 1000 + 0.5), "relative_alt": int(-d * 1000 + 0.5),
                                        "vx": int(vn * 100), "vy": int(ve * 100), "vz": int(vd * 100), "hdg": hdg})

    def _attitude(self, now: float) -> MessageSpec:
        an, ae, _ = self.fleet.acc_ned[self.i].tolist()
        yaw = float(self.fleet.yaw_rad[self.i])
        c, s = math.cos(yaw), math.sin(yaw)
        roll = math.atan2(-s * an + c * ae, 9.80665)
        pitch = -math.atan2(c * an + s * ae, 9.80665)
        return ("attitude", {"time_boot_ms": self._time_boot_ms(now), "roll": roll, "pitch": pitch,
                             "yaw": yaw, "rollspeed": 0.0, "pitchspeed": 0.0, "yawspeed": 0.0})

    def _gps_raw(self, now: float) -> MessageSpec:
        p = self.pos_ned
        lat, lon = self.ned_to_global(float(p[0]), float(p[1]))
        ok = self.gps_ok
        return ("gps_raw_int", {"time_usec": int(now * 1e6), "fix_type": 3 if ok else 0, "lat": int(round(lat * 1e7)) if ok else 0,
                                "lon": int(round(lon * 1e7)) if ok else 0, "alt": int(round((self.cfg.home_alt_m - p[2]) * 1000)),
                                "eph": 80 if ok else UINT16_MAX, "epv": 120 if ok else UINT16_MAX, "vel": int(np.hypot(*self.vel_ned[:2]) * 100),
                                "cog": UINT16_MAX, "satellites_visible": 12 if ok else 0})

    def _battery(self, now: float) -> MessageSpec:
        rem = self.battery_remaining()
        cells = [int(self._voltage() * 1000 / 4)] * 4 + [UINT16_MAX] * 6
        used = float(self.fleet.energy_used_wh[self.i])
        return ("battery_status", {"id": 0, "battery_function": 1, "type": 1, "temperature": 2500, "voltages": cells,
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
        return ("extended_sys_state", {"vtol_state": 0, "landed_state": self.landed_state()})

    def _position_target(self, now: float) -> MessageSpec | None:
        pos = self.sp.pos_ned[self.i]
        if np.isnan(pos[0]):
            return None
        return ("position_target_local_ned", {"time_boot_ms": self._time_boot_ms(now), "coordinate_frame": FRAME_LOCAL_NED,
                                              "type_mask": 0x09F8, "x": float(pos[0]), "y": float(pos[1]), "z": float(pos[2]),
                                              "vx": 0.0, "vy": 0.0, "vz": 0.0, "afx": 0.0, "afy": 0.0, "afz": 0.0,
                                              "yaw": 0.0, "yaw_rate": 0.0})

    def _autopilot_version(self) -> MessageSpec:
        version = (1 << 24) | (15 << 16) | (0 << 8) | 255 if self.px4 else (4 << 24) | (7 << 16) | 0
        return ("autopilot_version", {"capabilities": CAPABILITIES, "flight_sw_version": version, "middleware_sw_version": 0,
                                      "os_sw_version": 0, "board_version": 0, "flight_custom_version": [0] * 8,
                                      "middleware_custom_version": [0] * 8, "os_custom_version": [0] * 8, "vendor_id": 0,
                                      "product_id": 0, "uid": 1000 + self.cfg.sysid})

    def _gps_origin(self, now: float) -> MessageSpec:
        c = self.cfg
        return ("gps_global_origin", {"latitude": int(round(c.home_lat_deg * 1e7)), "longitude": int(round(c.home_lon_deg * 1e7)),
                                      "altitude": int(round(c.home_alt_m * 1000)), "time_usec": int(now * 1e6)})

    def _one_message(self, mid: int, now: float) -> MessageSpec | None:
        fn = _MAKERS.get(mid)
        return fn(self, now) if fn else None

    def telemetry(self, now: float, skip_local_position: bool = False) -> list[MessageSpec]:
        """The stream messages due at ``now`` (a failed vehicle sends nothing).

        Args:
            now: simulation time [s].
            skip_local_position: the fleet packs LOCAL_POSITION_NED for this tick itself.
        """
        self._now = now
        if self.failed:
            return []
        out: list[MessageSpec] = []
        if not self.px4 and self.estimate_ok and not self.origin_sent:
            self.origin_sent = True
            out.append(self._gps_origin(now))
            self._text(SEV_INFO, "EKF3 IMU0 is using GPS")
        next_due = self.next_due
        for mid, interval in self.intervals.items():
            due = next_due.get(mid, now)
            if now + 1e-9 >= due:
                if mid == 32 and skip_local_position:
                    continue
                fn = _MAKERS.get(mid)
                spec = fn(self, now) if fn else None
                if spec is not None:
                    out.append(spec)
                # no burst after a pause: schedule from now if we fell behind
                nxt = due + interval
                next_due[mid] = nxt if nxt > now else now + interval
        out.extend(self.statustext_queue)
        self.statustext_queue = []
        return out


_NOTHING: list[MessageSpec] = []
"""Shared empty reply (never mutated)."""

_MAKERS: dict[int, Callable[[Autopilot, float], MessageSpec | None]] = {
    0: lambda a, now: a._heartbeat(),
    1: lambda a, now: a._sys_status(),
    24: Autopilot._gps_raw,
    30: Autopilot._attitude,
    32: Autopilot._local_position,
    33: Autopilot._global_position,
    49: Autopilot._gps_origin,
    85: Autopilot._position_target,
    147: Autopilot._battery,
    148: lambda a, now: a._autopilot_version(),
    242: Autopilot._home_position,
    245: lambda a, now: a._extended_sys_state(),
}
"""Message id -> the method that makes it."""

_STREAMABLE = set(_MAKERS)

# keep the name referenced for linters: the dialect module is part of the codec's contract
_ = mavlink
