"""The simulator's MAVLink codec: pymavlink used only to pack and parse bytes (sans-IO).

Messages are data: a spec is ``(name, fields)`` with the lower-case pymavlink message name, e.g.
``("heartbeat", {"type": 2, ...})``. Each vehicle owns one :class:`Codec`, the only place its
messages are encoded, so sequence numbers and signing timestamps stay monotonic.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from ._jit import jit

_mcrf4xx: Callable[..., int] | None
try:  # the C CRC pymavlink itself uses when present
    from fastcrc.crc16 import mcrf4xx as _mcrf4xx
except ImportError:  # pragma: no cover
    _mcrf4xx = None

__all__ = ("MAVLINK_V1", "MAVLINK_V2", "Codec", "CodecSet", "MessageSpec", "decode_frames", "frame_size", "mavlink", "payload_dtype",
           "whole_v2_frames")

MessageSpec = tuple[str, dict[str, Any]]


MAVLINK_V1: int = mavlink.PROTOCOL_MARKER_V1
MAVLINK_V2: int = mavlink.PROTOCOL_MARKER_V2
"""The start-of-frame bytes of MAVLink 1 and 2 (0xFE, 0xFD)."""
_CRC_LEN = 2
_V1_OVERHEAD: int = mavlink.HEADER_LEN_V1 + _CRC_LEN
_V2_OVERHEAD: int = mavlink.HEADER_LEN_V2 + _CRC_LEN
_SIGNATURE_LEN: int = mavlink.MAVLINK_SIGNATURE_BLOCK_LEN


def frame_size(data: bytes, i: int) -> int:
    """Length of the MAVLink frame starting at ``data[i]``, from its header alone (MAVLink 2:
    header, payload, CRC and the signature when flagged; MAVLink 1: header, payload, CRC); 0 when
    ``data[i]`` is no frame start or the header is cut."""
    b = data[i]
    if b == MAVLINK_V2 and i + 3 <= len(data):
        return _V2_OVERHEAD + data[i + 1] + (_SIGNATURE_LEN if data[i + 2] & mavlink.MAVLINK_IFLAG_SIGNED else 0)
    if b == MAVLINK_V1 and i + 2 <= len(data):
        return _V1_OVERHEAD + data[i + 1]
    return 0


def whole_v2_frames(data: bytes) -> list[bytes] | None:
    """``data`` cut into MAVLink 2 frames by their headers when it is nothing but whole ones end
    to end (None otherwise: garbage, a cut frame, MAVLink 1, nothing)."""
    out = []
    i, n = 0, len(data)
    while i < n:
        size = frame_size(data, i) if data[i] == MAVLINK_V2 else 0
        if not size or i + size > n:
            return None
        out.append(bytes(data[i : i + size]))
        i += size
    return out or None


def decode_frames(mav: Any, frames: list[bytes]) -> tuple[list[Any], list[bytes], int]:
    """Whole MAVLink 2 frames through pymavlink's ``decode`` one by one: the checks (CRC,
    signature) and the messages of its parser, without its byte-by-byte framing. Returns the
    messages, their frames and how many frames were refused."""
    msgs: list[Any] = []
    kept: list[bytes] = []
    bad = 0
    for frame in frames:
        if frame[2] & ~mavlink.MAVLINK_IFLAG_SIGNED:  # unknown incompat flags: pymavlink's parser refuses them
            bad += 1
            continue
        try:
            msgs.append(mav.decode(bytearray(frame)))
        except Exception:  # noqa: BLE001 - MAVError (bad CRC or signature) or a malformed payload
            bad += 1
            continue
        kept.append(frame)
    return msgs, kept, bad


_HEADER = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")
_FastInfo = tuple[int, int, struct.Struct, list[tuple[str, int, Any]], "list[str] | None"]
_FAST: dict[str, _FastInfo] = {}


def _fast_info(name: str) -> _FastInfo:
    cls = getattr(mavlink, f"MAVLink_{name}_message")
    order = []
    fmt = cls.unpacker.format
    for fname, alen in zip(cls.ordered_fieldnames, cls.array_lengths):
        default: Any = 0
        if alen:
            default = b"" if cls.fieldtypes[cls.fieldnames.index(fname)] == "char" else [0] * alen
        order.append((fname, alen, default))
    scalar = None if any(alen for _, alen, _ in order) else [n for n, _, _ in order]
    info = (cls.id, cls.crc_extra, struct.Struct(fmt), order, scalar)
    _FAST[name] = info
    return info


def payload_dtype(name: str) -> np.dtype:
    """The numpy record of message ``name``'s payload in wire order (little-endian, packed):
    an array of them is the payloads of many vehicles at once (:meth:`CodecSet.encode_block`). Array
    fields are sub-arrays of their element type, ``char`` fields fixed byte strings."""
    cls = getattr(mavlink, f"MAVLink_{name}_message")
    fmt = cls.unpacker.format.lstrip("<")
    fields: list[tuple[Any, ...]] = []
    k = 0
    for fname in cls.ordered_fieldnames:
        # each field is one struct code, with a count for arrays and char strings
        count = ""
        while fmt[k].isdigit():
            count += fmt[k]
            k += 1
        code = fmt[k]
        k += 1
        base = {"B": "u1", "b": "i1", "H": "<u2", "h": "<i2", "I": "<u4", "i": "<i4", "Q": "<u8", "q": "<i8",
                "f": "<f4", "d": "<f8", "c": "S1"}.get(code)
        if code == "s":
            fields.append((fname, f"S{count or 1}"))
        elif base is None:  # pragma: no cover - every MAVLink type is above
            raise ValueError(f"{name}: struct code {code!r}")
        elif count and int(count) > 1:
            fields.append((fname, base, (int(count),)))
        else:
            fields.append((fname, base))
    dt = np.dtype(fields)
    if dt.itemsize != cls.unpacker.size:  # pragma: no cover - a layout numpy pads differently
        raise ValueError(f"{name}: record of {dt.itemsize} bytes against {cls.unpacker.size}")
    return dt


def _frames(payload: np.ndarray, seq: np.ndarray, sysid: np.ndarray, compid: np.ndarray, msgid: int,
            crc_extra: int) -> tuple[np.ndarray, np.ndarray]:
    """Unsigned MAVLink 2 frames of one message for many senders: row r's payload (trailing
    zeros cut, at least one byte), header with ``seq[r]``, ``sysid[r]``, ``compid[r]``, and the
    X.25 CRC with ``crc_extra``. Returns the frames end to end and the offset of each (R + 1)."""
    rows, width = payload.shape
    out = np.empty(rows * (width + 12), dtype=np.uint8)
    offsets = np.empty(rows + 1, dtype=np.int64)
    pos = 0
    for r in range(rows):
        n = width
        while n > 1 and payload[r, n - 1] == 0:
            n -= 1
        offsets[r] = pos
        out[pos] = 0xFD
        out[pos + 1] = n
        out[pos + 2] = 0
        out[pos + 3] = 0
        out[pos + 4] = seq[r]
        out[pos + 5] = sysid[r]
        out[pos + 6] = compid[r]
        out[pos + 7] = msgid & 0xFF
        out[pos + 8] = (msgid >> 8) & 0xFF
        out[pos + 9] = (msgid >> 16) & 0xFF
        for j in range(n):
            out[pos + 10 + j] = payload[r, j]
        crc = 0xFFFF
        for j in range(1, 11 + n):
            b = out[pos + j] if j < 10 + n else crc_extra
            tmp = (b ^ (crc & 0xFF)) & 0xFF
            tmp = (tmp ^ (tmp << 4)) & 0xFF
            crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
        out[pos + 10 + n] = crc & 0xFF
        out[pos + 11 + n] = crc >> 8
        pos += 12 + n
    offsets[rows] = pos
    return out, offsets


_frames_compiled = jit(_frames)


class CodecSet:
    """The codecs of many endpoints (a fleet's vehicles), for sending one message from many
    of them at once (:meth:`encode_block`)."""

    def __init__(self, codecs: Sequence[Codec]) -> None:
        self.codecs = list(codecs)
        self._sysid = np.array([c.sysid for c in self.codecs], dtype=np.uint8)
        self._compid = np.array([c.compid for c in self.codecs], dtype=np.uint8)

    def encode_block(self, rows: list[int], name: str, payloads: np.ndarray) -> list[bytes]:
        """``payloads[k]`` (a :func:`payload_dtype` record of ``name``) sent by codec
        ``rows[k]``: the same bytes as that codec's :meth:`Codec.encode` of each in turn
        (tested); each codec's sequence advances by one. Signing codecs encode theirs one by
        one (through pymavlink)."""
        count = len(rows)
        if count == 0:
            return []
        mavs = [self.codecs[i].mav for i in rows]
        if _mcrf4xx is None or any(m.signing.sign_outgoing for m in mavs):
            return [self.codecs[i].encode((name, {"__payload__": payloads[k].tobytes()})) for k, i in enumerate(rows)]
        msgid, crc_extra = (_FAST.get(name) or _fast_info(name))[:2]
        seq = np.fromiter([m.seq for m in mavs], dtype=np.uint8, count=count)
        idx = np.asarray(rows)
        raw = np.ascontiguousarray(payloads).view(np.uint8).reshape(count, payloads.dtype.itemsize)
        buf, offsets = _frames_compiled(raw, seq, self._sysid[idx], self._compid[idx], msgid, crc_extra)
        data = buf.tobytes()
        bounds = offsets.tolist()
        for m in mavs:
            m.seq = (m.seq + 1) & 0xFF
        return [data[bounds[k]:bounds[k + 1]] for k in range(count)]


def warm_up() -> None:
    """Compile the block framer now (a simulator that compiled it at its first tick would stop
    for a second with its clock running)."""
    _frames_compiled(np.zeros((1, 2), dtype=np.uint8), np.zeros(1, np.uint8), np.ones(1, np.uint8), np.ones(1, np.uint8), 0, 50)


def _unpack_payload(name: str, payload: bytes) -> dict[str, Any]:
    """The fields of a prepacked payload (to re-encode it through pymavlink, e.g. signed)."""
    cls = getattr(mavlink, f"MAVLink_{name}_message")
    values = cls.unpacker.unpack(payload)
    return dict(zip(cls.ordered_fieldnames, values))


class Codec:
    """Encoder and parser for one MAVLink endpoint.

    Args:
        sysid, compid: this endpoint's ids.
        signing_key: a 32-byte secret; when set, every packet sent is signed and incoming packets
            that are unsigned, badly signed or replayed are dropped.
        link_id: the signing link id.
        initial_timestamp: the first signing timestamp (10 us units since 2015-01-01); a
            vehicle persists it so timestamps never go back.
    """

    def __init__(
        self,
        sysid: int,
        compid: int = 1,
        signing_key: bytes | None = None,
        link_id: int = 0,
        initial_timestamp: int | None = None,
    ) -> None:
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.sysid = sysid
        self.compid = compid
        self.rejected = 0
        """Packets dropped: bad CRC, unknown id, failed signature."""
        self.link_id = link_id
        if signing_key is not None:
            self.enable_signing(signing_key, initial_timestamp)

    @property
    def signing(self) -> bool:
        return self.mav.signing.secret_key is not None

    def enable_signing(self, key: bytes, initial_timestamp: int | None = None) -> None:
        """Sign from now on with ``key``; drop unsigned, badly signed and replayed packets."""
        if len(key) != 32:
            raise ValueError("a MAVLink 2 signing key has 32 bytes")
        s = self.mav.signing
        s.secret_key = bytes(key)
        s.sign_outgoing = True
        s.link_id = self.link_id
        s.allow_unsigned_callback = None
        if initial_timestamp is not None:
            s.timestamp = max(int(initial_timestamp), s.timestamp)

    def disable_signing(self) -> None:
        s = self.mav.signing
        s.secret_key = None
        s.sign_outgoing = False

    def encode(self, spec: MessageSpec) -> bytes:
        """Pack one message (assigns the sequence number; signs when signing is on).

        Unsigned MAVLink 2 frames are packed directly with :mod:`struct` (the same bytes as
        pymavlink's ``pack``, tested); signed ones through pymavlink.
        """
        name, fields = spec
        if self.mav.signing.sign_outgoing or _mcrf4xx is None:
            if "__payload__" in fields:
                fields = _unpack_payload(name, fields["__payload__"])
            return self._encode_pymavlink(name, fields)
        info = _FAST.get(name) or _fast_info(name)
        msgid, crc_extra, packer, order, scalar_names = info
        prepacked = fields.get("__payload__")
        if prepacked is not None:  # a payload already packed in wire order (the fleet's bulk path)
            return self._frame(msgid, crc_extra, prepacked.rstrip(b"\x00") or b"\x00")
        if scalar_names is not None:
            try:
                vals: list[Any] = [fields[n] for n in scalar_names]
            except KeyError:  # an extension field left out: defaults below
                vals = [fields.get(n, d) for n, _, d in order]
        else:
            vals = []
            for fname, alen, default in order:
                v = fields.get(fname, default)
                if alen and not isinstance(v, (bytes, str)):
                    v = list(v or ())
                    vals.extend(v + [0] * (alen - len(v)))
                else:
                    vals.append(v.encode() if isinstance(v, str) else v)
        try:
            payload = packer.pack(*vals).rstrip(b"\x00") or b"\x00"
        except struct.error:
            return self._encode_pymavlink(name, fields)
        return self._frame(msgid, crc_extra, payload)

    def _frame(self, msgid: int, crc_extra: int, payload: bytes) -> bytes:
        """Header, payload and CRC of one unsigned MAVLink 2 frame; advances the sequence."""
        mav = self.mav
        seq = mav.seq
        mav.seq = (seq + 1) % 256
        header = _HEADER.pack(mavlink.PROTOCOL_MARKER_V2, len(payload), 0, 0, seq, mav.srcSystem, mav.srcComponent,
                              msgid & 0xFFFF, msgid >> 16)
        body = header[1:] + payload
        assert _mcrf4xx is not None  # the callers fall back to pymavlink without it
        crc = _mcrf4xx(body + bytes((crc_extra,)), 0xFFFF)
        return header + payload + _CRC.pack(crc)

    def _encode_pymavlink(self, name: str, fields: dict[str, Any]) -> bytes:
        mav = self.mav
        frame = bytes(getattr(mav, f"{name}_encode")(**fields).pack(mav))
        # pack() does not advance the sequence (MAVLink.send does); this is the one place that does
        mav.seq = (mav.seq + 1) % 256
        return frame

    def reset_parser(self) -> None:
        """Forget a partial frame (a UDP datagram is parsed on its own: a truncated one must not
        swallow the start of the next)."""
        m = self.mav
        m.buf = bytearray()
        m.buf_index = 0
        m.expected_length = mavlink.HEADER_LEN_V1 + 2
        m.have_prefix_error = False

    def decode(self, data: bytes, datagram: bool = False) -> list[Any]:
        """Parse received bytes into messages; garbage, bad CRCs and bad signatures are dropped.

        Args:
            data: the bytes received.
            datagram: the bytes are one UDP datagram (no frame continues across datagrams).
        """
        out: list[Any] = []
        frames = None
        if datagram:
            self.reset_parser()
            frames = whole_v2_frames(data)  # the usual datagram: whole frames end to end
        if frames is not None:
            msgs, _, bad = decode_frames(self.mav, frames)
            self.rejected += bad
        else:
            try:
                msgs = self.mav.parse_buffer(data) or []
            except Exception:  # noqa: BLE001 - pymavlink raises on some malformed input
                self.rejected += 1
                return out
        for m in msgs:
            kind = m.get_type()
            if kind == "BAD_DATA" or kind.startswith("UNKNOWN_"):  # unknown ids: no CRC or signature check
                self.rejected += 1
                continue
            out.append(m)
        return out
