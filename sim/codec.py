"""The simulator's MAVLink codec: pymavlink used only to pack and parse bytes (sans-IO).

Messages are data: a spec is ``(name, fields)`` with the lower-case pymavlink message name, e.g.
``("heartbeat", {"type": 2, ...})``. Each vehicle owns one :class:`Codec`, the only place its
messages are encoded, so sequence numbers and signing timestamps stay monotonic.
"""

from __future__ import annotations

from typing import Any

from pymavlink.dialects.v20 import common as mavlink

__all__ = ("Codec", "MessageSpec", "mavlink")

MessageSpec = tuple[str, dict[str, Any]]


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
        if signing_key is not None:
            if len(signing_key) != 32:
                raise ValueError("a MAVLink 2 signing key has 32 bytes")
            s = self.mav.signing
            s.secret_key = signing_key
            s.sign_outgoing = True
            s.link_id = link_id
            s.allow_unsigned_callback = None
            if initial_timestamp is not None:
                s.timestamp = initial_timestamp

    def encode(self, spec: MessageSpec) -> bytes:
        """Pack one message (assigns the sequence number; signs when signing is on)."""
        name, fields = spec
        msg = getattr(self.mav, f"{name}_encode")(**fields)
        return bytes(msg.pack(self.mav))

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
        out = []
        if datagram:
            self.reset_parser()
        try:
            msgs = self.mav.parse_buffer(data) or ()
        except Exception:  # noqa: BLE001 - pymavlink raises on some malformed input
            self.rejected += 1
            return out
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                self.rejected += 1
                continue
            out.append(m)
        return out
