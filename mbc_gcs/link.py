"""MAVLink links of the ground station: asyncio endpoints around a sans-IO codec.

URLs:

- ``udpin://HOST:PORT``: listen on HOST:PORT; answer each vehicle at the address it was last
  heard from (several vehicles may share the socket; they are told apart by sysid).
- ``udpout://HOST:PORT``: send to HOST:PORT from an ephemeral port.
- ``udp://HOST:PORT``: ``udpout`` when a host is given, ``udpin`` for ``udp://:PORT`` or
  ``udp://0.0.0.0:PORT`` (MAVSDK's convention).
- ``tcp://HOST:PORT``: connect to a TCP server (ArduPilot SITL serves 5760 + 10 i).

:class:`MavCodec` is the one place the ground station encodes messages (sequence numbers,
signing); :class:`Link` carries bytes and hands decoded messages to a callback. Every packet,
both ways, can go to a :class:`~mbc_gcs.tlog.TlogWriter`.
"""

from __future__ import annotations

import asyncio
import logging
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, Callable
from urllib.parse import urlsplit

from pymavlink.dialects.v20 import common as mavlink

from sim.udp import UdpSocket  # transport only: the simulator's vehicles use the same endpoint

from .setpoints import MessageSpec
from .tlog import TlogWriter

__all__ = ("Link", "LinkError", "MavCodec", "TcpLink", "UdpLink", "create_link", "frame_size", "parse_url", "split_frames")

log = logging.getLogger("mbc_gcs").getChild("link")

OnMessage = Callable[[Any, float], None]
"""Called with each decoded message and its receive time (monotonic seconds)."""


class LinkError(Exception):
    """A link URL that cannot be used, or a socket that cannot be opened."""


class MavCodec:
    """The ground station's MAVLink encoder and parser (pymavlink as a codec only).

    Args:
        sysid, compid: the ground station's ids (255 is ArduPilot's SYSID_MYGCS default).
        signing_key: a 32-byte key: sign everything sent, drop what arrives unsigned or badly
            signed from the vehicles.
    """

    def __init__(self, sysid: int = 255, compid: int = 190, signing_key: bytes | None = None) -> None:
        self._mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self._mav.robust_parsing = True
        self.sysid = sysid
        self.compid = compid
        self.bad_packets = 0
        if signing_key is not None:
            if len(signing_key) != 32:
                raise ValueError("a MAVLink 2 signing key has 32 bytes")
            sig = self._mav.signing
            sig.secret_key = signing_key
            sig.sign_outgoing = True
            sig.allow_unsigned_callback = None
            sig.timestamp = int((time.time() - 1420070400) * 1e5)

    def pack(self, spec: MessageSpec) -> bytes:
        """Encode one message; the sequence number advances by one."""
        name, fields = spec
        frame = bytes(getattr(self._mav, f"{name}_encode")(**fields).pack(self._mav))
        self._mav.seq = (self._mav.seq + 1) % 256
        return frame

    def parse(self, data: bytes) -> list[tuple[Any, bytes]]:
        """Decode bytes into (message, raw frame) pairs; garbage and bad frames are counted."""
        out: list[tuple[Any, bytes]] = []
        try:
            msgs = self._mav.parse_buffer(data) or ()
        except Exception:  # noqa: BLE001 - pymavlink raises on some malformed input
            self.bad_packets += 1
            return out
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                self.bad_packets += 1
                continue
            out.append((m, bytes(m.get_msgbuf())))
        return out

    def reset(self) -> None:
        """Drop a partial frame (each UDP datagram is parsed on its own)."""
        m = self._mav
        m.buf = bytearray()
        m.buf_index = 0
        m.expected_length = mavlink.HEADER_LEN_V1 + 2
        m.have_prefix_error = False


@dataclass(frozen=True)
class Endpoint:
    """A parsed link URL."""

    scheme: str
    """'udpin', 'udpout' or 'tcp'."""
    host: str
    port: int


def parse_url(url: str) -> Endpoint:
    """Parse a link URL.

    Raises:
        LinkError: with what is wrong.
    """
    parts = urlsplit(url)
    scheme = parts.scheme.lower()
    if scheme not in ("udp", "udpin", "udpout", "tcp"):
        raise LinkError(f"{url}: unsupported scheme {parts.scheme!r} (use udp://, udpin://, udpout:// or tcp://)")
    try:
        port = parts.port
    except ValueError:
        raise LinkError(f"{url}: bad port") from None
    if port is None:
        raise LinkError(f"{url}: no port")
    host = parts.hostname or ""
    if scheme == "udp":
        scheme = "udpin" if host in ("", "0.0.0.0") else "udpout"
    if scheme in ("udpout", "tcp") and not host:
        raise LinkError(f"{url}: a host is needed to send to")
    return Endpoint(scheme, host or "0.0.0.0", port)


MAVLINK_V1, MAVLINK_V2 = 0xFE, 0xFD
"""The start-of-frame bytes of MAVLink 1 and 2."""


def frame_size(data: bytes, i: int) -> int:
    """Length of the MAVLink frame starting at ``data[i]``, from its header alone (MAVLink 2:
    header, payload, CRC and the signature when flagged; MAVLink 1: header, payload, CRC); 0 when
    ``data[i]`` is no frame start or the header is cut."""
    b = data[i]
    if b == MAVLINK_V2 and i + 3 <= len(data):
        return 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
    if b == MAVLINK_V1 and i + 2 <= len(data):
        return 8 + data[i + 1]
    return 0


def split_frames(data: bytes) -> list[bytes]:
    """MAVLink frames in ``data`` by their headers alone (no decoding, no CRC check): for logging
    traffic that is only passed through. Bytes that are not a frame start are skipped."""
    out = []
    i, n = 0, len(data)
    while i < n:
        size = frame_size(data, i)
        if not size:
            i += 1
            continue
        if i + size > n:
            break
        out.append(data[i : i + size])
        i += size
    return out


class Link(ABC):
    """A MAVLink connection: open it, send specs, receive messages through ``on_message``."""

    def __init__(self, url: str, codec: MavCodec, on_message: OnMessage, tlog: TlogWriter | None = None) -> None:
        self.url = url
        self.codec = codec
        self.on_message = on_message
        self.tlog = tlog
        self.rx_packets = 0
        self.tx_packets = 0
        self.last_rx: float | None = None
        """Monotonic time of the last message received."""
        self.on_raw: Callable[[bytes], None] | None = None
        """Called with every chunk of bytes received, before parsing (a relay forwards them)."""
        self.decode = True
        """False: received bytes are only logged, frame by frame, not decoded (a relay)."""

    @abstractmethod
    async def open(self) -> None:
        """Bind or connect."""

    @abstractmethod
    async def close(self) -> None:
        """Close the socket."""

    @abstractmethod
    def _write(self, data: bytes, sysid: int | None) -> None: ...

    def send(self, spec: MessageSpec, sysid: int | None = None) -> bytes:
        """Encode and send one message (to the vehicle ``sysid``, or to every peer)."""
        data = self.codec.pack(spec)
        self._write(data, sysid)
        self.tx_packets += 1
        if self.tlog is not None:
            self.tlog.write(data, outgoing=True)
        return data

    def send_raw(self, data: bytes) -> None:
        """Send bytes that are already MAVLink packets (a replay) to every peer, unlogged."""
        self._write(data, None)
        self.tx_packets += 1

    def _deliver(self, data: bytes, datagram: bool, peer: Any = None) -> list[int]:
        now = time.monotonic()
        if self.on_raw is not None:
            self.on_raw(data)
        if not self.decode:
            frames = split_frames(data)
            self.rx_packets += len(frames)
            self.last_rx = now
            if self.tlog is not None:
                for raw in frames:
                    self.tlog.write(raw, outgoing=False)
            return []
        if datagram:
            self.codec.reset()
        sysids = []
        for msg, raw in self.codec.parse(data):
            self.rx_packets += 1
            self.last_rx = now
            if self.tlog is not None:
                self.tlog.write(raw, outgoing=False)
            sysids.append(msg.get_srcSystem())
            try:
                self.on_message(msg, now)
            except Exception:  # a consumer bug must not kill the link
                log.exception("%s: handler failed on %s", self.url, msg.get_type())
        return sysids

    async def __aenter__(self) -> Link:
        await self.open()
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.close()


class UdpLink(Link):
    """``udpin`` / ``udpout`` endpoints (see the module docstring)."""

    def __init__(self, url: str, codec: MavCodec, on_message: OnMessage, tlog: TlogWriter | None = None) -> None:
        super().__init__(url, codec, on_message, tlog)
        self.endpoint = parse_url(url)
        self._udp: UdpSocket | None = None
        self._by_sysid: dict[int, tuple[str, int]] = {}
        self._peers: dict[tuple[str, int], None] = {}
        self.local_port: int | None = None

    async def open(self) -> None:
        ep = self.endpoint
        udp = UdpSocket(self._received)
        try:
            if ep.scheme == "udpin":
                self.local_port = udp.open(ep.host, ep.port)
            else:
                self.local_port = udp.open("127.0.0.1" if ep.host.startswith("127.") else "0.0.0.0", 0)
                self._peers[(ep.host, ep.port)] = None
        except OSError as e:
            raise LinkError(f"{self.url}: {e.strerror or e}") from None
        self._udp = udp

    async def close(self) -> None:
        if self._udp is not None:
            self._udp.close()
            self._udp = None

    def _received(self, data: bytes, addr: tuple[str, int]) -> None:
        if self.endpoint.scheme == "udpin":
            self._peers.setdefault(addr, None)
        for sysid in self._deliver(data, datagram=True):
            self._by_sysid[sysid] = addr

    def _write(self, data: bytes, sysid: int | None) -> None:
        if self._udp is None:
            raise LinkError(f"{self.url}: not open")
        if sysid is not None and sysid in self._by_sysid:
            self._udp.sendto(data, self._by_sysid[sysid])
            return
        for addr in self._peers:
            self._udp.sendto(data, addr)


class TcpLink(Link):
    """A TCP client (``tcp://HOST:PORT``)."""

    def __init__(self, url: str, codec: MavCodec, on_message: OnMessage, tlog: TlogWriter | None = None) -> None:
        super().__init__(url, codec, on_message, tlog)
        self.endpoint = parse_url(url)
        self._writer: asyncio.StreamWriter | None = None
        self._task: asyncio.Task[None] | None = None

    async def open(self) -> None:
        ep = self.endpoint
        try:
            reader, writer = await asyncio.open_connection(ep.host, ep.port)
        except OSError as e:
            raise LinkError(f"{self.url}: {e.strerror or e}") from None
        self._writer = writer
        self._task = asyncio.create_task(self._read(reader), name=f"link-{self.url}")

    async def _read(self, reader: asyncio.StreamReader) -> None:
        try:
            while True:
                data = await reader.read(65536)
                if not data:
                    log.warning("%s: connection closed by the peer", self.url)
                    return
                self._deliver(data, datagram=False)
        except (ConnectionError, OSError) as e:
            log.warning("%s: %s", self.url, e)

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
            self._task = None
        if self._writer is not None:
            self._writer.close()
            try:
                await self._writer.wait_closed()
            except (ConnectionError, OSError):
                pass
            self._writer = None

    def _write(self, data: bytes, sysid: int | None) -> None:
        if self._writer is None or self._writer.is_closing():
            raise LinkError(f"{self.url}: not connected")
        self._writer.write(data)


def create_link(url: str, codec: MavCodec, on_message: OnMessage, tlog: TlogWriter | None = None) -> Link:
    """The link for a URL (not opened yet).

    Raises:
        LinkError: the URL is not usable.
    """
    ep = parse_url(url)
    if ep.scheme == "tcp":
        return TcpLink(url, codec, on_message, tlog)
    return UdpLink(url, codec, on_message, tlog)
