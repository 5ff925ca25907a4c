"""MAVLink links of the ground station: asyncio endpoints around a sans-IO codec.

URLs:

- ``udpin://HOST:PORT``: listen on HOST:PORT. With :class:`~mbc_gcs.ingest.Bindings` (the
  flight, the operator commands) each vehicle is answered at the address it was proven at (its
  autopilot's heartbeat), several vehicles may share the socket (told apart by sysid), and a
  sender that never proved to be a vehicle gets nothing. Without (a watcher's port), whoever
  sends is a peer.
- ``udpout://HOST:PORT``: send to HOST:PORT from an ephemeral port; only datagrams from there
  are taken (anyone else writing to the ephemeral port is dropped).
- ``udp://HOST:PORT``: ``udpout`` when a host is given, ``udpin`` for ``udp://:PORT`` or
  ``udp://0.0.0.0:PORT`` (MAVSDK's convention).
- ``tcp://HOST:PORT``: connect to a TCP server (ArduPilot SITL serves 5760 + 10 i).

:class:`MavCodec` is the one place the ground station encodes messages (sequence numbers,
signing); :class:`Link` carries bytes and hands decoded messages to a callback. Every packet,
both ways, can go to a :class:`~mbc_gcs.tlog.TlogWriter`.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import logging
import re
import socket
import struct
import time
from abc import ABC, abstractmethod
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlsplit

from pymavlink.dialects.v20 import common as mavlink

from sim.codec import MAVLINK_V2, decode_frames, frame_size
from sim.codec import whole_v2_frames as _whole_v2_frames  # framing, shared with the simulator's vehicles
from sim.udp import UdpSocket  # transport only: the simulator's vehicles use the same endpoint

from .ingest import Bindings
from .setpoints import MessageSpec
from .tlog import TlogWriter

__all__ = ("Link", "LinkError", "MavCodec", "TcpLink", "UdpLink", "create_link", "frame_size", "parse_url", "split_frames")

log = logging.getLogger("mbc_gcs").getChild("link")

GCS_COMPID: int = mavlink.MAV_COMP_ID_MISSIONPLANNER
"""The component id a ground station speaks as (190)."""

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

    def __init__(self, sysid: int = 255, compid: int = GCS_COMPID, signing_key: bytes | None = None) -> None:
        self._mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self._mav.robust_parsing = True
        self.sysid = sysid
        self.compid = compid
        self._key = signing_key
        self.bad_packets = 0
        self.unknown_ids: dict[int, int] = {}
        """Frames with message ids the common dialect does not define, by id (dropped)."""
        if signing_key is not None:
            if len(signing_key) != 32:
                raise ValueError("a MAVLink 2 signing key has 32 bytes")
            sig = self._mav.signing
            sig.secret_key = signing_key
            sig.sign_outgoing = True
            sig.allow_unsigned_callback = None
            sig.timestamp = int((time.time() - 1420070400) * 1e5)

    def parser(self) -> MavCodec:
        """A codec of the same ids and key with its own parse state: each link parses with its
        own, so a partial frame on a stream (TCP, serial) survives another link's datagrams."""
        return MavCodec(self.sysid, self.compid, self._key)

    def pack(self, spec: MessageSpec) -> bytes:
        """Encode one message; the sequence number advances by one."""
        name, fields = spec
        frame = bytes(getattr(self._mav, f"{name}_encode")(**fields).pack(self._mav))
        self._mav.seq = (self._mav.seq + 1) % 256
        return frame

    def parse(self, data: bytes) -> list[tuple[Any, bytes]]:
        """Decode bytes into (message, raw frame) pairs; garbage and bad frames are counted.

        Bytes that are whole MAVLink 2 frames end to end, with nothing pending (a UDP datagram,
        the usual case: PX4 and the simulator pack several frames into one) go frame by frame to
        pymavlink's ``decode``: the same checks (CRC, signature) and the same messages as its
        parser, without its byte-by-byte framing (a quarter of the parsing time); anything else
        (garbage, a cut frame, MAVLink 1, a stream's partial frame) through ``parse_buffer``."""
        out: list[tuple[Any, bytes]] = []
        mav = self._mav
        frames = _whole_v2_frames(data) if len(mav.buf) == mav.buf_index else None
        if frames is not None:
            msgs, kept, bad = decode_frames(mav, frames)
            self.bad_packets += bad
            raws: list[bytes] | None = kept
        else:
            raws = None
            try:
                msgs = mav.parse_buffer(data) or []
            except Exception:  # noqa: BLE001 - pymavlink raises on some malformed input
                self.bad_packets += 1
                return out
        for k, m in enumerate(msgs):
            kind = m.get_type()
            if kind == "BAD_DATA":
                self.bad_packets += 1
                continue
            if kind.startswith("UNKNOWN_"):
                # an id the dialect does not define (another dialect's message, or garbage): pymavlink
                # has no CRC extra for it, so neither its CRC nor (with signing on) its signature was
                # checked; it is never a message to us
                self.unknown_ids[m.get_msgId()] = self.unknown_ids.get(m.get_msgId(), 0) + 1
                continue
            out.append((m, raws[k] if raws is not None else bytes(m.get_msgbuf())))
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
    """'udpin', 'udpout', 'tcp' or 'serial'."""
    host: str
    """The host, or the serial device's path."""
    port: int
    """The port, or the serial line's baud rate."""


DEFAULT_BAUD = 57600
"""A serial link's baud rate when the URL gives none (SiK telemetry radios' default)."""

BAUD_RATES = (1200, 2400, 4800, 9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 921600, 1000000,
              1500000, 2000000, 3000000)


def parse_url(url: str) -> Endpoint:
    """Parse a link URL: ``udp://``, ``udpin://``, ``udpout://``, ``tcp://HOST:PORT`` or
    ``serial:///dev/ttyUSB0[:BAUD]`` (MAVSDK's form; baud 57600 when not given).

    Raises:
        LinkError: with what is wrong.
    """
    if not isinstance(url, str) or not url.strip():
        raise LinkError("empty link url")
    parts = urlsplit(url)
    scheme = parts.scheme.lower()
    if scheme == "serial":
        return _parse_serial(url, parts.netloc + parts.path)
    if scheme not in ("udp", "udpin", "udpout", "tcp"):
        raise LinkError(f"{url}: unsupported scheme {parts.scheme!r} (use udp://, udpin://, udpout://, tcp:// or serial://)")
    if parts.path not in ("", "/") or parts.query or parts.fragment:
        raise LinkError(f"{url}: unexpected text after the port ({parts.path}{parts.query}{parts.fragment})")
    try:
        port = parts.port
    except ValueError:
        raise LinkError(f"{url}: bad port (a number 1-65535)") from None
    if port is None:
        raise LinkError(f"{url}: no port")
    host = parts.hostname or ""
    if scheme == "udp":
        scheme = "udpin" if host in ("", "0.0.0.0") else "udpout"
    if scheme in ("udpout", "tcp") and not host:
        raise LinkError(f"{url}: a host is needed to send to")
    if port == 0 and scheme != "udpin":
        raise LinkError(f"{url}: port 0 can only be listened on")
    return Endpoint(scheme, host or "0.0.0.0", port)


def _parse_serial(url: str, rest: str) -> Endpoint:
    device, baud = rest, DEFAULT_BAUD
    head, sep, tail = rest.rpartition(":")
    if sep and tail.isdigit():
        device, baud = head, int(tail)
    elif sep and tail and not head.upper().startswith("COM") and "/" not in tail:
        raise LinkError(f"{url}: bad baud rate {tail!r}")
    if not device:
        raise LinkError(f"{url}: no serial device (serial:///dev/ttyUSB0:57600)")
    if not (device.startswith("/") or device.upper().startswith("COM")):
        raise LinkError(f"{url}: the serial device is a path, /dev/ttyUSB0 or /dev/serial/by-id/... (or COMn)")
    if baud not in BAUD_RATES:
        raise LinkError(f"{url}: baud rate {baud} is not a standard one ({', '.join(map(str, BAUD_RATES[:9]))}, ...)")
    return Endpoint("serial", device, baud)


def _target_offsets() -> dict[int, int]:
    """Where target_system sits in each message's payload [byte], from pymavlink's wire format."""
    out = {}
    for mid, cls in mavlink.mavlink_map.items():
        names = cls.ordered_fieldnames
        if "target_system" not in names:
            continue
        tokens = re.findall(r"(\d*)([a-zA-Z?])", cls.unpacker.format.lstrip("<"))
        if len(tokens) != len(names):
            continue
        out[mid] = struct.calcsize("<" + "".join(n + c for n, c in tokens[: names.index("target_system")]))
    return out


_TARGET_AT = _target_offsets()


def frame_header(frame: bytes) -> tuple[int, int, int | None]:
    """A frame's (source system, message id, target system) from its bytes alone, without decoding
    or checking it; target None for messages to nobody in particular (HEARTBEAT), 0 when the
    sender addressed every system (or MAVLink 2 cut the zero off the payload's end)."""
    if frame[0] == MAVLINK_V2:
        src, mid, start = frame[5], frame[7] | frame[8] << 8 | frame[9] << 16, 10
    else:
        src, mid, start = frame[3], frame[5], 6
    at = _TARGET_AT.get(mid)
    if at is None:
        return src, mid, None
    return src, mid, frame[start + at] if at < frame[1] else 0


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

    def __init__(self, url: str, codec: MavCodec, on_message: OnMessage, tlog: TlogWriter | None = None,
                 bindings: Bindings | None = None) -> None:
        self.url = url
        self.codec = codec
        """Encodes what the link sends (shared by the flight's links: one sequence, one signing stream)."""
        self.parser = codec.parser()
        """Parses what the link receives (its own state; ``bad_packets`` and ``unknown_ids`` counted here)."""
        self.on_message = on_message
        self.tlog = tlog
        self.bindings = bindings
        """Sticky routing: a frame is taken only from the place its system id is bound to."""
        self.screen: Callable[[Any, float], str | None] | None = None
        """A content check after the bindings (None: accept); returns a reason to reject."""
        self.on_reject: Callable[[Any, bytes, str], None] | None = None
        """Called with each rejected frame (message, raw bytes, reason)."""
        self.rejected = 0
        self.dropped = 0
        """Frames not sent because the peer could not take them."""
        self._failed_kinds: set[str] = set()
        self.rx_packets = 0
        self.tx_packets = 0
        self.tx_bytes: Counter[str] = Counter()
        """Bytes sent, by message name (``raw``: bytes passed through :meth:`send_raw`): what the
        link put on the air once, however many peers it went to."""
        self.last_rx: float | None = None
        """Monotonic time of the last message received."""
        self.on_raw: Callable[[bytes], None] | None = None
        """Called with every chunk of bytes received from a trusted peer, before it is decoded (a
        relay forwards them)."""
        self.decode = True
        """False: received bytes are only logged, frame by frame, not decoded (a relay)."""
        self.wants: Callable[[bytes], bool] | None = None
        """Datagram links: only frames this accepts (from their bytes, :func:`frame_header`) are
        decoded; the rest are skipped unread (a relay reads what concerns it and passes the rest
        on through :attr:`on_raw`). None: every frame is decoded."""
        self.on_raw_admitted: Callable[[bytes], None] | None = None
        """Called with every frame that passed the bindings and the screen (forwarding)."""

    @abstractmethod
    async def open(self) -> None:
        """Bind or connect."""

    @abstractmethod
    async def close(self) -> None:
        """Close the socket."""

    @abstractmethod
    def _write(self, data: bytes, sysid: int | None) -> None: ...

    @abstractmethod
    def describe(self) -> str:
        """What the link listens on or sends to, for the operator (after :meth:`open`)."""

    @contextlib.contextmanager
    def batch(self) -> Iterator[None]:
        """Send what is sent inside as few packets as it takes (a UDP link packs the frames for
        one peer into datagrams of up to :data:`DATAGRAM_MAX` bytes); others send at once."""
        yield

    def send(self, spec: MessageSpec, sysid: int | None = None) -> bytes:
        """Encode and send one message (to the vehicle ``sysid``, or to every peer)."""
        data = self.codec.pack(spec)
        self._write(data, sysid)
        self.tx_packets += 1
        self.tx_bytes[spec[0]] += len(data)
        if self.tlog is not None:
            self.tlog.write(data, outgoing=True)
        return data

    def send_raw(self, data: bytes, sysid: int | None = None, log_it: bool = False) -> None:
        """Send bytes that are already MAVLink packets (a replay, a watcher's frames) to the
        vehicle ``sysid`` or every peer; in the tlog only with ``log_it``."""
        self._write(data, sysid)
        self.tx_packets += 1
        self.tx_bytes["raw"] += len(data)
        if log_it and self.tlog is not None:
            self.tlog.write(data, outgoing=True)

    def _deliver(self, data: bytes, datagram: bool, peer: Any = None) -> None:
        now = time.monotonic()
        trusted = self._trusted(peer)
        if trusted and self.on_raw is not None:
            self.on_raw(data)
        if not self.decode:
            if not trusted:  # passed through undecoded (a relay): a stranger's bytes go nowhere
                self.rejected += 1
                return
            frames = split_frames(data)
            self.rx_packets += len(frames)
            self.last_rx = now
            if self.tlog is not None:
                for raw in frames:
                    self.tlog.write(raw, outgoing=False)
            return
        if datagram:
            self.parser.reset()
            if self.wants is not None and trusted:
                data = b"".join(f for f in split_frames(data) if self.wants(f))
        where = (self.url, peer)
        tlog = self.tlog
        bindings, screen = self.bindings, self.screen
        for msg, raw in self.parser.parse(data):
            self.rx_packets += 1
            try:
                if not trusted:
                    reason: str | None = "wrong_address"
                else:
                    reason = bindings.admit(msg, where, now) if bindings is not None else None
                    if reason is None and screen is not None:
                        reason = screen(msg, now)
                if reason is not None:
                    self.rejected += 1
                    if self.on_reject is not None:
                        self.on_reject(msg, raw, reason)
                    continue
                self.last_rx = now
                if tlog is not None:
                    tlog.write(raw, outgoing=False, flush=False)  # flushed once for the whole chunk
                if self.on_raw_admitted is not None:
                    self.on_raw_admitted(raw)
                self.on_message(msg, now)
            except Exception:  # a consumer bug must not kill the link: logged once per kind
                kind = msg.get_type()
                if kind not in self._failed_kinds:
                    self._failed_kinds.add(kind)
                    log.exception("%s: handler failed on %s (further failures on it are not logged)", self.url, kind)
        if tlog is not None:
            tlog.flush()

    def _trusted(self, peer: Any) -> bool:
        """Whether bytes from ``peer`` may come from a vehicle at all (a udpout link: only its remote)."""
        return True

    async def __aenter__(self) -> Link:
        await self.open()
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.close()


class UdpLink(Link):
    """``udpin`` / ``udpout`` endpoints (see the module docstring)."""

    def __init__(self, url: str, codec: MavCodec, on_message: OnMessage, tlog: TlogWriter | None = None,
                 bindings: Bindings | None = None) -> None:
        super().__init__(url, codec, on_message, tlog, bindings)
        self.endpoint = parse_url(url)
        self._udp: UdpSocket | None = None
        self._peers: dict[tuple[str, int], None] = {}
        """udpout: the remote; udpin without bindings: every sender."""
        self.local_port: int | None = None
        self._remote: tuple[str, int] | None = None
        """udpout: the resolved address sent to; only datagrams from there are taken."""
        self._held: dict[tuple[str, int], list[bytes]] | None = None
        self.read_batch = 16
        """Datagrams read per wake-up (:class:`sim.udp.UdpSocket`): a link many vehicles share
        reads as many as their links would each."""

    @contextlib.contextmanager
    def batch(self) -> Iterator[None]:
        if self._held is not None:  # already batching
            yield
            return
        self._held = {}
        try:
            yield
        finally:
            held, self._held = self._held, None
            for addr, parts in held.items():
                out = b""
                for p in parts:
                    if out and len(out) + len(p) > DATAGRAM_MAX:
                        self._sendto(out, addr)
                        out = b""
                    out += p
                if out:
                    self._sendto(out, addr)

    def _sendto(self, data: bytes, addr: tuple[str, int]) -> None:
        if self._udp is not None:
            self._udp.sendto(data, addr)

    async def open(self) -> None:
        ep = self.endpoint
        udp = UdpSocket(self._received, batch=self.read_batch)
        try:
            if ep.scheme == "udpin":
                self.local_port = udp.open(ep.host, ep.port)
            else:
                self.local_port = udp.open("127.0.0.1" if ep.host.startswith("127.") else "0.0.0.0", 0)
                self._remote = (socket.gethostbyname(ep.host), ep.port)
                self._peers[self._remote] = None
        except OSError as e:
            udp.close()
            raise LinkError(f"{self.url}: {e.strerror or e}{_hint(e, ep)}") from None
        self._udp = udp

    def describe(self) -> str:
        ep = self.endpoint
        if ep.scheme == "udpin":
            return f"listens on UDP {ep.host}:{self.local_port}; answers the vehicles heard there"
        return f"sends to UDP {ep.host}:{ep.port} from local port {self.local_port}"

    async def close(self) -> None:
        if self._udp is not None:
            self._udp.close()
            self._udp = None

    def _received(self, data: bytes, addr: tuple[str, int]) -> None:
        if self.endpoint.scheme == "udpin" and self.bindings is None:
            self._peers.setdefault(addr, None)
        self._deliver(data, datagram=True, peer=addr)

    def _trusted(self, peer: Any) -> bool:
        return self._remote is None or tuple(peer) == self._remote

    def _destinations(self, sysid: int | None) -> list[tuple[str, int]]:
        if self.endpoint.scheme == "udpout" or self.bindings is None:
            return list(self._peers)
        # udpin with bindings: only where vehicles proved themselves, on this link
        if sysid is not None:
            w = self.bindings.where(sysid)
            if isinstance(w, tuple) and w[0] == self.url:
                return [w[1]]
        return [w[1] for w in self.bindings.places() if isinstance(w, tuple) and w[0] == self.url]

    def _write(self, data: bytes, sysid: int | None) -> None:
        if self._udp is None:
            raise LinkError(f"{self.url}: not open")
        held = self._held
        for addr in self._destinations(sysid):
            if held is not None:
                held.setdefault(addr, []).append(data)
            else:
                self._udp.sendto(data, addr)


DATAGRAM_MAX = 1400
"""Largest datagram a batch packs [bytes]: below the usual 1500-byte MTU, so nothing fragments."""

TCP_MAX_BUFFER = 1 << 20
"""Bytes queued for a TCP peer beyond which frames are dropped (a peer that stopped reading)."""


class TcpLink(Link):
    """A TCP client (``tcp://HOST:PORT``)."""

    def __init__(self, url: str, codec: MavCodec, on_message: OnMessage, tlog: TlogWriter | None = None,
                 bindings: Bindings | None = None) -> None:
        super().__init__(url, codec, on_message, tlog, bindings)
        self.endpoint = parse_url(url)
        self._writer: asyncio.StreamWriter | None = None
        self._task: asyncio.Task[None] | None = None

    async def open(self) -> None:
        ep = self.endpoint
        try:
            reader, writer = await asyncio.open_connection(ep.host, ep.port)
        except OSError as e:
            raise LinkError(f"{self.url}: {e.strerror or e}{_hint(e, ep)}") from None
        self._writer = writer
        self._task = asyncio.create_task(self._read(reader), name=f"link-{self.url}")

    def describe(self) -> str:
        return f"TCP client of {self.endpoint.host}:{self.endpoint.port}"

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
        if self._writer.transport.get_write_buffer_size() > TCP_MAX_BUFFER:
            self.dropped += 1  # the peer does not read: never queue without bound
            return
        self._writer.write(data)


def _hint(e: OSError, ep: Endpoint) -> str:
    """What to do about a socket error, for the message."""
    if e.errno == errno.EADDRINUSE:
        return (f" (another program holds {ep.host}:{ep.port}: a running flight or simulator, QGroundControl, "
                f"MAVProxy. Stop it, or give this link another port; beside a flight, use a second port the "
                f"vehicles serve, as PX4 SITL's 14550, or udpout:// to a port they listen on)")
    if e.errno == errno.ECONNREFUSED:
        return " (nothing listens there: is the vehicle or SITL running, and is this its port?)"
    if e.errno == errno.EADDRNOTAVAIL:
        return " (that address is not one of this machine's: listen on 0.0.0.0 or 127.0.0.1)"
    return ""


def create_link(url: str, codec: MavCodec, on_message: OnMessage, tlog: TlogWriter | None = None,
                bindings: Bindings | None = None) -> Link:
    """The link for a URL (not opened yet).

    Raises:
        LinkError: the URL is not usable.
    """
    ep = parse_url(url)
    if ep.scheme == "tcp":
        return TcpLink(url, codec, on_message, tlog, bindings)
    if ep.scheme == "serial":
        from .serial_link import SerialLink

        return SerialLink(url, codec, on_message, tlog, bindings)
    return UdpLink(url, codec, on_message, tlog, bindings)
