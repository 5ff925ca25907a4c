"""MAVLink names for the ground station, all from pymavlink (no hand-kept copy of the protocol).

``mavlink`` is pymavlink's generated common.xml module: every message id, command, result, frame,
type-mask bit and state is ``mavlink.<NAME>`` there. What common.xml does not define comes from
pymavlink too: PX4's custom main/sub modes (``pymavlink.mavutil.PX4_CUSTOM_*``) and ArduCopter's
mode numbers (the ardupilotmega dialect's ``COPTER_MODE``). This module adds only the readable
tables the ground station needs on top (mode names both ways, result names) and the GCS
heartbeat it sends.
"""

from __future__ import annotations

from typing import Any

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as apm
from pymavlink.dialects.v20 import common as mavlink

__all__ = (
    "COPTER_MODES", "COPTER_MODE_NAMES", "FORCE_MAGIC", "GCS_HEARTBEAT", "MessageSpec", "PX4_AUTO_NAMES", "PX4_MAIN_AUTO",
    "PX4_MAIN_NAMES", "PX4_MODES", "RESULT_NAMES", "mavlink",
)

MessageSpec = tuple[str, dict[str, Any]]
"""A message as data: the lower-case pymavlink message name and its fields."""

FORCE_MAGIC = 21196
"""MAV_CMD_COMPONENT_ARM_DISARM param2 that forces (dis)arming: common.xml names it only in the
command's description, so pymavlink has no constant for it."""

_AUTO = mavutil.PX4_CUSTOM_MAIN_MODE_AUTO
PX4_MODES: dict[str, tuple[int, int]] = {
    "OFFBOARD": (mavutil.PX4_CUSTOM_MAIN_MODE_OFFBOARD, 0),
    "HOLD": (_AUTO, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_LOITER),
    "LAND": (_AUTO, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_LAND),
    "RTL": (_AUTO, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_RTL),
    "TAKEOFF": (_AUTO, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_TAKEOFF),
}
"""The PX4 modes the ground station selects: name -> (main, sub)."""

PX4_MAIN_NAMES: dict[int, str] = {
    mavutil.PX4_CUSTOM_MAIN_MODE_MANUAL: "MANUAL", mavutil.PX4_CUSTOM_MAIN_MODE_ALTCTL: "ALTCTL",
    mavutil.PX4_CUSTOM_MAIN_MODE_POSCTL: "POSCTL", mavutil.PX4_CUSTOM_MAIN_MODE_ACRO: "ACRO",
    mavutil.PX4_CUSTOM_MAIN_MODE_OFFBOARD: "OFFBOARD", mavutil.PX4_CUSTOM_MAIN_MODE_STABILIZED: "STABILIZED",
}
PX4_AUTO_NAMES: dict[int, str] = {
    mavutil.PX4_CUSTOM_SUB_MODE_AUTO_READY: "READY", mavutil.PX4_CUSTOM_SUB_MODE_AUTO_TAKEOFF: "TAKEOFF",
    mavutil.PX4_CUSTOM_SUB_MODE_AUTO_LOITER: "HOLD", mavutil.PX4_CUSTOM_SUB_MODE_AUTO_MISSION: "MISSION",
    mavutil.PX4_CUSTOM_SUB_MODE_AUTO_RTL: "RTL", mavutil.PX4_CUSTOM_SUB_MODE_AUTO_LAND: "LAND",
}
PX4_MAIN_AUTO: int = _AUTO
"""PX4's AUTO main mode, whose sub modes :data:`PX4_AUTO_NAMES` names."""

COPTER_MODES: dict[str, int] = {
    "GUIDED": apm.COPTER_MODE_GUIDED, "OFFBOARD": apm.COPTER_MODE_GUIDED, "HOLD": apm.COPTER_MODE_BRAKE,
    "BRAKE": apm.COPTER_MODE_BRAKE, "LAND": apm.COPTER_MODE_LAND, "RTL": apm.COPTER_MODE_RTL,
    "LOITER": apm.COPTER_MODE_LOITER,
}
"""The ArduCopter modes the ground station selects (OFFBOARD means GUIDED, HOLD means BRAKE)."""

COPTER_MODE_NAMES: dict[int, str] = {
    value: entry.name.removeprefix("COPTER_MODE_")
    for value, entry in apm.enums["COPTER_MODE"].items() if not entry.name.endswith("_ENUM_END")
}
"""ArduCopter mode number -> name, as the ardupilotmega dialect spells it."""

RESULT_NAMES: dict[int, str] = {
    value: entry.name.removeprefix("MAV_RESULT_")
    for value, entry in mavlink.enums["MAV_RESULT"].items() if not entry.name.endswith("_ENUM_END")
}
"""MAV_RESULT value -> name (ACCEPTED, TEMPORARILY_REJECTED, DENIED, ...)."""

GCS_HEARTBEAT: MessageSpec = ("heartbeat", {
    "type": mavlink.MAV_TYPE_GCS, "autopilot": mavlink.MAV_AUTOPILOT_INVALID, "base_mode": 0, "custom_mode": 0,
    "system_status": mavlink.MAV_STATE_ACTIVE,
})
"""The heartbeat a ground station sends (type GCS, no autopilot)."""
