"""What may come in: sticky routing, field checks, the position gate, origins from HOME_POSITION."""

from __future__ import annotations

import math
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from mbc_gcs.frames import Geodetic, geodetic_to_enu, origin_from_home
from mbc_gcs.ingest import Bindings, PositionGate, check_message
from mbc_gcs.telemetry import TelemetryCache


def msg(sysid: int, name: str, compid: int = 1, **fields: Any) -> Any:
    """A message as it comes off the wire (encoded, then decoded)."""
    enc = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    data = getattr(enc, f"{name}_encode")(**fields).pack(enc)
    dec = mavlink.MAVLink(None)
    (m,) = dec.parse_buffer(bytes(data))
    return m


def hb(sysid: int, compid: int = 1, type_: int = 2, autopilot: int = 12) -> Any:
    return msg(sysid, "heartbeat", compid, type=type_, autopilot=autopilot, base_mode=1, custom_mode=0, system_status=3)


def lpn(sysid: int, x: float, y: float = 0.0, z: float = 0.0) -> Any:
    return msg(sysid, "local_position_ned", time_boot_ms=0, x=x, y=y, z=z, vx=0.0, vy=0.0, vz=0.0)


A, B = ("u", ("127.0.0.1", 1000)), ("u", ("127.0.0.1", 2000))


def test_a_system_id_binds_to_where_its_autopilot_heartbeat_came_from() -> None:
    events: list[tuple[str, dict[str, Any]]] = []
    b = Bindings(accept=frozenset({1, 2}), rebind_after_s=3.0, on_event=lambda k, i: events.append((k, i)))
    assert b.admit(lpn(1, 0.0), A, 0.0) == "before_heartbeat"
    assert b.admit(hb(1, compid=154), A, 0.0) == "before_heartbeat"  # a camera's heartbeat proves nothing
    assert b.admit(hb(1, type_=6, autopilot=8), A, 0.0) == "before_heartbeat"  # nor a ground station's
    assert b.admit(hb(1), A, 0.1) is None and events[0][0] == "bound"
    assert b.admit(lpn(1, 0.0), A, 0.2) is None
    # the same id from elsewhere: telemetry and heartbeats are dropped while the vehicle speaks at A
    assert b.admit(lpn(1, 5.0), B, 0.3) == "wrong_address"
    assert b.admit(hb(1), B, 2.0) == "wrong_address"
    assert b.admit(hb(1), A, 2.5) is None
    assert b.admit(hb(1), B, 5.0) == "wrong_address"  # 2.5 s of silence at A: not yet
    assert b.admit(hb(1), B, 5.6) is None and events[-1][0] == "rebound"  # silent 3.1 s: moved (a router restart)
    assert b.admit(lpn(1, 0.0), A, 5.7) == "wrong_address"
    assert b.admit(hb(9), A, 6.0) == "unknown_sysid"
    assert b.admit(hb(255), A, 6.0) == "own_sysid"
    assert b.where(1) == B and b.where(2) is None


def test_field_checks_reject_non_finite_out_of_range_and_undefined_values() -> None:
    assert check_message(lpn(1, 1.0, 2.0, -3.0)) is None
    assert check_message(lpn(1, math.nan)) == "non_finite"
    assert check_message(lpn(1, 1.0, math.inf)) == "non_finite"
    good = dict(time_boot_ms=0, lat=473977420, lon=85455940, alt=488000, relative_alt=0, vx=0, vy=0, vz=0, hdg=0)
    assert check_message(msg(1, "global_position_int", **good)) is None
    assert check_message(msg(1, "global_position_int", **{**good, "lat": 950000000})) == "out_of_range"
    assert check_message(msg(1, "attitude", time_boot_ms=0, roll=math.nan, pitch=0.0, yaw=0.0, rollspeed=0.0,
                             pitchspeed=0.0, yawspeed=0.0)) == "non_finite"
    assert check_message(msg(1, "heartbeat", type=2, autopilot=12, base_mode=1, custom_mode=0, system_status=77)) == "undefined_enum"
    assert check_message(msg(1, "extended_sys_state", vtol_state=0, landed_state=9)) == "undefined_enum"
    assert check_message(msg(1, "extended_sys_state", vtol_state=0, landed_state=2)) is None
    sys = dict(onboard_control_sensors_present=0, onboard_control_sensors_enabled=0, onboard_control_sensors_health=0,
               load=0, voltage_battery=16000, current_battery=0, drop_rate_comm=0, errors_comm=0, errors_count1=0,
               errors_count2=0, errors_count3=0, errors_count4=0)
    assert check_message(msg(1, "sys_status", battery_remaining=80, **sys)) is None
    assert check_message(msg(1, "sys_status", battery_remaining=120, **sys)) == "out_of_range"
    home = dict(latitude=473977420, longitude=85455940, altitude=488000, x=0.0, y=0.0, z=0.0, q=[1, 0, 0, 0],
                approach_x=0.0, approach_y=0.0, approach_z=0.0)
    assert check_message(msg(1, "home_position", **{**home, "z": math.nan})) == "non_finite"
    assert check_message(msg(1, "command_ack", command=400, result=42)) == "undefined_enum"


def test_the_position_gate_drops_impossible_jumps_and_re_anchors_on_a_real_reset() -> None:
    g = PositionGate(envelope_m=1000.0, max_speed_m_s=40.0, slack_m=5.0, reanchor_s=2.0)
    assert g.check(1, (0.0, 0.0, 0.0), 0.0) is None
    assert g.check(1, (3.0, 0.0, 0.0), 0.1) is None  # 30 m/s: a fast quadrotor
    assert g.check(1, (500.0, 0.0, 0.0), 0.2) == "implausible_jump"
    assert g.check(1, (3.5, 0.0, 0.0), 0.25) is None  # the spike was alone
    assert g.check(1, (2000.0, 0.0, 0.0), 0.3) == "out_of_range"
    # an estimator reset: the new place is reported consistently for longer than reanchor_s
    for k in range(20):
        r = g.check(1, (300.0, 0.0, 0.0), 1.0 + 0.1 * k)
        assert r == ("implausible_jump" if k < 20 and 0.1 * k < 2.0 else None)
    assert g.check(1, (300.0, 0.0, 0.0), 3.1) is None
    assert g.check(1, (300.5, 0.0, 0.0), 3.2) is None


def _home(lat: float, lon: float, alt: float, x: float, y: float, z: float) -> Any:
    return msg(1, "home_position", latitude=int(round(lat * 1e7)), longitude=int(round(lon * 1e7)), altitude=int(round(alt * 1000)),
               x=x, y=y, z=z, q=[1, 0, 0, 0], approach_x=0.0, approach_y=0.0, approach_z=0.0)


def test_the_origin_comes_from_home_and_its_local_position_together_and_survives_a_moved_home() -> None:
    origin = Geodetic(47.397742, 8.545594, 488.0)
    from mbc_gcs.frames import enu_to_geodetic

    cache = TelemetryCache()
    cache.feed(hb(1), 0.0)
    # home where the vehicle booted, then where it landed after a flight (PX4 moves it): 28.5 m N, 6.7 m E
    for t, ned in ((1.0, (0.0, 0.0, 0.0)), (100.0, (28.5, 6.7, 0.4))):
        lat, lon, alt = enu_to_geodetic(origin, [ned[1], ned[0], -ned[2]])
        v = cache.feed(_home(float(lat), float(lon), float(alt), *ned), t)
        assert v is not None and v.origin_source == "home_position"
        moved = float(math.hypot(*geodetic_to_enu(origin, v.origin.lat_deg, v.origin.lon_deg, v.origin.alt_m)))
        assert moved < 0.05  # the same origin both times (home alone would have moved it 29 m)
    assert v.origin_changes == []
    # the estimator's own origin arrives, 0.3 m off the derived one (rounding): no change
    near = enu_to_geodetic(origin, [0.3, 0.0, 0.0])
    cache.feed(lpn(1, 28.5, 6.7, 0.0), 101.0)
    cache.feed(msg(1, "gps_global_origin", latitude=int(round(float(near[0]) * 1e7)), longitude=int(round(float(near[1]) * 1e7)),
                   altitude=488000), 101.5)
    assert v.origin_source == "gps_global_origin" and v.origin_changes == [] and v.pos_ned is not None
    # a real origin change (an estimator reset 50 m away): recorded, the old-frame position dropped
    far = enu_to_geodetic(origin, [50.0, 0.0, 0.0])
    cache.feed(msg(1, "gps_global_origin", latitude=int(round(float(far[0]) * 1e7)), longitude=int(round(float(far[1]) * 1e7)),
                   altitude=488000), 102.0)
    assert len(v.origin_changes) == 1 and abs(v.origin_changes[0][3] - 50.0) < 0.2  # from the first origin, kept
    assert v.pos_ned is None and v.pos_t == 101.0


def test_origin_from_home_inverts_the_local_offset_far_from_the_origin() -> None:
    origin = Geodetic(-33.9, 151.2, 20.0)
    from mbc_gcs.frames import enu_to_geodetic

    ned = (1500.0, -2200.0, -35.0)
    lat, lon, alt = enu_to_geodetic(origin, [ned[1], ned[0], -ned[2]])
    got = origin_from_home(Geodetic(float(lat), float(lon), float(alt)), ned)
    assert float(math.dist(geodetic_to_enu(origin, got.lat_deg, got.lon_deg, got.alt_m), (0, 0, 0))) < 1e-3
