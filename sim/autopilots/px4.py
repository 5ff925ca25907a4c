"""The PX4 personality (HEARTBEAT.autopilot MAV_AUTOPILOT_PX4), as measured on release/1.16 SITL.

Everything PX4 does its own way, in one place:

- Modes are PX4 custom main/sub modes (custom_mode = main << 16 | sub << 24): AUTO.LOITER
  (HOLD, the boot mode), AUTO.TAKEOFF, AUTO.LAND, AUTO.RTL, OFFBOARD, POSCTL, MANUAL.
- OFFBOARD is entered only once a set-point stream has lasted about a second: the switch is
  answered IN_PROGRESS and completes (ACK ACCEPTED, progress 100) or fails (TEMPORARILY_REJECTED)
  later; without set-points it is refused at once.
- Arming is refused in OFFBOARD without set-points ("No offboard signal"); refusals are DENIED.
- Take-off goes to MIS_TAKEOFF_ALT, or to param 7 when it is given (AMSL), in AUTO.TAKEOFF, which
  switches to HOLD at the top. In OFFBOARD an armed vehicle takes off by itself when the
  set-point climbs.
- Set-points are obeyed in MAV_FRAME_LOCAL_NED and BODY_NED (local) and GLOBAL / GLOBAL_INT.
- Offboard loss: after COM_OF_LOSS_T without set-points in OFFBOARD, COM_OBL_RC_ACT; data-link
  loss after COM_DL_LOSS_T, NAV_DLL_ACT. Any GCS heartbeat keeps the link alive.
- Geofence GF_MAX_HOR_DIST / GF_MAX_VER_DIST; RTL at RTL_RETURN_ALT.
- Disarms COM_DISARM_LAND after landing and moves home there; returns to OFFBOARD after an
  offboard flight (the last mode a user chose that allows arming).
- GPS_GLOBAL_ORIGIN only on REQUEST_MESSAGE (a SET_MESSAGE_INTERVAL for it is accepted and has no
  effect); streams at PX4 SITL's rates from boot.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

from pymavlink import mavutil

from ..codec import MessageSpec, mavlink
from . import register
from .core import ACCEPTED, DENIED, IN_PROGRESS, TEMPORARILY_REJECTED, UNSUPPORTED, Autopilot, Mode, _finite

__all__ = ("PX4",)

MAIN_MANUAL = mavutil.PX4_CUSTOM_MAIN_MODE_MANUAL
MAIN_POSCTL = mavutil.PX4_CUSTOM_MAIN_MODE_POSCTL
MAIN_AUTO = mavutil.PX4_CUSTOM_MAIN_MODE_AUTO
MAIN_OFFBOARD = mavutil.PX4_CUSTOM_MAIN_MODE_OFFBOARD
SUB_TAKEOFF = mavutil.PX4_CUSTOM_SUB_MODE_AUTO_TAKEOFF
SUB_LOITER = mavutil.PX4_CUSTOM_SUB_MODE_AUTO_LOITER
SUB_RTL = mavutil.PX4_CUSTOM_SUB_MODE_AUTO_RTL
SUB_LAND = mavutil.PX4_CUSTOM_SUB_MODE_AUTO_LAND

HOLD: Mode = (MAIN_AUTO, SUB_LOITER)
OFFBOARD: Mode = (MAIN_OFFBOARD, 0)

PARAMS: dict[str, float] = {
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
    "MPC_LAND_ALT1": 10.0,  # above: the landing descends at MPC_Z_VEL_MAX_DN; down to ALT2 a blend
    "MPC_LAND_ALT2": 5.0,  # below: MPC_LAND_SPEED
    "GF_MAX_HOR_DIST": 2000.0,
    "GF_MAX_VER_DIST": 500.0,
    "MAV_SYS_ID": 1.0,
    "BAT_LOW_THR": 0.15,
    "BAT_CRIT_THR": 0.07,
}

# PX4 parameter values (PX4's parameter reference; not MAVLink enums)
OBL_RTL, OBL_LAND, OBL_TERMINATE, OBL_LOCKDOWN = 3, 4, 6, 7
"""COM_OBL_RC_ACT: offboard-loss actions (anything else holds)."""
DLL_HOLD, DLL_RTL, DLL_LAND = 1, 2, 3
"""NAV_DLL_ACT: data-link-loss actions (0 disabled)."""

_m = mavlink
GPS_GLOBAL_ORIGIN_ID: int = _m.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN


@register("px4")
class PX4(Autopilot):
    """A PX4 multicopter."""

    mav_autopilot = _m.MAV_AUTOPILOT_PX4
    default_params = PARAMS
    sysid_param = "MAV_SYS_ID"
    default_ekf_delay_s = 1.0
    default_rates_hz: ClassVar[dict[int, float]] = {
        _m.MAVLINK_MSG_ID_HEARTBEAT: 1.0, _m.MAVLINK_MSG_ID_SYS_STATUS: 2.0,
        _m.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 50.0, _m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 50.0,
        _m.MAVLINK_MSG_ID_ATTITUDE: 50.0, _m.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 50.0,
        _m.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0, _m.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
        _m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0, _m.MAVLINK_MSG_ID_GPS_RAW_INT: 5.0,
    }
    local_frames = (_m.MAV_FRAME_LOCAL_NED, _m.MAV_FRAME_BODY_NED)
    global_frames = (_m.MAV_FRAME_GLOBAL, _m.MAV_FRAME_GLOBAL_INT)
    refused = DENIED
    flight_sw_version = (1 << 24) | (15 << 16) | (0 << 8) | 255  # 1.15.0 release (type 255)
    texts: ClassVar[dict[str, str]] = {
        "no_estimate": "Arming denied: no position estimate",
        "outside_fence": "Arming denied: outside geofence",
        "low_battery": "Arming denied: low battery",
        "armed": "Armed by external command",
        "disarm_in_air": "Disarming denied: not landed",
        "disarmed": "Disarmed by external command",
        "idle_disarm": "Disarming: no take-off",
        "landed_disarm": "Disarmed after landing",
    }
    pre_takeoff_disarm_param = "COM_DISARM_PRFLT"
    sitl_layout = "px4"
    initial_mode = HOLD
    mode_hold = HOLD
    hold_modes = frozenset({HOLD})
    mode_land = (MAIN_AUTO, SUB_LAND)
    mode_rtl = (MAIN_AUTO, SUB_RTL)
    mode_offboard = OFFBOARD
    mode_takeoff = (MAIN_AUTO, SUB_TAKEOFF)
    mode_names: ClassVar[dict[Mode, str]] = {
        OFFBOARD: "OFFBOARD", (MAIN_AUTO, SUB_TAKEOFF): "TAKEOFF", HOLD: "HOLD", (MAIN_AUTO, SUB_RTL): "RTL",
        (MAIN_AUTO, SUB_LAND): "LAND", (MAIN_MANUAL, 0): "MANUAL", (MAIN_POSCTL, 0): "POSCTL",
    }

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.announcing = False  # PX4 sends nothing unasked beyond its streams
        self.user_offboard = False
        """The last mode a ground station selected was OFFBOARD (it returns there after landing)."""

    def custom_mode(self) -> int:
        return (self.main << 16) | (self.sub << 24)

    def decode_custom_mode(self, custom_mode: int) -> Mode:
        return ((custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF)

    speed_params = (("MPC_XY_VEL_MAX", 1.0), ("MPC_Z_VEL_MAX_UP", 1.0), ("MPC_Z_VEL_MAX_DN", 1.0))
    land_params = (("MPC_LAND_SPEED", 1.0), ("MPC_LAND_ALT2", 1.0), ("MPC_LAND_ALT1", 1.0))

    def fence_limits(self) -> tuple[float, float]:
        return self.params["GF_MAX_HOR_DIST"], self.params["GF_MAX_VER_DIST"]

    def rtl_alt_m(self) -> float:
        return self.params["RTL_RETURN_ALT"]

    def arm_refusal(self, now: float) -> tuple[int, str] | None:
        if self.mode == OFFBOARD and now - self.target_time >= 0.5:
            # disarmed in OFFBOARD without set-points: "No offboard signal", not armable
            return TEMPORARILY_REJECTED, "Arming denied: Resolve system health failures first"
        return None

    def takeoff(self, p: list[float], now: float) -> int:
        alt = self.params["MIS_TAKEOFF_ALT"]
        if _finite(p[6]) and p[6] - self.cfg.home_alt_m > 0.5:
            alt = p[6] - self.cfg.home_alt_m  # p7 is AMSL on PX4
        alt = min(alt, self.params["GF_MAX_VER_DIST"] or alt)
        self._set_mode(*self.mode_takeoff)
        return self._start_takeoff(alt, now)

    def request_mode(self, msg: Any, mode: Mode, now: float) -> int:
        main, sub = mode
        if main == MAIN_OFFBOARD:
            if now - self.target_time >= 0.5:
                self._text(_m.MAV_SEVERITY_WARNING, "Switching to Offboard rejected: no setpoints")
                return TEMPORARILY_REJECTED
            if self._stream_age(now) >= 1.0:
                self._enter_offboard(now)
                return ACCEPTED
            self.in_progress = (_m.MAV_CMD_DO_SET_MODE, msg.get_srcSystem(), msg.get_srcComponent(), now)
            return IN_PROGRESS
        if main == MAIN_AUTO and sub in (SUB_LOITER, SUB_RTL, SUB_LAND, SUB_TAKEOFF):
            if sub in (SUB_RTL, SUB_LAND) and (not self.armed or self.on_ground):
                return DENIED
            if sub == SUB_TAKEOFF:
                return self._takeoff([math.nan] * 7, now)
            self._set_mode(main, sub)
            if sub == SUB_LOITER:
                self.user_offboard = False
            return ACCEPTED
        if main in (MAIN_POSCTL, MAIN_MANUAL):
            self.user_offboard = False
            self._set_mode(main, 0)
            return ACCEPTED
        return UNSUPPORTED

    def _enter_offboard(self, now: float) -> None:
        self._set_mode(*OFFBOARD)
        self.user_offboard = True
        self.offboard_lost = False
        if self.armed and self.on_ground and not self.taken_off:
            # PX4 flies off the ground in offboard when the set-point climbs
            self.taken_off = True
            self._takeoff_started = now

    def progress(self, now: float) -> list[MessageSpec]:
        # the only command PX4 answers IN_PROGRESS here: the switch to OFFBOARD
        assert self.in_progress is not None
        command, sysid, compid, _since = self.in_progress
        if now - self.target_time >= 0.5:
            result, progress = TEMPORARILY_REJECTED, 0
        elif self._stream_age(now) >= 1.0:
            self._enter_offboard(now)
            result, progress = ACCEPTED, 100
        else:
            return []
        self.in_progress = None
        return [("command_ack", {"command": command, "result": result, "progress": progress,
                                 "target_system": sysid, "target_component": compid})]

    def offboard_deadline(self) -> float:
        return self.target_time + self.params["COM_OF_LOSS_T"]

    def offboard_failsafe(self, now: float) -> None:
        if now - self.target_time <= self.params["COM_OF_LOSS_T"]:
            return
        self.offboard_lost = True
        act = int(self.params["COM_OBL_RC_ACT"])
        prefix = "Failsafe: offboard control lost, "
        if act == OBL_LAND:
            self._land(prefix)
        elif act == OBL_RTL:
            self._rtl(prefix)
        elif act in (OBL_TERMINATE, OBL_LOCKDOWN):
            self._disarm(prefix + "terminate")
        else:
            self._hold(prefix)

    def datalink_timeout_s(self) -> float:
        return self.params["COM_DL_LOSS_T"]

    def datalink_lost(self, prefix: str) -> None:
        act = int(self.params["NAV_DLL_ACT"])
        if act == DLL_HOLD:
            self._hold(prefix)
        elif act == DLL_RTL:
            self._rtl(prefix)
        elif act == DLL_LAND:
            self._land(prefix)

    def landed_disarm_delay_s(self) -> float:
        return self.params["COM_DISARM_LAND"]

    def after_landed_disarm(self) -> None:
        self._move_home()  # PX4 sets home where it lands
        if self.user_offboard:
            # and returns to the last mode a user selected that allows arming: OFFBOARD after an
            # offboard flight (release/1.16 SITL, measured)
            self._set_mode(*OFFBOARD)

    def interval_ignored(self, mid: int) -> bool:
        # release/1.16 SITL, measured: accepted, but GPS_GLOBAL_ORIGIN comes only when asked for
        # with REQUEST_MESSAGE
        return mid == GPS_GLOBAL_ORIGIN_ID
