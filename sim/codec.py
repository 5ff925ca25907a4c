"""The simulator's MAVLink codec: pymavlink used only to pack and parse bytes (sans-IO).

Messages are data: a spec is ``(name, fields)`` with the lower-case pymavlink message name, e.g.
``("heartbeat", {"type": 2, ...})``. Each vehicle owns one :class:`Codec`, the only place its
messages are encoded, so sequence numbers and signing timestamps stay monotonic.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

_mcrf4xx: Callable[..., int] | None
try:  # the C CRC pymavlink itself uses when present
    from fastcrc.crc16 import mcrf4xx as _mcrf4xx
except ImportError:  # pragma: no cover
    _mcrf4xx = None

__all__ = ("Codec", "MessageSpec", "mavlink")

MessageSpec = tuple[str, dict[str, Any]]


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
        mav.total_packets_sent += 1
        header = _HEADER.pack(mavlink.PROTOCOL_MARKER_V2, len(payload), 0, 0, seq, mav.srcSystem, mav.srcComponent,
                              msgid & 0xFFFF, msgid >> 16)
        body = header[1:] + payload
        assert _mcrf4xx is not None  # the callers fall back to pymavlink without it
        crc = _mcrf4xx(body + bytes((crc_extra,)), 0xFFFF)
        frame = header + payload + _CRC.pack(crc)
        mav.total_bytes_sent += len(frame)
        return frame

    def _encode_pymavlink(self, name: str, fields: dict[str, Any]) -> bytes:
        mav = self.mav
        frame = bytes(getattr(mav, f"{name}_encode")(**fields).pack(mav))
        # pack() does not advance the sequence (MAVLink.send does); this is the one place that does
        mav.seq = (mav.seq + 1) % 256
        mav.total_packets_sent += 1
        mav.total_bytes_sent += len(frame)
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
        if datagram:
            self.reset_parser()
        try:
            msgs = self.mav.parse_buffer(data) or ()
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
