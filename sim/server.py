"""The simulator's asyncio edge: one MAVLink endpoint per vehicle on 127.0.0.1, one clock.

Layouts:

- ``px4``: like PX4 SITL's offboard link, vehicle i (sysid i + 1) binds UDP 14580 + i and sends
  to 127.0.0.1:14540 + i, where a ground station listens (``udpin://0.0.0.0:14540``); it also
  answers whoever sends to it.
- ``ardupilot``: like ArduPilot SITL, vehicle i serves MAVLink on TCP 5760 + 10 i (SERIAL0).
- ``udp-server``: vehicle i binds UDP base + i and talks to whoever sends to it (ports 0 = any
  free port, for tests).
- ``endpoints``: each vehicle where it is told (:class:`EndpointSpec`; :func:`endpoint_for_url`
  turns a ground station's URL into the place the vehicle must be), UDP, TCP or a serial device
  (several vehicles may share one, told apart by system id).

The px4 layout also has PX4 SITL's second link per vehicle (18570 + i sending to 14550, where
QGroundControl listens), which answers whoever talks to it: a second ground station (``mbc-gcs
land-all``) can reach the vehicles there beside a flying one. Any layout can have it
(``gcs_port``).

The clock runs at ``speedup`` times real time. Faults per vehicle: packet loss (both ways),
latency, a link drop or a vehicle failure at a simulation time, GPS loss, low battery.
"""

from __future__ import annotations

import asyncio
import functools
import gc
import logging
import math
import random
import time
from dataclasses import dataclass, field
from typing import Any

from .clock import ClockBoard, SharedSimClock, SimClock
from .codec import Codec, CodecSet, MessageSpec, mavlink
from .fleet import Block, Fleet, FleetConfig
from .udp import UdpSocket

__all__ = ("Faults", "FleetServer", "SimClock")

log = logging.getLogger("sim")

_MTU = 1400
"""Largest UDP payload the simulator sends [bytes]."""

_HELD_POLL_S = 0.0002
"""How often [wall s] a clock held by its follower looks again."""


@dataclass
class Faults:
    """Faults injected into one vehicle (times in simulation seconds)."""

    packet_loss: float = 0.0
    """Probability of dropping each packet, both ways."""
    latency_s: float = 0.0
    """One-way delay added to every packet sent [s, wall]."""
    link_drop_at: float | None = None
    """From this time the vehicle neither sends nor receives."""
    failure_at: float | None = None
    """At this time the vehicle fails (motors stop, it falls, it goes silent)."""
    gps_loss_at: float | None = None
    low_battery_at: float | None = None
    _done: set[str] = field(default_factory=set)


@dataclass(frozen=True)
class EndpointSpec:
    """Where a simulated vehicle talks, seen from the vehicle.

    ``kind``: ``udp`` (bind ``host:port``, 0 = any free port; answer whoever sends, and send to
    ``remote`` too when given), ``tcp`` (serve ``host:port``) or ``serial`` (``host`` is the
    device, ``port`` the baud rate). Vehicles with equal specs share one endpoint (several
    vehicles behind one radio, or on one UDP port), told apart by system id.
    """

    kind: str
    host: str
    port: int
    remote: tuple[str, int] | None = None
    role: str = "offboard"
    """'offboard' (the ground station's link) or 'gcs' (a second port, as PX4 SITL's 14550)."""


def endpoint_for_url(url: str, serial_device: str | None = None) -> EndpointSpec:
    """Where a vehicle must be for a ground station using ``url`` to reach it: a sending URL
    (``udp://HOST:PORT``, ``udpout://``) is listened on; a listening URL (``udpin://``,
    ``udp://:PORT``) is sent to; ``tcp://`` is served; ``serial://`` is served on
    ``serial_device`` (the simulator's end of the line: the ground station holds the other).

    Raises:
        ValueError: the URL cannot be served (with what is wrong).
    """
    from urllib.parse import urlsplit

    parts = urlsplit(url)
    scheme = parts.scheme.lower()
    if scheme == "serial":
        if not serial_device:
            raise ValueError(f"{url}: a serial agent needs the simulator's own end of the line (--serial DEVICE)")
        dev, sep, baud = serial_device.rpartition(":")
        if not (sep and baud.isdigit()):  # no baud rate given: the URL's, else the SiK radios' 57600
            url_baud = (parts.netloc + parts.path).rpartition(":")[2]
            dev, baud = serial_device, url_baud if url_baud.isdigit() else "57600"
        return EndpointSpec("serial", dev, int(baud))
    try:
        port = parts.port
    except ValueError:
        port = None
    if port is None:
        raise ValueError(f"{url}: no usable port")
    host = parts.hostname or ""
    if scheme == "udp":
        scheme = "udpin" if host in ("", "0.0.0.0") else "udpout"
    if scheme == "udpout":
        return EndpointSpec("udp", "127.0.0.1" if host in ("localhost",) else host, port)
    if scheme == "udpin":
        dest = "127.0.0.1" if host in ("", "0.0.0.0") else host
        return EndpointSpec("udp", "127.0.0.1", 0, remote=(dest, port))
    if scheme == "tcp":
        return EndpointSpec("tcp", "127.0.0.1" if host in ("localhost",) else host, port)
    raise ValueError(f"{url}: unsupported scheme {parts.scheme!r}")


class _Endpoint:
    """A bound endpoint and the vehicles (indices) on it."""

    def __init__(self, spec: EndpointSpec) -> None:
        self.spec = spec
        self.vehicles: list[int] = []
        self.udp: UdpSocket | None = None
        self.peers: dict[tuple[str, int], float] = {}
        self.server: asyncio.base_events.Server | None = None
        self.writers: set[asyncio.StreamWriter] = set()
        self.serial: Any = None
        self.port: int | None = None

    def describe(self) -> str:
        s = self.spec
        if s.kind == "serial":
            return f"serial {s.host} at {s.port} baud"
        if s.kind == "tcp":
            return f"tcp 127.0.0.1:{self.port}"
        if s.remote is not None:
            return f"udp {s.host}:{self.port} -> {s.remote[0]}:{s.remote[1]}"
        return f"udp {s.host}:{self.port}"


GCS_PORT = 14550
"""Where PX4 SITL's second (GCS) link sends: QGroundControl's port."""


class FleetServer:
    """Runs a :class:`~sim.fleet.Fleet` behind sockets.

    Args:
        cfg: the fleet.
        layout: 'px4', 'ardupilot', 'udp-server', or 'endpoints' (``endpoints`` says where).
        speedup: simulation speed-up.
        base_port: first port (layout defaults: px4 14540 remote / 14580 local, ardupilot 5760,
            udp-server 0 = ephemeral).
        remote_ports: px4 layout: where each vehicle sends (default 14540 + i).
        signing_key: 32-byte MAVLink 2 signing key for every vehicle.
        faults: per-vehicle faults, by index.
        max_lag_s: how far [simulated s] the clock may run ahead of the physics (a late event
            loop, slow physics) before it stands still for the excess (``clock.lost_s``).
        endpoints: per vehicle, where it talks (layout 'endpoints').
        gcs_port: also give every vehicle a second link that sends to 127.0.0.1:``gcs_port`` and
            answers whoever talks to it there, as PX4 SITL's GCS link (18570 + i -> 14550); so
            QGroundControl or ``mbc-gcs land-all`` work beside a flying ground station. The px4
            layout has it by default (14550); None: none.
        clock_board: publish the clock there, for a ground station in another process that
            follows it; the clock then also stands still ``follower_lag_s`` [simulated s] past
            that follower's last pulse (:mod:`sim.clock`).
    """

    def __init__(
        self,
        cfg: FleetConfig,
        layout: str = "udp-server",
        speedup: float = 1.0,
        base_port: int | None = None,
        remote_ports: list[int] | None = None,
        signing_key: bytes | None = None,
        faults: dict[int, Faults] | None = None,
        host: str = "127.0.0.1",
        max_lag_s: float = 0.1,
        endpoints: list[list[EndpointSpec]] | None = None,
        gcs_port: int | None | str = "default",
        clock_board: ClockBoard | None = None,
        follower_lag_s: float = 0.2,
    ) -> None:
        if layout not in ("px4", "ardupilot", "udp-server", "endpoints"):
            raise ValueError(f"unknown layout {layout!r}")
        self.cfg = cfg
        self.layout = layout
        self.clock = SimClock(speedup)
        self.clock_board = clock_board
        self.follower_lag_s = follower_lag_s
        self.max_lag_s = max_lag_s
        self.fleet = Fleet(cfg, now=0.0)
        self.host = host
        n = len(cfg.vehicles)
        # signing timestamps: 10 us units since 2015-01-01, from the wall clock (they must
        # not go back across restarts, and peers reject new streams far behind their own clock)
        stamp = int((time.time() - 1420070400) * 1e5)
        self.codecs = [Codec(v.sysid, mavlink.MAV_COMP_ID_AUTOPILOT1, signing_key, initial_timestamp=stamp) for v in cfg.vehicles]
        self._codec_set = CodecSet(self.codecs)
        self.faults = faults or {}
        if gcs_port == "default":
            gcs_port = GCS_PORT if layout == "px4" and base_port is None else None
        specs: list[list[EndpointSpec]]
        if layout == "px4":
            remote = base_port or 14540
            local = 14580 if base_port is None else (base_port + 40 if base_port else 0)
            rports = remote_ports or [remote + i for i in range(n)]
            specs = [[EndpointSpec("udp", host, local + i if local else 0, remote=(host, rports[i]))] for i in range(n)]
        elif layout == "ardupilot":
            base = 5760 if base_port is None else base_port
            specs = [[EndpointSpec("tcp", host, base + 10 * i if base else 0)] for i in range(n)]
        elif layout == "udp-server":
            base = 0 if base_port is None else base_port
            specs = [[EndpointSpec("udp", host, base + i if base else 0)] for i in range(n)]
        else:
            if endpoints is None or len(endpoints) != n:
                raise ValueError("layout 'endpoints' needs one list of endpoints per vehicle")
            specs = [list(e) for e in endpoints]
        if isinstance(gcs_port, int):
            gcs_local = 18570 if layout == "px4" and base_port is None else 0
            for i in range(n):
                specs[i].append(EndpointSpec("udp", host, gcs_local + i if gcs_local else 0, remote=(host, gcs_port), role="gcs"))
        self._eps: list[_Endpoint] = []
        self._by_vehicle: list[list[_Endpoint]] = [[] for _ in range(n)]
        shared: dict[EndpointSpec, _Endpoint] = {}
        for i, vs in enumerate(specs):
            for spec in vs:
                # a UDP port bound 0 or with a fixed remote is the vehicle's own; others are shared
                key = spec if spec.port != 0 and spec.remote is None else None
                ep = shared.get(key) if key is not None else None
                if ep is None:
                    ep = _Endpoint(spec)
                    self._eps.append(ep)
                    if key is not None:
                        shared[key] = ep
                ep.vehicles.append(i)
                self._by_vehicle[i].append(ep)
        self._task: asyncio.Task[None] | None = None
        self._frozen = False
        """gc.freeze() is in effect for this server (from start to stop)."""
        self._rng = random.Random(cfg.seed)
        self.sent = [0] * n
        self.received = [0] * n
        self.ports: list[int] = []
        """Each vehicle's first endpoint's bound port, or baud rate (known after :meth:`start`)."""

    # -- life cycle --------------------------------------------------------------------------
    async def start(self) -> None:
        """Bind every endpoint and start the clock.

        Raises:
            OSError: an endpoint cannot be bound or opened (what and where in the message).
        """
        try:
            for ep in self._eps:
                await self._open(ep)
        except OSError:
            await self.stop()
            raise
        self.ports = [eps[0].port or 0 for eps in self._by_vehicle]
        speedup = self.clock.speedup
        self.clock = (SimClock(speedup) if self.clock_board is None
                      else SharedSimClock(speedup, self.clock_board, self.follower_lag_s))
        self.clock.bound = self.fleet.t + self.max_lag_s
        # what the simulator holds now (its modules, the fleet, the codecs) out of the garbage
        # collector's way while it runs: a full collection over it stops the event loop for tens
        # of milliseconds (at 25x, a second of simulated time); stop() gives it back
        gc.freeze()
        self._frozen = True
        self._task = asyncio.create_task(self._run(), name="sim-fleet")

    async def _open(self, ep: _Endpoint) -> None:
        s = ep.spec
        try:
            if s.kind == "tcp":
                ep.server = await asyncio.start_server(functools.partial(self._tcp_client, ep), s.host, s.port)
                ep.port = ep.server.sockets[0].getsockname()[1]
            elif s.kind == "serial":
                from .serialport import SerialPort

                ep.serial = SerialPort(s.host, s.port, functools.partial(self._received_stream, ep))
                ep.serial.open()
                ep.port = s.port
            else:
                udp = UdpSocket(functools.partial(self._received_datagram, ep))
                ep.port = udp.open(s.host, s.port)
                ep.udp = udp
                if s.remote is not None:
                    ep.peers[s.remote] = float("inf")
        except OSError as e:
            where = s.host if s.kind == "serial" else f"{s.kind} {s.host}:{s.port}"
            raise OSError(e.errno, f"{where}: {e.strerror or e}") from None

    async def stop(self) -> None:
        """Stop the simulation and close every socket (the clock runs on unbounded)."""
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
            self._task = None
        self.clock.bound = math.inf
        if self._frozen:
            self._frozen = False
            gc.unfreeze()
        for ep in self._eps:
            if ep.udp is not None:
                ep.udp.close()
                ep.udp = None
            if ep.serial is not None:
                ep.serial.close()
                ep.serial = None
            for w in list(ep.writers):
                w.close()
            if ep.server is not None:
                ep.server.close()
                await ep.server.wait_closed()
                ep.server = None

    async def __aenter__(self) -> FleetServer:
        await self.start()
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.stop()

    # -- traffic -----------------------------------------------------------------------------
    def _received_datagram(self, ep: _Endpoint, data: bytes, addr: Any) -> None:
        self._received(ep, data, ("udp", addr))

    def _received_stream(self, ep: _Endpoint, data: bytes) -> None:
        self._received(ep, data, ("stream", None))

    def _received(self, ep: _Endpoint, data: bytes, peer: tuple[str, Any]) -> None:
        now = self.clock.now()
        if peer[0] == "udp":
            ep.peers[peer[1]] = max(ep.peers.get(peer[1], now), now)
        for i in ep.vehicles:
            self._received_by(i, data, peer, now)

    def _lost(self, i: int, now: float) -> bool:
        """A packet to or from vehicle ``i`` is lost now: its link is down, or its packet loss
        drew this one (one draw per packet, both ways)."""
        f = self.faults.get(i)
        if f is None:
            return False
        if f.link_drop_at is not None and now >= f.link_drop_at:
            return True
        return bool(f.packet_loss and self._rng.random() < f.packet_loss)

    def _received_by(self, i: int, data: bytes, peer: tuple[str, Any], now: float) -> None:
        if self._lost(i, now):
            return
        self.received[i] += 1
        for msg in self.codecs[i].decode(data, datagram=peer[0] == "udp"):
            if msg.get_srcSystem() == self.cfg.vehicles[i].sysid and msg.get_srcComponent() == mavlink.MAV_COMP_ID_AUTOPILOT1:
                continue  # our own echo (the vehicle's other components, a companion computer, are heard)
            if msg.get_msgId() == mavlink.MAVLINK_MSG_ID_SETUP_SIGNING:  # the key lives with the link, not the autopilot
                self._setup_signing(i, msg)
                continue
            for spec in self.fleet.handle(i, msg, now):
                self._send(i, spec, now)

    def _setup_signing(self, i: int, msg: Any) -> None:
        """PX4's rules (docs.px4.io, MAVLink message signing): with no key, a SETUP_SIGNING with a
        key provisions it; with a key, only a signed SETUP_SIGNING (the codec dropped unsigned
        ones) changes it, and an all-zero key with a zero timestamp turns signing off."""
        if msg.target_system not in (0, self.cfg.vehicles[i].sysid):
            return
        key = bytes(msg.secret_key)
        codec = self.codecs[i]
        if not any(key) and msg.initial_timestamp == 0:
            if codec.signing:
                codec.disable_signing()
                log.info("vehicle %d: signing off", self.cfg.vehicles[i].sysid)
            return
        codec.enable_signing(key, int(msg.initial_timestamp))
        log.info("vehicle %d: signing key provisioned", self.cfg.vehicles[i].sysid)

    def _send(self, i: int, spec: MessageSpec, now: float, batch: dict[int, list[bytes]] | None = None) -> None:
        f = self.faults.get(i) if self.faults else None
        if f is not None and self._lost(i, now):
            return
        data = self.codecs[i].encode(spec)
        self.sent[i] += 1
        if batch is not None:
            batch.setdefault(i, []).append(data)
        elif f and f.latency_s > 0:
            asyncio.get_running_loop().call_later(f.latency_s, self._transmit, i, data)
        else:
            self._transmit(i, data)

    def _send_block(self, block: Block, now: float, batch: dict[int, list[bytes]]) -> None:
        """One message for several vehicles, framed at once (vehicles with faults drop theirs
        as :meth:`_send` does)."""
        rows = block.rows
        payloads = block.payloads
        if self.faults:
            keep = [k for k, i in enumerate(rows) if not self._lost(i, now)]
            if len(keep) < len(rows):
                rows = [rows[k] for k in keep]
                payloads = payloads[keep]
        frames = self._codec_set.encode_block(rows, block.name, payloads)
        sent = self.sent
        for i, data in zip(rows, frames):
            sent[i] += 1
            batch.setdefault(i, []).append(data)

    def _flush(self, batch: dict[int, list[bytes]]) -> None:
        """Send each vehicle's frames of one pass, several per datagram (up to 1400 bytes), as
        PX4 packs its UDP output."""
        loop = asyncio.get_running_loop()
        for i, frames in batch.items():
            chunk: list[bytes] = []
            size = 0
            out: list[bytes] = []
            for fr in frames:
                if size + len(fr) > _MTU and chunk:
                    out.append(b"".join(chunk))
                    chunk, size = [], 0
                chunk.append(fr)
                size += len(fr)
            if chunk:
                out.append(b"".join(chunk))
            f = self.faults.get(i)
            for data in out:
                if f and f.latency_s > 0:
                    loop.call_later(f.latency_s, self._transmit, i, data)
                else:
                    self._transmit(i, data)

    def _transmit(self, i: int, data: bytes) -> None:
        for ep in self._by_vehicle[i]:
            if ep.udp is not None:
                for addr in ep.peers:
                    try:
                        ep.udp.sendto(data, addr)
                    except OSError:
                        pass
            if ep.serial is not None:
                ep.serial.write(data)
            for w in list(ep.writers):
                if w.is_closing():
                    ep.writers.discard(w)
                else:
                    w.write(data)

    async def _tcp_client(self, ep: _Endpoint, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        ep.writers.add(writer)
        try:
            while True:
                data = await reader.read(4096)
                if not data:
                    break
                self._received(ep, data, ("tcp", None))
        except (ConnectionError, asyncio.CancelledError):
            pass
        finally:
            ep.writers.discard(writer)
            writer.close()

    def _apply_faults(self, now: float) -> None:
        for i, f in self.faults.items():
            for name, at, fault in (("failure", f.failure_at, "failure"), ("gps", f.gps_loss_at, "gps_loss"),
                                    ("battery", f.low_battery_at, "low_battery")):
                if at is not None and now >= at and name not in f._done:
                    f._done.add(name)
                    self.fleet.inject(i, fault, now)

    async def _run(self) -> None:
        next_sim = 0.0
        while True:
            now = self.clock.now()
            if now < next_sim:
                if self.clock.held():
                    # held by a follower that has not caught up: look again soon without
                    # spinning (asyncio waits at least 1 ms, 50 simulated ms at 50x, for a
                    # follower that pulses every few hundred microseconds), then serve the sockets
                    time.sleep(_HELD_POLL_S)
                    await asyncio.sleep(0)
                else:
                    await asyncio.sleep(self.clock.wall(next_sim - now))
                continue
            self._apply_faults(now)
            batch: dict[int, list[bytes]] = {}
            for item in self.fleet.step(now):
                if isinstance(item, Block):
                    self._send_block(item, now, batch)
                else:
                    self._send(item[0], item[1], now, batch)
            self._flush(batch)
            next_sim = self.fleet._next_tick
            # the clock waits for the physics: at most max_lag_s ahead of the fleet's state
            self.clock.bound = self.fleet.t + self.max_lag_s
            # yield so sockets are served even when running flat out
            await asyncio.sleep(0)

    def ports_text(self) -> str:
        """Where each vehicle talks and how a ground station connects, one line each."""
        lines = []
        for i, v in enumerate(self.cfg.vehicles):
            parts = []
            for ep in self._by_vehicle[i]:
                parts.append(f"{'gcs ' if ep.spec.role == 'gcs' else ''}{ep.describe()}  (connect: {self._connect_url(ep)})")
            lines.append(f"vehicle {i} sysid {v.sysid} ({v.autopilot}): " + "; ".join(parts))
        return "\n".join(lines)

    @staticmethod
    def _connect_url(ep: _Endpoint) -> str:
        s = ep.spec
        if s.kind == "serial":
            return "the other end of the line, serial://DEVICE:" + str(s.port)
        if s.kind == "tcp":
            return f"tcp://127.0.0.1:{ep.port}"
        if s.remote is not None:
            return f"udpin://0.0.0.0:{s.remote[1]}"
        return f"udp://127.0.0.1:{ep.port}"
