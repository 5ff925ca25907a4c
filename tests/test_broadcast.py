"""The broadcast wire format (mbc_gcs/broadcast.py, docs/broadcast.md): round trips through
pymavlink's own TUNNEL codec, split frames in any order, and everything an agent must refuse
(stale, partial, mixed, corrupt, not finite, garbage)."""

from __future__ import annotations

import dataclasses
import math
import struct
import zlib

import numpy as np
import pytest

from mbc_gcs.broadcast import (
    BROADCAST_PAYLOAD_TYPE,
    FRAME_PAYLOAD_MAX,
    OVERRIDE_RELOCATION,
    OVERRIDE_SAFETY,
    REPORT_APPLIED,
    REPORT_PAYLOAD_TYPE,
    Assembler,
    Broadcast,
    BroadcastError,
    Override,
    Report,
    decode_body,
    decode_report,
    encode_body,
    encode_report,
    frames,
    report_message,
    tunnel_messages,
)
from mbc_gcs.link import MavCodec


def sample(iteration: int = 7, k: int = 64, seed: int = 0) -> Broadcast:
    rng = np.random.default_rng(seed)
    return Broadcast(
        iteration=iteration, a=float(rng.random()), c=0.05 / (iteration + 1), sigma=tuple(rng.normal(0, 1e-3, k).tolist()),
        active=frozenset({1, 2, 3, 5, 9, 36}),
        overrides=(Override(3, OVERRIDE_SAFETY, (10.25, -3.5, 20.0)), Override(9, OVERRIDE_RELOCATION, (1e-9, 2.0, 3.0))),
    )


def over_the_wire(messages: list, codec: MavCodec | None = None) -> list[tuple[int, bytes]]:
    """Encode with pymavlink (as the link does) and parse back: (payload_type, payload) per frame."""
    tx = codec or MavCodec()
    rx = MavCodec(sysid=1, compid=1)
    out = []
    for spec in messages:
        for m, _ in rx.parse(tx.pack(spec)):
            assert m.get_type() == "TUNNEL" and m.target_system == 0
            out.append((m.payload_type, bytes(m.payload[: m.payload_length])))
    return out


@pytest.mark.parametrize("k", [0, 1, 14, 64, 256, 900])
def test_a_broadcast_survives_the_codec_whole_in_any_order(k: int) -> None:
    b = sample(k=k)
    wire = over_the_wire(tunnel_messages(b))
    assert all(len(p) <= FRAME_PAYLOAD_MAX for _, p in wire)
    assert len(wire) == max(1, math.ceil(len(encode_body(b)) / (FRAME_PAYLOAD_MAX - 11)))
    for order in (list(range(len(wire))), list(range(len(wire)))[::-1], list(np.random.default_rng(k).permutation(len(wire)))):
        asm = Assembler()
        got = [asm.feed(*wire[i]) for i in order]
        assert all(g is None for g in got[:-1])
        assert got[-1] == b  # floats bit for bit
        assert asm.refused == {}


def test_the_body_is_what_the_spec_says() -> None:
    # docs/broadcast.md, "Body": a, c (f64), K (u16), K x f64, bitmap length (u8), bitmap, overrides
    b = Broadcast(iteration=3, a=2.0, c=0.5, sigma=(1.0, -1.0), active=frozenset({1, 3, 9}),
                  overrides=(Override(3, OVERRIDE_SAFETY, (1.0, 2.0, 3.0)),))
    body = encode_body(b)
    want = struct.pack("<ddH", 2.0, 0.5, 2) + struct.pack("<2d", 1.0, -1.0) + bytes([2, 0b101, 0b1])
    want += bytes([1]) + struct.pack("<BBddd", 3, OVERRIDE_SAFETY, 1.0, 2.0, 3.0)
    assert body == want
    (p,) = frames(b)
    assert p == struct.pack("<BIIBB", 1, 3, zlib.crc32(body), 0, 1) + body
    assert decode_body(3, body) == b


def test_the_sizes_are_those_docs_broadcast_md_gives() -> None:
    b16 = Broadcast(1, 1.0, 1.0, (0.0,) * 16, frozenset(range(1, 65)))
    b64 = Broadcast(1, 1.0, 1.0, (0.0,) * 64, frozenset(range(1, 10)))
    assert (len(encode_body(b16)), len(frames(b16))) == (156, 2)
    assert (len(encode_body(b64)), len(frames(b64))) == (534, 5)
    one = Broadcast(1, 1.0, 1.0, (0.0,) * 64, frozenset(range(1, 10)), (Override(2, OVERRIDE_SAFETY, (0.0, 0.0, 0.0)),))
    assert len(encode_body(one)) == 534 + 26
    r = Report(1, 1, REPORT_APPLIED, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert len(report_message(r)[1]["payload"]) == 128 and report_message(r)[1]["payload_length"] == 127


def test_stale_partial_and_mixed_broadcasts_are_refused() -> None:
    old, new = sample(iteration=10, k=300), sample(iteration=11, k=300, seed=1)
    f_old, f_new = frames(old), frames(new)
    asm = Assembler()
    # a partial broadcast is never handed out; a newer one drops it
    for p in f_old[:-1]:
        assert asm.feed(BROADCAST_PAYLOAD_TYPE, p) is None
    assert asm.pending() == [{"iteration": 10, "have": len(f_old) - 1, "need": len(f_old)}]
    out = [asm.feed(BROADCAST_PAYLOAD_TYPE, p) for p in f_new]
    assert out[-1] == new and asm.refused == {"partial": 1}
    # the rest of the old one, and the whole old one again, are stale now
    assert asm.feed(BROADCAST_PAYLOAD_TYPE, f_old[-1]) is None
    assert all(asm.feed(BROADCAST_PAYLOAD_TYPE, p) is None for p in f_old)
    assert asm.refused["stale"] == 1 + len(f_old)
    # the same broadcast twice: handed out once
    assert all(asm.feed(BROADCAST_PAYLOAD_TYPE, p) is None for p in f_new)
    # frames of two different broadcasts for one iteration never mix (the CRC ties them)
    a, b = sample(iteration=20, k=200, seed=2), sample(iteration=20, k=200, seed=3)
    fa, fb = frames(a), frames(b)
    asm = Assembler()
    assert all(asm.feed(BROADCAST_PAYLOAD_TYPE, p) is None for p in fa[:-1] + fb[:-1])
    assert asm.feed(BROADCAST_PAYLOAD_TYPE, fb[-1]) == b
    assert asm.feed(BROADCAST_PAYLOAD_TYPE, fa[-1]) is None and asm.refused["stale"] == 1


def test_a_frame_changed_on_the_way_is_refused_by_the_crc() -> None:
    f = frames(sample(k=100))
    bad = bytearray(f[1])
    bad[40] ^= 0x10
    asm = Assembler()
    assert all(asm.feed(BROADCAST_PAYLOAD_TYPE, p) is None for p in [f[0], bytes(bad), *f[2:]])
    assert asm.refused == {"crc": 1} and asm.last == -1


def test_garbage_and_other_payload_types_never_raise_and_are_never_a_broadcast() -> None:
    rng = np.random.default_rng(5)
    asm = Assembler()
    for n in range(2000):
        payload = bytes(rng.integers(0, 256, size=int(rng.integers(0, 129)), dtype=np.uint8))
        if n % 3 == 0 and len(payload) >= 11:  # a well-formed header over a random body
            body = payload[11:]
            payload = struct.pack("<BIIBB", 1, n + 1, zlib.crc32(body), 0, 1) + body
        assert asm.feed(BROADCAST_PAYLOAD_TYPE, payload) is None
        assert asm.feed(1, payload) is None
    assert sum(asm.refused.values()) == 2000
    with pytest.raises(BroadcastError):
        decode_body(1, b"\x00" * 5)
    # a flood of first frames of one iteration's made-up variants keeps a bounded state
    asm = Assembler()
    for n in range(500):
        asm.feed(BROADCAST_PAYLOAD_TYPE, struct.pack("<BIIBB", 1, 99, n, 0, 2) + b"x")
    assert len(asm.pending()) <= 4


def test_numbers_that_are_not_finite_are_refused_both_ways() -> None:
    b = sample(k=3)
    with pytest.raises(BroadcastError, match="not finite"):
        encode_body(Broadcast(1, a=math.nan, c=0.1, sigma=(0.0,), active=frozenset({1})))
    with pytest.raises(BroadcastError, match="not finite"):
        encode_body(Broadcast(1, a=1.0, c=0.1, sigma=(math.inf,), active=frozenset({1})))
    body = bytearray(encode_body(b))
    body[16 + 2: 16 + 2 + 8] = struct.pack("<d", math.nan)  # the first sigma
    with pytest.raises(BroadcastError, match="not finite"):
        decode_body(1, bytes(body))
    asm = Assembler()
    assert asm.feed(BROADCAST_PAYLOAD_TYPE, struct.pack("<BIIBB", 1, 1, zlib.crc32(bytes(body)), 0, 1) + bytes(body)) is None
    assert asm.refused == {"malformed": 1}
    with pytest.raises(BroadcastError):
        encode_body(Broadcast(1, a=1.0, c=0.1, sigma=(), active=frozenset({0})))  # ids start at 1


def test_a_report_round_trips_through_the_codec_and_garbage_is_refused() -> None:
    r = Report(iteration=41, agent_id=7, status=REPORT_APPLIED, position_enu=(1.4, -2.45, 20.3), target_enu=(1.5, -2.25, 20.0),
               step_enu=(0.1, 0.2, -0.3), velocity_enu=(0.3, -0.1, 0.0), goal_enu=(2.0, -3.0, 0.0))
    ((ptype, payload),) = over_the_wire([report_message(r)])
    assert ptype == REPORT_PAYLOAD_TYPE and decode_report(payload) == r
    fresh = dataclasses.replace(r, goal_enu=(math.nan,) * 3)  # no smoothed goal yet: three NaN
    assert all(math.isnan(v) for v in decode_report(encode_report(fresh)).goal_enu)
    for bad in ((math.nan, 1.0, 2.0), (math.inf,) * 3):
        with pytest.raises(BroadcastError):
            encode_report(dataclasses.replace(r, goal_enu=bad))
        raw = bytearray(encode_report(r))
        raw[-24:] = struct.pack("<3d", *bad)
        with pytest.raises(BroadcastError):
            decode_report(bytes(raw))
    for bad in (payload[:-1], b"\x02" + payload[1:], payload[:5] + b"\x00" + payload[6:]):
        with pytest.raises(BroadcastError):
            decode_report(bad)
