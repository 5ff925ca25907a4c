"""The fleet's shortcuts give what one vehicle at a time gives: the packed streams the same
bytes as each vehicle's own message (and as the field-by-field formulas), the block framer the
same frames as the codec, and quiet vehicles the same flight as vehicles that run their logic
every tick."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from sim.autopilots import VehicleConfig
from sim.autopilots.core import TM_POSITION_ONLY
from sim.codec import Codec, CodecSet, payload_dtype
from sim.fleet import Block, Fleet, FleetConfig

_M = {"local_position_ned": 32, "global_position_int": 33, "attitude": 30, "position_target_local_ned": 85}


def _flying_fleet(n: int, seed: int = 0, **cfg: Any) -> Fleet:
    """A fleet whose state is random (positions, speeds, headings, thrust, set-points) and whose
    homes are spread over both hemispheres."""
    rng = np.random.default_rng(seed)
    vs = [VehicleConfig(sysid=i + 1, ekf_delay_s=0.0, home_lat_deg=float(rng.uniform(-60, 60)),
                        home_lon_deg=float(rng.uniform(-179, 179)), home_alt_m=float(rng.uniform(-10, 3000)), **cfg) for i in range(n)]
    fleet = Fleet(FleetConfig(vs, perfect=True))  # motors off: nothing moves while the test compares
    fleet.step(0.5)
    st = fleet.state
    st.pos_ned[:] = rng.normal(0, 300, (n, 3))
    st.vel_ned[:] = rng.normal(0, 8, (n, 3))
    st.acc_ned[:] = rng.normal(0, 4, (n, 3))
    st.yaw_rad[:] = rng.uniform(-7, 7, n)
    fleet.sp.pos_ned[:] = rng.normal(0, 100, (n, 3))
    return fleet


def _reference_fields(name: str, ap: Any, now: float) -> dict[str, Any]:
    """The message's fields worked out one vehicle at a time with Python's math (the formulas
    the simulator packed with before it packed many vehicles at once)."""
    i = ap.i
    n, e, d = (float(v) for v in ap.fleet.pos_ned[i])
    vn, ve, vd = (float(v) for v in ap.fleet.vel_ned[i])
    yaw = float(ap.fleet.yaw_rad[i])
    t_ms = int(max(0.0, now - ap.boot) * 1000) & 0xFFFFFFFF
    if name == "local_position_ned":
        return {"time_boot_ms": t_ms, "x": n, "y": e, "z": d, "vx": vn, "vy": ve, "vz": vd}
    if name == "global_position_int":
        lat, lon = ap.ned_to_global(n, e)
        return {"time_boot_ms": t_ms, "lat": int(lat * 1e7 + 0.5), "lon": int(lon * 1e7 + 0.5),
                "alt": int((ap.cfg.home_alt_m - d) * 1000 + 0.5), "relative_alt": int(-d * 1000 + 0.5),
                "vx": int(vn * 100), "vy": int(ve * 100), "vz": int(vd * 100),
                "hdg": int(math.degrees(yaw) % 360 * 100 + 0.5) % 36000}
    if name == "attitude":
        an, ae = float(ap.fleet.acc_ned[i, 0]), float(ap.fleet.acc_ned[i, 1])
        c, s = math.cos(yaw), math.sin(yaw)
        return {"time_boot_ms": t_ms, "roll": math.atan2(-s * an + c * ae, 9.80665), "pitch": -math.atan2(c * an + s * ae, 9.80665),
                "yaw": yaw, "rollspeed": 0.0, "pitchspeed": 0.0, "yawspeed": 0.0}
    x, y, z = (float(v) for v in ap.sp.pos_ned[i])
    return {"time_boot_ms": t_ms, "coordinate_frame": 1, "type_mask": TM_POSITION_ONLY,
            "x": x, "y": y, "z": z, "vx": 0.0, "vy": 0.0, "vz": 0.0, "afx": 0.0, "afy": 0.0, "afz": 0.0, "yaw": 0.0, "yaw_rate": 0.0}


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_packed_streams_are_each_vehicles_own_message_and_the_scalar_formulas(seed: int) -> None:
    fleet = _flying_fleet(40, seed)
    rng = np.random.default_rng(seed + 10)
    for name, mid in _M.items():
        for ap in fleet.autopilots:
            ap.intervals = {mid: 0.02}
        fleet.state.pos_ned[:] = rng.normal(0, 300, (40, 3))
        now = fleet._next_tick
        items = fleet.step(now)  # one control tick
        blocks = [it for it in items if isinstance(it, Block)]
        assert len(blocks) == 1 and blocks[0].name == name and blocks[0].rows == list(range(40))
        block = blocks[0]
        frames = CodecSet([Codec(i + 1) for i in range(40)]).encode_block(block.rows, name, block.payloads)
        for k, i in enumerate(block.rows):
            ap = fleet.autopilots[i]
            own = Codec(i + 1).encode(ap.stream_message(mid, now))
            reference = Codec(i + 1).encode((name, _reference_fields(name, ap, now)))
            assert frames[k] == own == reference, (name, i)


def test_the_block_framer_is_the_codec_frame_by_frame() -> None:
    rng = np.random.default_rng(5)
    for name in ("local_position_ned", "global_position_int", "attitude", "position_target_local_ned", "heartbeat", "battery_status",
                 "home_position", "statustext"):
        dt = payload_dtype(name)
        recs = np.frombuffer(rng.integers(0, 256, dt.itemsize * 30, dtype=np.uint8).tobytes(), dtype=dt).copy()
        raw = recs.view(np.uint8).reshape(30, -1)
        raw[::4, -6:] = 0  # trailing zeros, cut from MAVLink 2 payloads
        raw[3] = 0  # an all-zero payload keeps one byte
        block_codecs = [Codec(k + 1, 1) for k in range(30)]
        own_codecs = [Codec(k + 1, 1) for k in range(30)]
        for k in range(30):
            block_codecs[k].mav.seq = own_codecs[k].mav.seq = (250 + k) % 256  # some wrap
        rows = list(range(0, 30, 2)) + list(range(1, 30, 2))
        got = CodecSet(block_codecs).encode_block(rows, name, recs[rows])
        want = [own_codecs[i].encode((name, {"__payload__": recs[i].tobytes()})) for i in rows]
        assert got == want, name
        assert [c.mav.seq for c in block_codecs] == [c.mav.seq for c in own_codecs]


def test_signing_codecs_sign_their_block_frames() -> None:
    key = bytes(range(32))
    codecs = [Codec(k + 1, 1, key if k == 1 else None) for k in range(3)]
    recs = np.zeros(3, dtype=payload_dtype("attitude"))
    recs["roll"] = [0.1, 0.2, 0.3]
    frames = CodecSet(codecs).encode_block([0, 1, 2], "attitude", recs)
    rx = Codec(255, 190, key)
    signed = list(rx.decode(frames[1], datagram=True))
    assert len(signed) == 1 and signed[0].get_signed() and signed[0].roll == pytest.approx(0.2)
    assert rx.decode(frames[0], datagram=True) == []  # a signing receiver drops the unsigned ones
    plain = Codec(255, 190)
    assert [m.roll for f in (frames[0], frames[2]) for m in plain.decode(f, datagram=True)] == pytest.approx([0.1, 0.3])


def test_streams_keep_their_rates_restart_on_request_and_stop_when_failed() -> None:
    fleet = Fleet(FleetConfig([VehicleConfig(sysid=i + 1, ekf_delay_s=0.0) for i in range(3)]))
    for ap in fleet.autopilots:
        ap.intervals = {0: 1.0, 32: 0.1, 30: 0.25}
    counts: dict[tuple[int, str], int] = {}
    for item in fleet.advance(10.0 - 1e-6):
        i, (name, _) = item
        counts[i, name] = counts.get((i, name), 0) + 1
    for i in range(3):
        assert counts[i, "heartbeat"] == 10 and counts[i, "local_position_ned"] == 100 and counts[i, "attitude"] == 40
    fleet.inject(1, "failure", 10.0)
    gcs = Codec(255, 190)
    vehicle = Codec(3, 1)
    data = gcs.encode(("command_long", {"target_system": 3, "target_component": 1, "command": 511, "confirmation": 0,
                                        "param1": 32.0, "param2": 500_000.0, "param3": 0, "param4": 0, "param5": 0, "param6": 0, "param7": 0}))
    (msg,) = vehicle.decode(data)
    fleet.handle(2, msg, 10.0)
    later = fleet.advance(20.0 - 1e-6)
    assert not [1 for i, _ in later if i == 1]  # a failed vehicle is silent
    lpn = [i for i, (name, _) in later if name == "local_position_ned"]
    assert lpn.count(0) == 100 and lpn.count(2) == 20  # vehicle 3 now at 2 Hz


def test_a_noisy_vehicle_reports_noisy_positions_beside_packed_ones() -> None:
    vs = [VehicleConfig(sysid=1, ekf_delay_s=0.0), VehicleConfig(sysid=2, ekf_delay_s=0.0, position_noise_m=2.0)]
    fleet = Fleet(FleetConfig(vs))
    for ap in fleet.autopilots:
        ap.intervals = {32: 0.02}
    out = fleet.advance(1.0 - 1e-6)
    rx = Codec(255, 190)
    xs: dict[int, list[float]] = {0: [], 1: []}
    for i, spec in out:
        for m in rx.decode(Codec(i + 1).encode(spec), datagram=True):
            xs[i].append(m.x)
    assert len(xs[0]) == len(xs[1]) == 50
    assert max(abs(x) for x in xs[0]) == 0.0  # on the ground at home
    assert np.std(xs[1]) > 0.5  # its own noise, drawn per message


def _command(gcs: Codec, vehicle: Codec, sysid: int, cmd: int, *p: float) -> Any:
    params = list(p) + [0.0] * (7 - len(p))
    data = gcs.encode(("command_long", {"target_system": sysid, "target_component": 1, "command": cmd, "confirmation": 0,
                                        **{f"param{k + 1}": params[k] for k in range(7)}}))
    return vehicle.decode(data)


def _fly(awake_always: bool) -> tuple[list[list[bytes]], Fleet, int]:
    """Two PX4 and one ArduPilot: take-off, offboard or guided set-points, then a stopped
    set-point stream, a lost ground station and a draining battery, to the landings."""
    vs = [VehicleConfig(sysid=1, autopilot="px4", ekf_delay_s=1.0),
          VehicleConfig(sysid=2, autopilot="px4", ekf_delay_s=1.0, params={"NAV_DLL_ACT": 3.0, "COM_DL_LOSS_T": 4.0}),
          VehicleConfig(sysid=3, autopilot="ardupilot", ekf_delay_s=1.0)]
    fleet = Fleet(FleetConfig(vs, seed=3))
    if awake_always:  # the reference: every vehicle's logic runs every tick
        for ap in fleet.autopilots:
            ap.quiet_until = lambda: -math.inf  # type: ignore[method-assign]
    updates = [0]
    for ap in fleet.autopilots:
        def counted(now: float, _update: Any = ap.update) -> Any:
            updates[0] += 1
            return _update(now)
        ap.update = counted  # type: ignore[method-assign]
    for ap in fleet.autopilots:
        ap.intervals = {**ap.intervals, 0: 1.0, 32: 0.05, 33: 0.2, 30: 0.2, 85: 0.5, 1: 1.0, 245: 0.5}
    gcs = Codec(255, 190)
    vehicles = [Codec(i + 1, 1) for i in range(3)]
    frames: list[list[bytes]] = []
    now = 0.0

    def send(i: int, msgs: list[Any]) -> None:
        for m in msgs:
            for spec in fleet.handle(i, m, now):
                frames[-1].append(vehicles[i].encode(spec))

    def setpoint(i: int, n: float, e: float, d: float) -> list[Any]:
        return vehicles[i].decode(gcs.encode(("set_position_target_local_ned", {
            "time_boot_ms": 0, "target_system": i + 1, "target_component": 1, "coordinate_frame": 1, "type_mask": 0x0DF8,
            "x": n, "y": e, "z": d, "vx": 0, "vy": 0, "vz": 0, "afx": 0, "afy": 0, "afz": 0, "yaw": 0, "yaw_rate": 0})))

    heartbeat = gcs.encode(("heartbeat", {"type": 6, "autopilot": 8, "base_mode": 0, "custom_mode": 0, "system_status": 4}))
    while now < 90.0:
        now = round(now + 0.1, 10)
        frames.append([])
        for i in range(3):
            if not (i == 1 and now > 30.0):  # vehicle 2's ground station goes quiet at 30 s
                send(i, vehicles[i].decode(heartbeat))
        if abs(now - 1.5) < 1e-9:
            send(0, _command(gcs, vehicles[0], 1, 400, 1))
            send(1, _command(gcs, vehicles[1], 2, 400, 1))
            send(2, _command(gcs, vehicles[2], 3, 176, 1, 4))
            send(2, _command(gcs, vehicles[2], 3, 400, 1))
            send(2, _command(gcs, vehicles[2], 3, 22, 0, 0, 0, 0, 0, 0, 8))
        if 1.5 < now <= 20.0:  # vehicle 1 streams set-points until 20 s, then stops (offboard loss)
            send(0, setpoint(0, 5.0, 3.0, -6.0))
            send(1, setpoint(1, -4.0, 2.0, -7.0))
        if abs(now - 3.0) < 1e-9:
            send(0, _command(gcs, vehicles[0], 1, 176, 1, 6, 0))
            send(1, _command(gcs, vehicles[1], 2, 176, 1, 6, 0))
        if 20.0 < now <= 40.0:
            send(1, setpoint(1, -4.0, 2.0, -7.0))
        if 10.0 <= now <= 12.0:
            send(2, setpoint(2, 6.0, -6.0, -8.0))
        if abs(now - 60.0) < 1e-9:  # vehicle 1, holding since its offboard loss, is told to land
            send(0, _command(gcs, vehicles[0], 1, 21))
        if abs(now - 25.0) < 1e-9:  # vehicle 3's battery close to its failsafe
            fleet.state.energy_used_wh[2] = fleet.cfg.vehicles[2].quad.battery_wh * 0.8805
        for item in fleet.step(now):
            if isinstance(item, Block):
                frames[-1].extend(CodecSet(vehicles).encode_block(item.rows, item.name, item.payloads))
            else:
                frames[-1].append(vehicles[item[0]].encode(item[1]))
    return frames, fleet, updates[0]


def test_quiet_vehicles_fly_as_vehicles_whose_logic_runs_every_tick() -> None:
    quiet, fleet_q, updates_q = _fly(awake_always=False)
    awake, fleet_a, updates_a = _fly(awake_always=True)
    assert len(quiet) == len(awake)
    for t, (a, b) in enumerate(zip(quiet, awake)):
        assert a == b, f"tick batch {t} differs"
    for name in ("pos_ned", "vel_ned", "energy_used_wh"):
        assert np.array_equal(getattr(fleet_q.state, name), getattr(fleet_a.state, name))
    # the flight went through what it should test: the failsafes acted and the vehicles landed
    rx = Codec(255, 190)
    texts = [m.text for batch in awake for f in batch for m in rx.decode(f, datagram=True) if m.get_type() == "STATUSTEXT"]
    assert any("offboard control lost" in t for t in texts)
    assert any("no GCS" in t for t in texts)
    assert any("low battery" in t for t in texts)
    assert not any(ap.armed for ap in fleet_q.autopilots)
    # and the quiet fleet skipped most of its vehicles' updates
    assert updates_a == 3 * (90 * 50 + 1)  # every tick from 0 to 90 s
    assert updates_q < updates_a / 3
