"""The MAVLink names both sides take from pymavlink agree with each other and with the numbers the
autopilots document (PX4's custom modes, ArduCopter's mode numbers), so the two sides of the link
cannot drift apart."""

from __future__ import annotations

import pytest

from mbc_gcs.protocol import COPTER_MODE_NAMES, COPTER_MODES, GCS_HEARTBEAT, PX4_MODES, RESULT_NAMES, mavlink
from mbc_gcs.setpoints import POSITION_ONLY, POSITION_YAW
from mbc_gcs.telemetry import mode_name
from sim.autopilots import PERSONALITIES, VehicleConfig, create


def test_the_mode_numbers_are_the_documented_ones() -> None:
    # PX4: main mode << 16 | sub mode << 24 (px4_custom_mode.h); ArduCopter: the mode number (mode.h)
    assert PX4_MODES == {"OFFBOARD": (6, 0), "HOLD": (4, 3), "LAND": (4, 6), "RTL": (4, 5), "TAKEOFF": (4, 2)}
    assert {k: COPTER_MODES[k] for k in ("GUIDED", "BRAKE", "LAND", "RTL", "LOITER")} == {
        "GUIDED": 4, "BRAKE": 17, "LAND": 9, "RTL": 6, "LOITER": 5}
    assert COPTER_MODE_NAMES[0] == "STABILIZE" and COPTER_MODE_NAMES[21] == "SMART_RTL"
    assert RESULT_NAMES[0] == "ACCEPTED" and RESULT_NAMES[5] == "IN_PROGRESS" and RESULT_NAMES[1] == "TEMPORARILY_REJECTED"
    assert int(POSITION_ONLY) == 0x0DF8 and int(POSITION_YAW) == 0x09F8
    assert GCS_HEARTBEAT[1]["type"] == 6 and GCS_HEARTBEAT[1]["autopilot"] == 8


@pytest.mark.parametrize("name", sorted(PERSONALITIES))
def test_every_simulated_mode_reads_back_by_name_on_the_ground(name: str) -> None:
    """What the simulator sends in HEARTBEAT.custom_mode, the ground station names as the simulator does."""
    ap = create(VehicleConfig(autopilot=name))
    assert ap.mode_names, name
    for (main, sub), label in ap.mode_names.items():
        ap._enter_mode(main, sub)
        hb = ap._heartbeat()[1]
        assert hb["autopilot"] == ap.mav_autopilot
        assert mode_name(hb["autopilot"], hb["base_mode"], hb["custom_mode"]) == label


def test_the_ground_station_selects_modes_the_simulator_knows() -> None:
    px4, copter = create(VehicleConfig(autopilot="px4")), create(VehicleConfig(autopilot="ardupilot"))
    for label, mode in PX4_MODES.items():
        assert px4.mode_names[mode] == label
    for label, number in COPTER_MODES.items():
        assert copter.mode_names[(number, 0)] == {"OFFBOARD": "GUIDED", "HOLD": "BRAKE"}.get(label, label)
    assert mavlink.MAV_AUTOPILOT_PX4 == px4.mav_autopilot and mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA == copter.mav_autopilot
