"""The simulator's codec: the fast packer gives pymavlink's bytes; sequence numbers advance."""

from __future__ import annotations

from typing import Any

import pytest

from sim.codec import Codec

SPECS: list[tuple[str, dict[str, Any]]] = [
    ("heartbeat", dict(type=2, autopilot=12, base_mode=129, custom_mode=50593792, system_status=4, mavlink_version=3)),
    ("local_position_ned", dict(time_boot_ms=123, x=1.5, y=-2.0, z=0.0, vx=0.0, vy=0.0, vz=0.0)),
    ("battery_status", dict(id=0, battery_function=1, type=1, temperature=2500, voltages=[4000] * 4 + [65535] * 6,
                            current_battery=1500, current_consumed=10, energy_consumed=5, battery_remaining=90)),
    ("statustext", dict(severity=6, text=b"Armed by external command")),
    ("command_ack", dict(command=400, result=0, progress=0, target_system=255, target_component=190)),
    ("home_position", dict(latitude=473977420, longitude=85455940, altitude=488000, x=0.0, y=0.0, z=0.0, q=[1.0, 0.0, 0.0, 0.0],
                           approach_x=0.0, approach_y=0.0, approach_z=0.0, time_usec=5)),
    ("autopilot_version", dict(capabilities=41356, flight_sw_version=1, middleware_sw_version=0, os_sw_version=0, board_version=0,
                               flight_custom_version=[0] * 8, middleware_custom_version=[0] * 8, os_custom_version=[0] * 8,
                               vendor_id=0, product_id=0, uid=1001)),
    ("param_value", dict(param_id=b"MIS_TAKEOFF_ALT", param_value=2.5, param_type=9, param_count=18, param_index=0)),
    ("gps_raw_int", dict(time_usec=1, fix_type=3, lat=1, lon=2, alt=3, eph=80, epv=120, vel=0, cog=65535, satellites_visible=12)),
]


@pytest.mark.parametrize("spec", SPECS, ids=[s[0] for s in SPECS])
def test_fast_packer_matches_pymavlink(spec: tuple[str, dict[str, Any]]) -> None:
    fast = Codec(3, 1)
    ref = Codec(3, 1)
    for k in range(3):
        a = fast.encode(spec)
        b = ref._encode_pymavlink(*spec)
        assert a == b
        assert a[4] == k  # the sequence number advances
    decoded = Codec(9, 9).decode(a)
    assert decoded and decoded[0].get_type() == spec[0].upper()


def test_sequence_wraps_and_signed_frames_decode() -> None:
    key = bytes(range(32))
    c = Codec(1, 1, key)
    rx = Codec(2, 1, key)
    frames = [c.encode(SPECS[0]) for _ in range(300)]
    assert frames[255][4] == 255 and frames[256][4] == 0
    got = [m for f in frames for m in rx.decode(f, datagram=True)]
    assert len(got) == 300 and all(m.get_signed() for m in got)


@pytest.mark.parametrize("key", [None, bytes(range(32))])
def test_a_vehicle_decodes_datagrams_of_whole_frames_as_the_byte_by_byte_parser_does(key: bytes | None,
                                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """The simulated vehicle's codec takes a datagram of whole MAVLink 2 frames frame by frame
    (pymavlink's decode, its checks) and anything else through pymavlink's framing: the same
    messages and the same refusals either way, signed or not."""
    from simhelpers import framing_cases

    import sim.codec as codec_module

    cases = framing_cases(key)

    def run() -> list[Any]:
        vehicle = Codec(9, 1, key)
        out = []
        for data in cases:
            got = vehicle.decode(data, datagram=True)
            out.append(([(m.to_dict(), m.get_srcSystem(), m.get_seq()) for m in got], vehicle.rejected))
        return out

    fast = run()
    monkeypatch.setattr(codec_module, "whole_v2_frames", lambda data: None)  # never whole frames: always the framing
    assert run() == fast
    assert sum(bool(msgs) for msgs, _ in fast) >= 3
    assert fast[-1][1] > 100
