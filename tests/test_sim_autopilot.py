"""Autopilot emulation, sans-IO: messages in, messages and state out, simulated time."""

from __future__ import annotations

import math
from typing import Any

import pytest

from sim.autopilots import VehicleConfig
from sim.codec import Codec
from sim.fleet import Fleet, FleetConfig


class Harness:
    """A GCS codec talking to one vehicle of a Fleet, with simulated time."""

    def __init__(self, autopilot: str = "px4", **cfg: Any) -> None:
        cfg.setdefault("ekf_delay_s", 1.0)
        self.fleet = Fleet(FleetConfig([VehicleConfig(sysid=1, autopilot=autopilot, **cfg)]))
        self.ap = self.fleet.autopilots[0]
        self.gcs = Codec(255, 190)
        self.vehicle_codec = Codec(1, 1)
        self.now = 0.0
        self.inbox: list[Any] = []

    def _deliver(self, specs: list[tuple[str, dict[str, Any]]]) -> None:
        for spec in specs:
            self.inbox.extend(self.gcs.decode(self.vehicle_codec.encode(spec)))

    def send(self, name: str, **fields: Any) -> list[Any]:
        data = self.gcs.encode((name, fields))
        before = len(self.inbox)
        for msg in self.vehicle_codec.decode(data):
            self._deliver(self.fleet.handle(0, msg, self.now))
        return self.inbox[before:]

    def command(self, cmd: int, *p: float) -> int | None:
        params = list(p) + [0.0] * (7 - len(p))
        replies = self.send("command_long", target_system=1, target_component=1, command=cmd, confirmation=0,
                            param1=params[0], param2=params[1], param3=params[2], param4=params[3],
                            param5=params[4], param6=params[5], param7=params[6])
        acks = [m for m in replies if m.get_type() == "COMMAND_ACK" and m.command == cmd]
        return acks[-1].result if acks else None

    def run(self, seconds: float, setpoint: tuple[float, float, float] | None = None, heartbeat: bool = True, rate_hz: float = 10.0) -> None:
        end = self.now + seconds
        while self.now < end - 1e-9:
            self.now = min(end, self.now + 1.0 / rate_hz)
            if heartbeat:
                self.send("heartbeat", type=6, autopilot=8, base_mode=0, custom_mode=0, system_status=4)
            if setpoint is not None:
                self.setpoint(*setpoint)
            self._deliver([spec for _, spec in self.fleet.advance(self.now)])

    def guided_takeoff(self, alt_m: float) -> tuple[int | None, int | None, int | None]:
        """ArduPilot: GUIDED, arm, take-off to ``alt_m``; the three results."""
        return self.command(176, 1, 4), self.command(400, 1), self.command(22, 0, 0, 0, 0, 0, 0, alt_m)

    def setpoint(self, n: float, e: float, d: float, mask: int = 0x0DF8, frame: int = 1) -> None:
        self.send("set_position_target_local_ned", time_boot_ms=0, target_system=1, target_component=1,
                  coordinate_frame=frame, type_mask=mask, x=n, y=e, z=d, vx=0, vy=0, vz=0, afx=0, afy=0, afz=0, yaw=0, yaw_rate=0)

    def last(self, kind: str) -> Any:
        for m in reversed(self.inbox):
            if m.get_type() == kind:
                return m
        return None

    def texts(self) -> list[str]:
        return [m.text for m in self.inbox if m.get_type() == "STATUSTEXT"]


def test_px4_heartbeat_and_streams() -> None:
    h = Harness("px4")
    h.run(2.0)
    hb = h.last("HEARTBEAT")
    assert hb.autopilot == 12 and hb.type == 2
    assert (hb.custom_mode >> 16) & 0xFF == 4 and (hb.custom_mode >> 24) == 3  # AUTO.LOITER
    kinds = {m.get_type() for m in h.inbox}
    assert {"SYS_STATUS", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "ATTITUDE", "BATTERY_STATUS",
            "HOME_POSITION", "EXTENDED_SYS_STATE", "GPS_RAW_INT"} <= kinds
    n_local = sum(1 for m in h.inbox if m.get_type() == "LOCAL_POSITION_NED")
    assert 45 <= n_local <= 55  # 50 Hz for the second after the estimate is ready at 1 s


def test_ardupilot_streams_only_when_requested() -> None:
    h = Harness("ardupilot", ekf_delay_s=1.0)
    h.run(3.0)
    kinds = {m.get_type() for m in h.inbox}
    assert "HEARTBEAT" in kinds and "LOCAL_POSITION_NED" not in kinds and "SYS_STATUS" not in kinds
    assert "GPS_GLOBAL_ORIGIN" in kinds  # sent once the estimate is ready
    assert h.command(511, 32, 100_000) == 0  # LOCAL_POSITION_NED at 10 Hz
    h.inbox.clear()
    h.run(2.0)
    n = sum(1 for m in h.inbox if m.get_type() == "LOCAL_POSITION_NED")
    assert 18 <= n <= 22
    assert h.last("HEARTBEAT").autopilot == 3


def test_px4_offboard_needs_a_stream_for_about_a_second() -> None:
    h = Harness("px4")
    h.run(1.5)
    assert h.command(176, 1, 6, 0) == 1  # TEMPORARILY_REJECTED: no set-points
    assert h.command(400, 1) == 0
    h.run(0.3, setpoint=(0, 0, -5))
    assert h.command(176, 1, 6, 0) == 5  # IN_PROGRESS: the stream is young
    h.run(1.0, setpoint=(0, 0, -5))
    acks = [m for m in h.inbox if m.get_type() == "COMMAND_ACK" and m.command == 176]
    assert acks[-1].result == 0
    assert h.ap.mode_name() == "OFFBOARD"
    h.run(6.0, setpoint=(3, 4, -5))
    p = h.last("LOCAL_POSITION_NED")
    assert (p.x, p.y, p.z) == pytest.approx((3, 4, -5), abs=0.2)


def test_px4_offboard_loss_failsafe_within_timeout_plus_one_period() -> None:
    h = Harness("px4")
    h.run(1.5)
    h.command(400, 1)
    h.run(1.5, setpoint=(0, 0, -5))
    h.command(176, 1, 6, 0)
    h.run(5.0, setpoint=(0, 0, -5))
    assert h.ap.mode_name() == "OFFBOARD"
    last_sp = h.now
    loss_t = h.ap.params["COM_OF_LOSS_T"]
    # no more set-points: step finely and find when the mode changes
    while h.ap.mode_name() == "OFFBOARD" and h.now < last_sp + 5:
        h.run(0.005, rate_hz=200)
    assert h.ap.mode_name() == "HOLD"
    assert h.now - last_sp <= loss_t + 1 / 50 + 1e-6
    assert h.now - last_sp > loss_t
    assert any("offboard control lost" in t for t in h.texts())


def test_arming_rules_and_force_disarm_falls() -> None:
    h = Harness("px4", ekf_delay_s=2.0)
    h.run(0.5)
    assert h.command(400, 1) == 2  # DENIED: no position estimate yet
    h.run(2.0)
    assert h.command(400, 1) == 0
    assert h.command(22) == 0  # take-off to MIS_TAKEOFF_ALT
    h.run(6.0)
    assert h.ap.mode_name() == "HOLD"
    assert h.last("LOCAL_POSITION_NED").z == pytest.approx(-2.5, abs=0.2)
    assert h.command(400, 0) == 2  # no disarm in flight
    assert h.ap.armed
    assert h.command(400, 0, 21196) == 0  # forced: a kill
    h.run(0.4)
    assert h.last("LOCAL_POSITION_NED").vz > 2.0  # falling
    h.run(2.0)
    assert h.ap.on_ground and not h.ap.armed


def test_arming_refused_outside_the_geofence() -> None:
    h = Harness("px4", params={"GF_MAX_HOR_DIST": 10.0})
    h.fleet.state.pos_ned[0] = (50.0, 0.0, 0.0)
    h.run(1.5)
    assert h.command(400, 1) == 2
    assert any("geofence" in t for t in h.texts())


def test_every_command_is_acknowledged() -> None:
    h = Harness("px4")
    h.run(1.5)
    assert h.command(31337) == 3  # UNSUPPORTED
    assert h.command(21) == 2  # land while on the ground: DENIED
    assert h.command(512, 148) == 0
    assert h.last("AUTOPILOT_VERSION").capabilities & (128 | 256 | 8192)
    assert h.command(400, math.nan) == 2
    assert h.command(511, 99999, 1000) == 3


def test_bad_setpoints_are_ignored_or_clamped() -> None:
    h = Harness("px4", params={"GF_MAX_HOR_DIST": 100.0, "GF_MAX_VER_DIST": 50.0})
    h.run(1.5)
    h.command(400, 1)
    h.run(1.5, setpoint=(0, 0, -5))
    h.command(176, 1, 6, 0)
    h.run(4.0, setpoint=(0, 0, -5))
    for bad in ((math.nan, 0, -5), (math.inf, 0, -5), (1e9, 0, -5)):
        h.setpoint(*bad)
    assert h.ap.target["pos"] == (0.0, 0.0, -5.0)
    h.run(40.0, setpoint=(1000.0, 0.0, -200.0))  # outside the fence: clamped to it
    p = h.last("LOCAL_POSITION_NED")
    assert math.hypot(p.x, p.y) <= 100.0 + 0.5 and -p.z <= 50.0 + 0.5
    assert any("Rejected set-point" in t for t in h.texts())


def test_ardupilot_guided_takeoff_and_refusals() -> None:
    h = Harness("ardupilot", ekf_delay_s=3.0)
    h.run(0.5)
    assert h.command(176, 1, 4) == 4  # GUIDED refused: no position estimate (FAILED)
    assert h.command(400, 1) == 4
    assert any("Need Position Estimate" in t for t in h.texts())
    h.run(3.0)
    assert h.command(176, 1, 5) == 0  # LOITER
    assert h.command(400, 1) == 0
    assert h.command(22, 0, 0, 0, 0, 0, 0, 10) == 4  # take-off outside GUIDED: FAILED
    assert h.command(176, 1, 4) == 0
    assert h.command(22, 0, 0, 0, 0, 0, 0, 10) == 0
    h.command(511, 32, 100_000)
    h.run(8.0)
    assert h.last("LOCAL_POSITION_NED").z == pytest.approx(-10, abs=0.3)
    h.run(8.0, setpoint=(15, -5, -12))
    p = h.last("LOCAL_POSITION_NED")
    assert (p.x, p.y, p.z) == pytest.approx((15, -5, -12), abs=0.3)


def test_ardupilot_position_target_while_landed_does_not_take_off() -> None:
    h = Harness("ardupilot", ekf_delay_s=1.0)
    h.run(1.5)
    h.command(176, 1, 4)
    assert h.command(400, 1) == 0
    assert h.command(22, 0, 0, 0, 0, 0, 0, 10) == 0
    h.setpoint(5, 5, -10)  # at once, still on the ground: replaces the take-off
    h.run(3.0, setpoint=(5, 5, -10))
    assert h.ap.on_ground
    h.run(9.0, setpoint=(5, 5, -10))
    assert not h.ap.armed  # DISARM_DELAY 10 s after arming
    assert any("Disarming motors" in t for t in h.texts())


def test_ardupilot_gcs_failsafe_rtl() -> None:
    h = Harness("ardupilot", ekf_delay_s=1.0)
    h.run(1.5)
    assert h.guided_takeoff(10) == (0, 0, 0)
    h.run(6.0)
    t_last = h.now
    h.run(6.0, heartbeat=False)
    assert h.ap.mode_name() == "RTL"
    assert h.now - t_last >= 5.0
    assert any("no GCS" in t for t in h.texts())


def test_params_read_and_set() -> None:
    h = Harness("px4")
    r = h.send("param_request_read", target_system=1, target_component=1, param_id=b"MIS_TAKEOFF_ALT", param_index=-1)
    assert r[0].param_value == pytest.approx(2.5)
    r = h.send("param_set", target_system=1, target_component=1, param_id=b"MIS_TAKEOFF_ALT", param_value=7.0, param_type=9)
    assert r[0].param_value == pytest.approx(7.0)
    r = h.send("param_request_list", target_system=1, target_component=1)
    assert len(r) == r[0].param_count >= 10


def test_timesync_and_ping_replies() -> None:
    h = Harness("px4")
    h.now = 2.0
    r = h.send("timesync", tc1=0, ts1=12345)
    assert r[0].ts1 == 12345 and r[0].tc1 == int(2.0 * 1e9)
    r = h.send("ping", time_usec=99, seq=4, target_system=0, target_component=0)
    assert r[0].seq == 4 and r[0].target_system == 255


def test_personalities_are_chosen_by_name() -> None:
    from sim.autopilots import PERSONALITIES, create

    assert {"px4", "ardupilot", "ardupilot-4.6"} <= set(PERSONALITIES)
    for name, cls in PERSONALITIES.items():
        ap = create(VehicleConfig(autopilot=name))
        assert type(ap) is cls and ap.name == name
    with pytest.raises(ValueError, match="unknown autopilot personality 'inav'.*ardupilot, ardupilot-4.6, px4"):
        create(VehicleConfig(autopilot="inav"))


def test_ardupilot_46_is_arducopter_under_the_old_parameter_names() -> None:
    h = Harness("ardupilot-4.6", ekf_delay_s=1.0)

    def param(name: str) -> float | None:
        r = h.send("param_request_read", target_system=1, target_component=1, param_id=name.encode(), param_index=-1)
        return r[0].param_value if r else None

    assert param("SYSID_THISMAV") == 1 and param("SYSID_MYGCS") == 255
    assert param("MAV_SYSID") is None and param("MAV_GCS_SYSID") is None
    h.run(1.5)
    assert h.guided_takeoff(10) == (0, 0, 0)  # the rules are ArduCopter's
    h.run(6.0)
    # its GCS failsafe counts only the ground station SYSID_MYGCS names: ours (255) no longer
    h.send("param_set", target_system=1, target_component=1, param_id=b"SYSID_MYGCS", param_value=200.0, param_type=9)
    h.run(6.5)
    assert h.ap.mode_name() == "RTL" and any("no GCS" in t for t in h.texts())


def _climb_rate(h: Harness, up_m: float) -> float:
    """Climb from a hover at 10 m towards 10 + up_m; the fastest climb rate seen [m/s]."""
    best = 0.0
    z0 = h.last("LOCAL_POSITION_NED").z
    for _ in range(40):
        h.run(0.25, setpoint=(0.0, 0.0, z0 - up_m))
        best = max(best, -h.last("LOCAL_POSITION_NED").vz)
    return best


@pytest.mark.parametrize(("autopilot", "param", "value", "rate"), [
    ("px4", "MPC_Z_VEL_MAX_UP", 1.2, 1.2),
    ("ardupilot", "WP_SPD_UP", 1.2, 1.2),         # 4.7: m/s
    ("ardupilot-4.6", "WPNAV_SPEED_UP", 120.0, 1.2),  # before 4.7: cm/s
])
def test_a_vehicle_climbs_at_the_rate_its_parameters_say(autopilot: str, param: str, value: float, rate: float) -> None:
    h = Harness(autopilot, ekf_delay_s=1.0)
    h.run(1.5)
    if autopilot == "px4":
        h.command(511, 32, 100_000)
        h.command(400, 1)
        h.command(22, 0, 0, 0, 0, 0, 0, 10)
        h.run(8.0)
        h.run(1.5, setpoint=(0.0, 0.0, -10.0))
        h.command(176, 1, 6)  # OFFBOARD
    else:
        assert h.guided_takeoff(10) == (0, 0, 0)
        h.command(511, 32, 100_000)
        h.run(8.0)
    default = _climb_rate(h, 30.0)
    assert default == pytest.approx(3.0 if autopilot == "px4" else 2.5, abs=0.05)
    r = h.send("param_set", target_system=1, target_component=1, param_id=param.encode(), param_value=value, param_type=9)
    assert r and r[0].param_value == pytest.approx(value)
    assert _climb_rate(h, 30.0) == pytest.approx(rate, abs=0.05)


def test_each_vehicle_lands_by_its_own_parameters() -> None:
    """PX4: MPC_LAND_SPEED below MPC_LAND_ALT2, the descent limit above MPC_LAND_ALT1;
    ArduCopter (4.7 and 4.6 names alike): LAND_SPEED [cm/s] below LAND_ALT_LOW [cm]; a vehicle
    whose parameters say something impossible lands by the airframe's profile; a PARAM_SET is
    taken at the next tick."""
    cfgs = [VehicleConfig(sysid=1, autopilot="px4"), VehicleConfig(sysid=2, autopilot="ardupilot"),
            VehicleConfig(sysid=3, autopilot="ardupilot-4.6", params={"LAND_SPEED": 30.0}),
            VehicleConfig(sysid=4, autopilot="px4", params={"MPC_LAND_ALT2": 20.0})]  # above ALT1: unusable
    fleet = Fleet(FleetConfig(cfgs))
    fleet.advance(0.1)
    assert fleet.land is not None
    assert fleet.land.tolist() == [[0.7, 5.0, 10.0], [0.5, 10.0, 10.0], [0.3, 10.0, 10.0], [0.7, 5.0, 10.0]]
    gcs, veh = Codec(255, 190), Codec(1, 1)
    for msg in veh.decode(gcs.encode(("param_set", {"target_system": 1, "target_component": 1, "param_id": b"MPC_LAND_SPEED",
                                                    "param_value": 0.4, "param_type": 9}))):
        fleet.handle(0, msg, 0.1)
    fleet.advance(0.2)
    assert fleet.land[0].tolist() == pytest.approx([0.4, 5.0, 10.0])  # PARAM_SET carries a float32
