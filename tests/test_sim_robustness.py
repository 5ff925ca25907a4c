"""Bad input never crashes a vehicle or moves it out of its geofence; signing is enforced."""

from __future__ import annotations

import math
import time

import numpy as np
from pymavlink import mavutil
from simhelpers import sim_in_thread
from test_sim_autopilot import Harness

from sim.autopilots import VehicleConfig
from sim.codec import Codec

FENCE_R, FENCE_ALT = 100.0, 50.0


def hostile_value(rng: np.random.Generator) -> float:
    choice = rng.integers(0, 6)
    if choice == 0:
        return float("nan")
    if choice == 1:
        return float(rng.choice([math.inf, -math.inf]))
    if choice == 2:
        return float(rng.choice([1e9, -1e9, 3.4e38]))
    if choice == 3:
        return float(rng.integers(-5, 600))
    return float(rng.normal(0, 50))


def valid_hostile_frame(rng: np.random.Generator, gcs: Codec) -> tuple[bytes, bool]:
    """A well-formed frame with hostile contents; returns (bytes, is_a_command_for_sysid_1)."""
    kind = rng.integers(0, 6)
    v = [hostile_value(rng) for _ in range(12)]
    target = int(rng.choice([0, 1, 1, 1, 2]))
    if kind in (0, 1):
        cmd = int(rng.choice([400, 22, 21, 20, 176, 185, 511, 512, 520, 410, 192, 31337, 0, 65535]))
        data = gcs.encode(("command_long", dict(target_system=target, target_component=1, command=cmd, confirmation=0,
                                                param1=v[0], param2=v[1], param3=v[2], param4=v[3], param5=v[4], param6=v[5], param7=v[6])))
        return data, target == 1
    if kind == 2:
        return gcs.encode(("set_position_target_local_ned", dict(time_boot_ms=0, target_system=1, target_component=1,
                                                                  coordinate_frame=int(rng.integers(0, 22)), type_mask=int(rng.integers(0, 4096)),
                                                                  x=v[0], y=v[1], z=v[2], vx=v[3], vy=v[4], vz=v[5], afx=v[6], afy=v[7], afz=v[8], yaw=v[9], yaw_rate=v[10]))), False
    if kind == 3:
        return gcs.encode(("set_position_target_global_int", dict(time_boot_ms=0, target_system=1, target_component=1,
                                                                   coordinate_frame=int(rng.integers(0, 12)), type_mask=int(rng.integers(0, 4096)),
                                                                   lat_int=int(rng.integers(-2**31, 2**31 - 1)), lon_int=int(rng.integers(-2**31, 2**31 - 1)),
                                                                   alt=v[2], vx=v[3], vy=v[4], vz=v[5], afx=v[6], afy=v[7], afz=v[8], yaw=v[9], yaw_rate=v[10]))), False
    if kind == 4:
        return gcs.encode(("param_set", dict(target_system=1, target_component=1, param_id=b"GF_MAX_HOR_DIST" if rng.random() < 0.1 else b"MIS_TAKEOFF_ALT",
                                             param_value=v[0], param_type=9))), False
    return gcs.encode(("set_mode", dict(target_system=1, base_mode=int(rng.integers(0, 256)), custom_mode=int(rng.integers(0, 2**32 - 1))))), False


def test_fuzz_100k_mutated_frames() -> None:
    rng = np.random.default_rng(12345)
    h = Harness("px4", params={"GF_MAX_HOR_DIST": FENCE_R, "GF_MAX_VER_DIST": FENCE_ALT})
    # the geofence itself must not be changed by the fuzz: a real GCS could, so pin it
    h.run(1.5)
    h.command(400, 1)
    h.run(1.5, setpoint=(0, 0, -10))
    h.command(176, 1, 6, 0)
    h.run(1.0, setpoint=(0, 0, -10))
    gcs = Codec(255, 190)
    n_frames = 0
    commands = acks = 0
    valid_frames = [gcs.encode(("heartbeat", dict(type=6, autopilot=8, base_mode=0, custom_mode=0, system_status=4)))]
    while n_frames < 100_000:
        r = rng.random()
        if r < 0.25:
            data = rng.bytes(int(rng.integers(1, 300)))  # garbage
            is_cmd = False
        elif r < 0.45:
            data = valid_frames[int(rng.integers(0, len(valid_frames)))]
            data = data[: int(rng.integers(1, len(data)))]  # truncated
            is_cmd = False
        elif r < 0.6:
            data, _ = valid_hostile_frame(rng, gcs)
            b = bytearray(data)
            b[int(rng.integers(0, len(b)))] ^= 1 << int(rng.integers(0, 8))  # bad CRC (or bad header)
            data = bytes(b)
            is_cmd = False
        elif r < 0.65:
            # an unknown message id with a plausible header
            data = bytes([0xFD, 4, 0, 0, 0, 255, 190, 0xEE, 0xEE, 0x00]) + rng.bytes(6)
            is_cmd = False
        else:
            data, is_cmd = valid_hostile_frame(rng, gcs)
            valid_frames.append(data)
            if len(valid_frames) > 50:
                valid_frames.pop(1)
        # the geofence parameters stay pinned (the fuzz attacks the vehicle, not its configuration)
        before = len(h.inbox)
        for msg in h.vehicle_codec.decode(data, datagram=True):  # one UDP datagram each
            h._deliver(h.fleet.handle(0, msg, h.now))
        new = h.inbox[before:]
        if is_cmd:
            commands += 1
            acks += sum(1 for m in new if m.get_type() == "COMMAND_ACK")
        h.ap.params["GF_MAX_HOR_DIST"] = FENCE_R
        h.ap.params["GF_MAX_VER_DIST"] = FENCE_ALT
        n_frames += 1
        if n_frames % 500 == 0:
            h.run(0.1, heartbeat=True, rate_hz=50)
            p = h.fleet.state.pos_ned[0]
            assert np.all(np.isfinite(p)) and np.all(np.isfinite(h.fleet.state.vel_ned[0]))
            assert math.hypot(p[0], p[1]) <= FENCE_R + 1.0
            assert -p[2] <= FENCE_ALT + 1.0
    # every command addressed to the vehicle got exactly one acknowledgement
    assert commands > 5_000
    assert acks == commands
    assert h.vehicle_codec.rejected > 20_000
    # still alive and answering
    assert h.command(512, 148) == 0


def test_signing_ignores_unsigned_wrong_key_and_replay() -> None:
    key = bytes(range(1, 33))
    with sim_in_thread([VehicleConfig(sysid=1, autopilot="px4", ekf_delay_s=0.5)], speedup=2.0, signing_key=key) as srv:
        port = srv.ports[0]
        good = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=250, source_component=190)
        bad = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=251, source_component=190)
        wrong = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=252, source_component=190)
        try:
            for conn in (good, bad, wrong):
                conn.mav.heartbeat_send(6, 8, 0, 0, 0)  # unsigned: ignored, but the vehicle learns the address
                assert conn.wait_heartbeat(timeout=5) is not None  # mavutil switches to MAVLink 2 here
            good.setup_signing(key, sign_outgoing=True)  # (after the switch, which resets signing)
            wrong.setup_signing(bytes(32), sign_outgoing=True)
            hb = good.recv_match(type="HEARTBEAT", blocking=True, timeout=5)
            assert hb is not None and hb.get_signed()  # the vehicle signs what it sends
            time.sleep(0.6)
            ap = srv.fleet.autopilots[0]
            for conn in (bad, wrong):
                conn.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
                assert conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.0) is None
            assert not ap.armed
            # a signed arm works; replaying its exact bytes later does not
            sent: list[bytes] = []
            orig = good.write

            def capture(buf: bytes) -> None:
                sent.append(bytes(buf))
                orig(buf)

            good.write = capture  # type: ignore[method-assign]
            good.mav.file = good  # pymavlink writes through the connection object
            def command(arm: int) -> int | None:
                for attempt in range(5):  # resend until acknowledged, like a ground station
                    good.mav.command_long_send(1, 1, 400, attempt, arm, 0, 0, 0, 0, 0, 0)
                    ack = good.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.0)
                    if ack is not None:
                        return int(ack.result)
                return None

            assert command(1) == 0 and ap.armed
            arm_bytes = sent[-1]
            assert command(0) == 0 and not ap.armed
            bad.write(arm_bytes)  # a third party replays the captured signed arm
            time.sleep(0.5)
            assert not ap.armed
            assert srv.codecs[0].rejected >= 3
        finally:
            for c in (good, bad, wrong):
                c.close()


def test_setup_signing_provisions_and_only_a_signed_zero_key_turns_it_off() -> None:
    """PX4's SETUP_SIGNING rules: an unsigned key provisions a vehicle that has none; then an
    unsigned all-zero key is ignored, and a signed one (zero timestamp) turns signing off."""
    key = bytes(range(7, 39))

    def wait_for(cond, timeout: float = 3.0) -> bool:  # type: ignore[no-untyped-def]
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if cond():
                return True
            time.sleep(0.02)
        return cond()

    with sim_in_thread([VehicleConfig(sysid=1, autopilot="px4", ekf_delay_s=0.5)], speedup=2.0) as srv:
        gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{srv.ports[0]}", source_system=250, source_component=190)
        try:
            gcs.mav.heartbeat_send(6, 8, 0, 0, 0)
            assert gcs.wait_heartbeat(timeout=5) is not None
            codec = srv.codecs[0]
            assert not codec.signing
            stamp = int((time.time() - 1420070400) * 1e5)
            gcs.mav.setup_signing_send(1, 1, list(key), stamp)  # unsigned, over a trusted link
            assert wait_for(lambda: codec.signing)
            gcs.mav.setup_signing_send(1, 1, [0] * 32, 0)  # unsigned: a third party cannot turn it off
            time.sleep(0.5)
            assert codec.signing
            gcs.setup_signing(key, sign_outgoing=True)
            gcs.mav.setup_signing_send(1, 1, [0] * 32, 0)  # signed with the key: off
            assert wait_for(lambda: not codec.signing)
            gcs.disable_signing()

            def unsigned_heartbeat() -> bool:
                hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
                return hb is not None and not hb.get_signed()

            assert wait_for(unsigned_heartbeat, timeout=5.0)  # the vehicle no longer signs
        finally:
            gcs.close()
