"""Ground-station links over real sockets against the simulator; URLs; the tlog."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil
from simhelpers import framing_cases

from mbc_gcs.link import Endpoint, LinkError, MavCodec, create_link, parse_url
from mbc_gcs.tlog import TlogWriter
from sim.autopilots import VehicleConfig
from sim.fleet import FleetConfig
from sim.server import FleetServer


def test_parse_url() -> None:
    assert parse_url("udpin://0.0.0.0:14540").scheme == "udpin"
    assert parse_url("udp://:14540").scheme == "udpin"
    assert parse_url("udp://127.0.0.1:14540").scheme == "udpout"
    assert parse_url("tcp://127.0.0.1:5760").port == 5760
    assert parse_url("serial:///dev/ttyUSB0") == Endpoint("serial", "/dev/ttyUSB0", 57600)
    assert parse_url("serial:///dev/ttyACM0:115200") == Endpoint("serial", "/dev/ttyACM0", 115200)
    assert parse_url("serial:///dev/serial/by-id/usb-3D_Robotics-if00:921600").host == "/dev/serial/by-id/usb-3D_Robotics-if00"
    assert parse_url("serial://COM3:57600") == Endpoint("serial", "COM3", 57600)
    for bad in ("udp://127.0.0.1", "tcp://:5760", "udpout://host:notaport", "udp://127.0.0.1:99999", "tcp://h:0",
                "serial://", "serial://ttyUSB0", "serial:///dev/ttyUSB0:12345", "serial:///dev/ttyUSB0:fast",
                "http://127.0.0.1:80", "", "udp://127.0.0.1:14540/x", "udp://127.0.0.1:14540?a=1"):
        with pytest.raises(LinkError):
            parse_url(bad)


class Inbox:
    def __init__(self) -> None:
        self.msgs: list[Any] = []

    def __call__(self, msg: Any, now: float) -> None:
        self.msgs.append(msg)

    def of(self, kind: str, sysid: int | None = None) -> list[Any]:
        return [m for m in self.msgs if m.get_type() == kind and (sysid is None or m.get_srcSystem() == sysid)]


async def wait_for(pred: Any, timeout: float = 5.0) -> None:
    end = asyncio.get_running_loop().time() + timeout
    while not pred():
        if asyncio.get_running_loop().time() > end:
            raise AssertionError("timed out")
        await asyncio.sleep(0.02)


async def test_several_vehicles_on_one_udpin_socket_routed_by_sysid(tmp_path: Path) -> None:
    inbox = Inbox()
    tlog = TlogWriter(tmp_path / "flight.tlog")
    link = create_link("udpin://127.0.0.1:0", MavCodec(), inbox, tlog)
    await link.open()
    port = link.local_port
    srv = FleetServer(FleetConfig([VehicleConfig(sysid=i + 1) for i in range(3)]), layout="px4", base_port=0,
                      remote_ports=[port] * 3, speedup=2.0)
    await srv.start()
    try:
        await wait_for(lambda: {m.get_srcSystem() for m in inbox.of("HEARTBEAT")} >= {1, 2, 3})
        link.send(("command_long", dict(target_system=2, target_component=1, command=512, confirmation=0,
                                        param1=148, param2=0, param3=0, param4=0, param5=0, param6=0, param7=0)), sysid=2)
        await wait_for(lambda: inbox.of("COMMAND_ACK", 2) and inbox.of("AUTOPILOT_VERSION", 2))
        assert not inbox.of("COMMAND_ACK", 1) and not inbox.of("COMMAND_ACK", 3)
        assert link.tx_packets == 1 and link.rx_packets > 10
    finally:
        await srv.stop()
        await link.close()
        tlog.close()
    # pymavlink's own reader reads the log, both directions, every vehicle
    mlog = mavutil.mavlink_connection(str(tmp_path / "flight.tlog"))
    seen: dict[int, int] = {}
    links: set[int] = set()
    try:
        while (m := mlog.recv_match()) is not None:
            seen[m.get_srcSystem()] = seen.get(m.get_srcSystem(), 0) + 1
            links.add(mlog._link)
    finally:
        mlog.close()
    assert {1, 2, 3, 255} <= set(seen)
    assert seen[255] == 1 and links == {0, 3}


async def test_tcp_link_to_an_ardupilot_style_vehicle() -> None:
    inbox = Inbox()
    srv = FleetServer(FleetConfig([VehicleConfig(sysid=7, autopilot="ardupilot", ekf_delay_s=0.5)]), layout="ardupilot", base_port=0, speedup=2.0)
    await srv.start()
    link = create_link(f"tcp://127.0.0.1:{srv.ports[0]}", MavCodec(), inbox)
    await link.open()
    try:
        await wait_for(lambda: inbox.of("HEARTBEAT", 7))
        assert inbox.of("HEARTBEAT", 7)[0].autopilot == 3
        link.send(("command_long", dict(target_system=7, target_component=1, command=511, confirmation=0,
                                        param1=32, param2=100_000, param3=0, param4=0, param5=0, param6=0, param7=0)))
        await wait_for(lambda: len(inbox.of("LOCAL_POSITION_NED", 7)) > 3)
    finally:
        await link.close()
        await srv.stop()


async def test_unreachable_tcp_and_busy_udp_give_link_errors() -> None:
    inbox = Inbox()
    probe = create_link("udpin://127.0.0.1:0", MavCodec(), inbox)
    await probe.open()
    try:
        busy = create_link(f"udpin://127.0.0.1:{probe.local_port}", MavCodec(), inbox)
        with pytest.raises(LinkError, match="Address already in use.*another program holds .*Stop it, or give this link another port"):
            await busy.open()
        dead = create_link(f"tcp://127.0.0.1:{probe.local_port}", MavCodec(), inbox)  # nobody listens on TCP there
        with pytest.raises(LinkError, match="nothing listens there"):
            await dead.open()
    finally:
        await probe.close()


async def test_signed_link_talks_to_a_signing_vehicle() -> None:
    key = bytes(range(7, 39))
    inbox = Inbox()
    srv = FleetServer(FleetConfig([VehicleConfig(sysid=1, ekf_delay_s=0.2)]), speedup=2.0, signing_key=key)
    await srv.start()
    link = create_link(f"udpout://127.0.0.1:{srv.ports[0]}", MavCodec(signing_key=key), inbox)
    await link.open()
    try:
        link.send(("heartbeat", dict(type=6, autopilot=8, base_mode=0, custom_mode=0, system_status=4)))
        await wait_for(lambda: inbox.of("HEARTBEAT", 1))
        assert inbox.of("HEARTBEAT", 1)[-1].get_signed()
        await asyncio.sleep(0.2)
        link.send(("command_long", dict(target_system=1, target_component=1, command=400, confirmation=0,
                                        param1=1, param2=0, param3=0, param4=0, param5=0, param6=0, param7=0)))
        await wait_for(lambda: inbox.of("COMMAND_ACK", 1))
        assert inbox.of("COMMAND_ACK", 1)[-1].result == 0 and srv.fleet.autopilots[0].armed
    finally:
        await link.close()
        await srv.stop()


def test_split_frames_matches_the_decoder() -> None:
    from mbc_gcs.link import MavCodec, split_frames

    tx = MavCodec(1, 1)
    frames = [tx.pack(("heartbeat", {"type": 2, "autopilot": 12, "base_mode": 1, "custom_mode": 0, "system_status": 4})),
              tx.pack(("local_position_ned", {"time_boot_ms": 5, "x": 1.0, "y": 2.0, "z": -3.0, "vx": 0.0, "vy": 0.0, "vz": 0.0}))]
    signed = MavCodec(1, 1, bytes(range(32))).pack(("ping", {"time_usec": 1, "seq": 2, "target_system": 0, "target_component": 0}))
    data = b"\x00junk" + frames[0] + signed + frames[1]
    assert split_frames(data) == [frames[0], signed, frames[1]]
    assert split_frames(data + frames[0][:5]) == [frames[0], signed, frames[1]]  # a cut frame is left out
    assert [raw for _, raw in MavCodec(255, 190).parse(frames[0] + frames[1])] == frames


async def test_a_failing_handler_is_logged_once_per_kind_and_the_link_goes_on(caplog: pytest.LogCaptureFixture) -> None:
    from pymavlink.dialects.v20 import common as mavlink2

    calls: list[str] = []

    def handler(msg: Any, now: float) -> None:
        calls.append(msg.get_type())
        if msg.get_type() == "HEARTBEAT":
            raise RuntimeError("a consumer bug")

    link = create_link("udpin://127.0.0.1:0", MavCodec(), handler)
    await link.open()
    enc = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    import socket

    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for _ in range(5):
            tx.sendto(enc.heartbeat_encode(2, 12, 0, 0, 3).pack(enc), ("127.0.0.1", link.local_port))
            tx.sendto(enc.ping_encode(1, 2, 0, 0).pack(enc), ("127.0.0.1", link.local_port))
        await wait_for(lambda: len(calls) == 10)
    finally:
        tx.close()
        await link.close()
    assert calls.count("HEARTBEAT") == 5 and calls.count("PING") == 5  # every message still delivered
    failures = [r for r in caplog.records if "handler failed on HEARTBEAT" in r.getMessage()]
    assert len(failures) == 1


def test_a_frame_split_across_tcp_reads_survives_another_links_datagrams() -> None:
    from pymavlink.dialects.v20 import common as mavlink2

    from mbc_gcs.link import TcpLink, UdpLink

    got: list[tuple[str, int]] = []
    codec = MavCodec()  # one codec for the flight's links, as fly uses

    def inbox(msg: Any, now: float) -> None:
        got.append((msg.get_type(), msg.get_srcSystem()))

    tcp = TcpLink("tcp://127.0.0.1:5760", codec, inbox)
    udp = UdpLink("udpin://127.0.0.1:0", codec, inbox)
    enc1 = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    enc2 = mavlink2.MAVLink(None, srcSystem=2, srcComponent=1)
    frame = bytes(enc1.heartbeat_encode(2, 3, 0, 0, 3).pack(enc1))
    tcp._deliver(frame[:7], datagram=False)  # the first half of a frame on the TCP stream
    udp._deliver(bytes(enc2.heartbeat_encode(2, 12, 0, 0, 3).pack(enc2)), datagram=True, peer=("127.0.0.1", 9))
    tcp._deliver(frame[7:], datagram=False)
    assert got == [("HEARTBEAT", 2), ("HEARTBEAT", 1)]


def test_frame_header_reads_source_message_and_target_without_decoding() -> None:
    from pymavlink.dialects.v20 import common as m

    from mbc_gcs.link import frame_header
    from mbc_gcs.protocol import GCS_HEARTBEAT
    from mbc_gcs.setpoints import position_target_local_ned

    codec = MavCodec(255, 190)
    cmd = ("command_long", {"target_system": 9, "target_component": 1, "command": 400, "confirmation": 0,
                            **{f"param{i}": 0.0 for i in range(1, 8)}})
    assert frame_header(codec.pack(position_target_local_ned(7, 1.0, 2.0, -3.0))) == (255, 84, 7)
    assert frame_header(codec.pack(cmd)) == (255, m.MAVLINK_MSG_ID_COMMAND_LONG, 9)
    assert frame_header(codec.pack(GCS_HEARTBEAT)) == (255, 0, None)  # no target: for everyone
    # MAVLink 2 cuts trailing zeros: a target of 0 at the payload's end is not in the frame at all
    tunnel = codec.pack(("tunnel", {"target_system": 0, "target_component": 0, "payload_type": 0, "payload_length": 0,
                                    "payload": [0] * 128}))
    assert frame_header(tunnel)[2] == 0
    # the decoder's answer for every frame of a real ArduCopter SITL log (three vehicles, a ground station)
    from mbc_gcs.replay import iter_tlog

    path = Path(__file__).resolve().parents[2] / "shared" / "data" / "arducopter-3x-guided.tlog"
    if not path.exists():
        pytest.skip("the shared ArduCopter tlog is not here")
    mav = m.MAVLink(None)
    mav.robust_parsing = True
    checked = 0
    for _, _, msgid, raw in iter_tlog(path.read_bytes()):
        if msgid not in m.mavlink_map:
            continue
        msg = mav.decode(bytearray(raw))
        src, mid, target = frame_header(raw)
        assert (src, mid) == (msg.get_srcSystem(), msg.get_msgId())
        assert target == getattr(msg, "target_system", None), msg.get_type()
        checked += target is not None
    assert checked > 100


async def test_a_batch_packs_frames_for_one_peer_into_few_datagrams() -> None:
    from mbc_gcs.link import DATAGRAM_MAX
    from mbc_gcs.setpoints import position_target_local_ned
    from sim.udp import UdpSocket

    got: list[bytes] = []
    peer = UdpSocket(lambda data, addr: got.append(data))
    port = peer.open("127.0.0.1", 0)
    link = create_link(f"udpout://127.0.0.1:{port}", MavCodec(255, 190), Inbox())
    await link.open()
    try:
        with link.batch():
            sent = [link.send(position_target_local_ned(k % 250 + 1, float(k), 0.0, -5.0)) for k in range(60)]
            assert not got  # nothing leaves inside the batch
        await asyncio.sleep(0.2)
        assert 1 < len(got) <= 3 and all(len(d) <= DATAGRAM_MAX for d in got)
        assert b"".join(got) == b"".join(sent)  # every frame, in order
        link.send(position_target_local_ned(1, 0.0, 0.0, -5.0))  # outside a batch: at once, alone
        await asyncio.sleep(0.2)
        assert len(got[-1]) == len(sent[0])
    finally:
        await link.close()
        peer.close()


async def test_one_pass_of_the_event_loop_reads_for_at_most_the_budget_and_loses_nothing() -> None:
    """Four sockets with 16 datagrams each waiting, 2 ms of handling per datagram: a timer due
    now runs after a few datagrams (the pass's reading budget, 5 ms, then one per further
    socket), not after all 64 (about 0.13 s: a set-point tick kept waiting behind a burst of
    telemetry); every socket reads in every pass; every datagram is read later, in order."""
    import socket
    import time

    from sim.udp import READ_BUDGET_S, UdpSocket

    handled: list[tuple[int, bytes]] = []

    def slow(k: int) -> Any:
        def on(data: bytes, addr: Any) -> None:
            time.sleep(0.002)
            handled.append((k, data))
        return on

    socks = [UdpSocket(slow(k), batch=16) for k in range(4)]
    ports = [s.open("127.0.0.1", 0) for s in socks]
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for port in ports:
            for j in range(16):
                tx.sendto(bytes([j]), ("127.0.0.1", port))
        time.sleep(0.05)  # all in the kernel's buffers before the loop looks
        loop = asyncio.get_running_loop()
        before_timer: list[int] = []
        loop.call_later(0.0, lambda: before_timer.append(len(handled)))
        end = time.monotonic() + 10.0
        while len(handled) < 64 and time.monotonic() < end:
            await asyncio.sleep(0.01)
        assert before_timer and before_timer[0] <= READ_BUDGET_S / 0.002 + 1 + 3, before_timer
        assert {k for k, _ in handled[: before_timer[0]]} == {0, 1, 2, 3}  # none waits a whole pass
        assert len(handled) == 64
        for k in range(4):
            assert [d for kk, d in handled if kk == k] == [bytes([j]) for j in range(16)]
    finally:
        tx.close()
        for s in socks:
            s.close()


@pytest.mark.parametrize("key", [None, bytes(range(32))])
def test_datagrams_of_whole_frames_decode_as_the_byte_by_byte_parser_does(key: bytes | None, monkeypatch: pytest.MonkeyPatch) -> None:
    """The direct decode of a datagram of whole frames gives what pymavlink's framing gives: the
    same messages, raw frames and counts, for good, corrupt, signed, forged, unknown, cut and
    concatenated input, and datagrams of several such frames."""
    import mbc_gcs.link as link

    cases = framing_cases(key)

    def run() -> list[Any]:
        codec = MavCodec(signing_key=key)
        out = []
        for data in cases:
            codec.reset()
            got = codec.parse(data)
            out.append(([(m.to_dict(), m.get_srcSystem(), m.get_seq(), raw) for m, raw in got], codec.bad_packets, dict(codec.unknown_ids)))
        return out

    fast = run()
    monkeypatch.setattr(link, "_whole_v2_frames", lambda data: None)  # never whole frames: always the framing
    assert run() == fast
    assert sum(bool(msgs) for msgs, _, _ in fast) >= 3  # good frames did come through (signed: each once, replays refused)
    assert fast[-1][1] > 100  # and bad ones were counted


def test_a_tlog_with_a_max_delay_flushes_once_the_oldest_packet_is_that_old(tmp_path: Path) -> None:
    import time

    path = tmp_path / "f.tlog"
    w = TlogWriter(path, max_delay_s=0.2)
    try:
        w.write(b"\xfd" + bytes(20), outgoing=False)
        w.write(b"\xfd" + bytes(20), outgoing=True)
        w.flush()
        assert path.stat().st_size == 0  # not due yet: still in the buffer
        time.sleep(0.25)
        w.write(b"\xfd" + bytes(20), outgoing=False)  # the first is 0.25 s old: this write flushes all three
        assert path.stat().st_size == 3 * 29
        w.write(b"\xfd" + bytes(20), outgoing=False)
        assert path.stat().st_size == 3 * 29
        time.sleep(0.25)
        w.flush()  # what the flight's flusher calls when no traffic comes
        assert path.stat().st_size == 4 * 29
        w.write(b"\xfd" + bytes(20), outgoing=False)
        w.flush(force=True)
        assert path.stat().st_size == 5 * 29
    finally:
        w.close()
    plain = TlogWriter(tmp_path / "g.tlog")  # without: every record flushed at once
    try:
        plain.write(b"\xfd" + bytes(20), outgoing=False)
        assert (tmp_path / "g.tlog").stat().st_size == 29
    finally:
        plain.close()
