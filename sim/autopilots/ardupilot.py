"""The ArduPilot personality (HEARTBEAT.autopilot MAV_AUTOPILOT_ARDUPILOTMEGA): ArduCopter 4.7.

Everything ArduCopter does its own way, in one place (mavlink.md section 7):

- Modes are ArduCopter mode numbers in custom_mode: STABILIZE (the boot mode), GUIDED, LOITER,
  RTL, LAND, BRAKE. GUIDED and LOITER need a position estimate.
- Arming and take-off are refused (FAILED, with a "PreArm:" text) until the position estimate is
  ready (about 8 s after boot here). Take-off only in GUIDED, on the ground, to param 7 metres
  above home; a position target while still landed cancels the take-off (the vehicle then
  disarms after DISARM_DELAY).
- Set-points are obeyed in the local NED, offset and body frames and every global frame
  (relative, AMSL, terrain).
- GCS failsafe: after FS_GCS_TIMEOUT without a heartbeat from its own GCS (MAV_GCS_SYSID),
  FS_GCS_ENABLE's action. No offboard-loss failsafe: GUIDED holds the last target.
- Fence FENCE_ENABLE / FENCE_RADIUS / FENCE_ALT_MAX; RTL at RTL_ALT (cm).
- Streams only when requested (SET_MESSAGE_INTERVAL or REQUEST_DATA_STREAM), but announces
  GPS_GLOBAL_ORIGIN once, unasked, when its EKF has an origin.
- Parameter names of 4.7 (MAV_SYSID, MAV_GCS_SYSID). ``ardupilot-4.6`` (:class:`ArduPilot46`) is
  the same vehicle with the names of 4.6 and older (SYSID_THISMAV, SYSID_MYGCS), which the ground
  station has to read as well.
"""

from __future__ import annotations

from typing import Any, ClassVar

from pymavlink.dialects.v20 import ardupilotmega as apm

from ..codec import MessageSpec, mavlink
from . import register
from .core import ACCEPTED, FAILED, UNSUPPORTED, Autopilot, Mode, _finite

__all__ = ("ArduPilot", "ArduPilot46")

STABILIZE = apm.COPTER_MODE_STABILIZE
GUIDED = apm.COPTER_MODE_GUIDED
LOITER = apm.COPTER_MODE_LOITER
RTL = apm.COPTER_MODE_RTL
LAND = apm.COPTER_MODE_LAND
BRAKE = apm.COPTER_MODE_BRAKE

PARAMS: dict[str, float] = {
    # ArduPilot 4.7 names (4.6 and older: SYSID_THISMAV, SYSID_MYGCS; the personality emulates 4.7)
    "MAV_SYSID": 1.0,
    "MAV_GCS_SYSID": 255.0,
    "FS_GCS_ENABLE": 1.0,  # 1 RTL
    "FS_GCS_TIMEOUT": 5.0,
    "DISARM_DELAY": 10.0,
    "RTL_ALT": 1500.0,  # cm
    "WP_SPD": 10.0,  # m/s (4.6: WPNAV_SPEED 1000 cm/s)
    "WP_SPD_UP": 2.5,
    "WP_SPD_DN": 1.5,
    "LAND_SPEED": 50.0,  # cm/s, below LAND_ALT_LOW
    "LAND_ALT_LOW": 1000.0,  # cm; above it LAND mode descends at WP_SPD_DN (LAND_SPEED_HIGH 0)
    "FENCE_ENABLE": 1.0,
    "FENCE_RADIUS": 2000.0,
    "FENCE_ALT_MAX": 500.0,
    "BATT_LOW_VOLT": 14.0,
    "BATT_CAPACITY": 5300.0,
}

# ArduCopter parameter values (ArduPilot's parameter reference; not MAVLink enums)
FS_GCS_RTL = (1, 3)
"""FS_GCS_ENABLE values that return (1 RTL, 3 SmartRTL or RTL)."""
FS_GCS_LAND = (4, 5)
"""FS_GCS_ENABLE values that land (4 SmartRTL or Land, 5 Land)."""

LANDED_DISARM_DELAY_S = 0.5
"""ArduCopter disarms this soon after its land detector fires."""

_m = mavlink


@register("ardupilot")
class ArduPilot(Autopilot):
    """An ArduCopter."""

    mav_autopilot = _m.MAV_AUTOPILOT_ARDUPILOTMEGA
    default_params = PARAMS
    sysid_param = "MAV_SYSID"
    default_ekf_delay_s = 8.0
    default_rates_hz: ClassVar[dict[int, float]] = {_m.MAVLINK_MSG_ID_HEARTBEAT: 1.0}
    local_frames = (_m.MAV_FRAME_LOCAL_NED, _m.MAV_FRAME_LOCAL_OFFSET_NED, _m.MAV_FRAME_BODY_NED, _m.MAV_FRAME_BODY_OFFSET_NED)
    global_frames = (_m.MAV_FRAME_GLOBAL, _m.MAV_FRAME_GLOBAL_INT, _m.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                     _m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, _m.MAV_FRAME_GLOBAL_TERRAIN_ALT, _m.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT)
    refused = FAILED
    flight_sw_version = (4 << 24) | (7 << 16) | 0
    texts: ClassVar[dict[str, str]] = {
        "no_estimate": "PreArm: Need Position Estimate",
        "outside_fence": "PreArm: vehicle outside fence",
        "low_battery": "PreArm: Battery low",
        "armed": "Arming motors",
        "disarm_in_air": "Disarm: vehicle in the air",
        "disarmed": "Disarming motors",
        "idle_disarm": "Disarming motors",
        "landed_disarm": "Disarming motors",
    }
    gcs_sysid_param: ClassVar[str] = "MAV_GCS_SYSID"
    """The parameter naming the ground station whose heartbeat counts for the GCS failsafe."""
    pre_takeoff_disarm_param = "DISARM_DELAY"
    sitl_layout = "ardupilot"
    initial_mode = (STABILIZE, 0)
    mode_hold = (BRAKE, 0)
    hold_modes = frozenset({(LOITER, 0), (BRAKE, 0)})
    mode_land = (LAND, 0)
    mode_rtl = (RTL, 0)
    mode_offboard = (GUIDED, 0)
    mode_names: ClassVar[dict[Mode, str]] = {
        (STABILIZE, 0): "STABILIZE", (GUIDED, 0): "GUIDED", (LOITER, 0): "LOITER", (RTL, 0): "RTL",
        (LAND, 0): "LAND", (BRAKE, 0): "BRAKE",
    }

    def custom_mode(self) -> int:
        return self.main

    def decode_custom_mode(self, custom_mode: int) -> Mode:
        return (custom_mode, 0)

    def fence_enabled(self) -> bool:
        return self.params.get("FENCE_ENABLE", 1.0) != 0

    speed_params = (("WP_SPD", 1.0), ("WP_SPD_UP", 1.0), ("WP_SPD_DN", 1.0))
    land_params = (("LAND_SPEED", 0.01), ("LAND_ALT_LOW", 0.01), ("LAND_ALT_LOW", 0.01))

    def fence_limits(self) -> tuple[float, float]:
        return self.params["FENCE_RADIUS"], self.params["FENCE_ALT_MAX"]

    def rtl_alt_m(self) -> float:
        return self.params["RTL_ALT"] / 100.0

    def takeoff(self, p: list[float], now: float) -> int:
        if self.mode != self.mode_offboard:
            self._text(_m.MAV_SEVERITY_WARNING, "Takeoff: not in GUIDED")
            return FAILED
        if not _finite(p[6]) or p[6] <= 0 or not self.on_ground:
            return FAILED
        self.target = None
        return self._start_takeoff(min(p[6], self.params["FENCE_ALT_MAX"] or p[6]), now)

    def request_mode(self, msg: Any, mode: Mode, now: float) -> int:
        main = mode[0]
        if main in (GUIDED, LOITER, BRAKE, STABILIZE):
            if main in (GUIDED, LOITER) and not self.estimate_ok:
                self._text(_m.MAV_SEVERITY_WARNING, "Flight mode change failed: need position estimate")
                return FAILED
            self._set_mode(main, 0)
            if main == GUIDED:
                self.target = None
            return ACCEPTED
        if main in (LAND, RTL):
            if not self.estimate_ok and main == RTL:
                return FAILED
            self._set_mode(main, 0)
            return ACCEPTED
        return UNSUPPORTED

    def counts_gcs_heartbeat(self, msg: Any) -> bool:
        # only its own GCS (MAV_GCS_SYSID, 0 = any) feeds the failsafe
        mygcs = int(self.params.get(self.gcs_sysid_param, 255))
        return mygcs == 0 or msg.get_srcSystem() == mygcs

    def datalink_timeout_s(self) -> float:
        return self.params["FS_GCS_TIMEOUT"]

    def datalink_lost(self, prefix: str) -> None:
        act = int(self.params["FS_GCS_ENABLE"])
        if act in FS_GCS_RTL:
            self._rtl(prefix)
        elif act in FS_GCS_LAND:
            self._land(prefix)

    def landed_disarm_delay_s(self) -> float:
        return LANDED_DISARM_DELAY_S

    def on_target(self) -> None:
        if self.armed and self.on_ground and self.taken_off:
            # observed on ArduCopter: a position target while still landed replaces the take-off
            self.taken_off = False
            self._text(_m.MAV_SEVERITY_WARNING, "Takeoff cancelled by position target")

    def announcements(self, now: float) -> list[MessageSpec]:
        if not self.estimate_ok:
            return []
        self.announcing = False  # once: the EKF's origin
        self._text(_m.MAV_SEVERITY_INFO, "EKF3 IMU0 is using GPS")
        return [self._gps_origin(now)]


_RENAMED_IN_4_7 = {"MAV_SYSID": "SYSID_THISMAV", "MAV_GCS_SYSID": "SYSID_MYGCS",
                   "WP_SPD": "WPNAV_SPEED", "WP_SPD_UP": "WPNAV_SPEED_UP", "WP_SPD_DN": "WPNAV_SPEED_DN"}
"""ArduPilot 4.7's parameter names -> the names of 4.6 and older."""
_CM_BEFORE_4_7 = ("WP_SPD", "WP_SPD_UP", "WP_SPD_DN")
"""Parameters in m/s in 4.7 and in cm/s under their older names."""


@register("ardupilot-4.6")
class ArduPilot46(ArduPilot):
    """An ArduCopter 4.6 (or older): the same rules under the parameter names before 4.7."""

    default_params = {_RENAMED_IN_4_7.get(k, k): v * (100.0 if k in _CM_BEFORE_4_7 else 1.0) for k, v in PARAMS.items()}
    speed_params = (("WPNAV_SPEED", 0.01), ("WPNAV_SPEED_UP", 0.01), ("WPNAV_SPEED_DN", 0.01))
    sysid_param = "SYSID_THISMAV"
    gcs_sysid_param = "SYSID_MYGCS"
    flight_sw_version = (4 << 24) | (6 << 16) | 0
