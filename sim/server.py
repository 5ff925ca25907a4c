"""The simulator's asyncio edge: one MAVLink endpoint per vehicle on 127.0.0.1, one clock.

Layouts:

- ``px4``: like PX4 SITL's offboard link, vehicle i (sysid i + 1) binds UDP 14580 + i and sends
  to 127.0.0.1:14540 + i, where a ground station listens (``udpin://0.0.0.0:14540``); it also
  answers whoever sends to it.
- ``ardupilot``: like ArduPilot SITL, vehicle i serves MAVLink on TCP 5760 + 10 i (SERIAL0).
- ``udp-server``: vehicle i binds UDP base + i and talks to whoever sends to it (ports 0 = any
  free port, for tests).

The clock runs at ``speedup`` times real time. Faults per vehicle: packet loss (both ways),
latency, a link drop or a vehicle failure at a simulation time, GPS loss, low battery.
"""

from __future__ import annotations

import asyncio
import logging
import math
import random
import time
from dataclasses import dataclass, field
from typing import Any

from .codec import Codec, MessageSpec
from .fleet import Fleet, FleetConfig
from .udp import UdpSocket

__all__ = ("Faults", "FleetServer", "SimClock")

log = logging.getLogger("sim")

_MTU = 1400
"""Largest UDP payload the simulator sends [bytes]."""


class SimClock:
    """Simulation time = speed-up x wall time since start [s], less the time lost.

    The clock may not run more than a little ahead of the physics: the server keeps ``bound``
    just past the fleet's state, and a reading beyond it is cut back to it, the excess lost for
    good. So when the machine cannot keep up (a blocked or busy event loop, slow physics, other
    programs on the cores) the simulation slows down instead of jumping ahead, and messages are
    late by wall milliseconds, not by whole simulated seconds. Readings never go back. Whoever
    shares this clock (a dry-run ground station) reads :meth:`now` too.
    """

    def __init__(self, speedup: float = 1.0) -> None:
        if not speedup > 0:
            raise ValueError("speed-up must be positive")
        self.speedup = speedup
        self.t0 = time.monotonic()
        """Monotonic wall time at simulated time 0 (moves forward when time is lost)."""
        self.bound = math.inf
        """Simulated time the clock stops at until the physics catches up (the server sets it)."""
        self.lost_s = 0.0
        """Simulated seconds lost so far."""

    def now(self) -> float:
        t = (time.monotonic() - self.t0) * self.speedup
        if t > self.bound:
            self.t0 += (t - self.bound) / self.speedup
            self.lost_s += t - self.bound
            return self.bound
        return t

    def wall(self, sim_seconds: float) -> float:
        """Wall seconds for a span of simulation time."""
        return sim_seconds / self.speedup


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


class FleetServer:
    """Runs a :class:`~sim.fleet.Fleet` behind sockets.

    Args:
        cfg: the fleet.
        layout: 'px4', 'ardupilot' or 'udp-server'.
        speedup: simulation speed-up.
        base_port: first port (layout defaults: px4 14540 remote / 14580 local, ardupilot 5760,
            udp-server 0 = ephemeral).
        remote_ports: px4 layout: where each vehicle sends (default 14540 + i).
        signing_key: 32-byte MAVLink 2 signing key for every vehicle.
        faults: per-vehicle faults, by index.
        max_lag_s: how far [simulated s] the clock may run ahead of the physics (a late event
            loop, slow physics) before it stands still for the excess (``clock.lost_s``).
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
    ) -> None:
        if layout not in ("px4", "ardupilot", "udp-server"):
            raise ValueError(f"unknown layout {layout!r}")
        self.cfg = cfg
        self.layout = layout
        self.clock = SimClock(speedup)
        self.max_lag_s = max_lag_s
        self.fleet = Fleet(cfg, now=0.0)
        self.host = host
        n = len(cfg.vehicles)
        # signing timestamps: 10 us units since 2015-01-01, from the wall clock (they must
        # not go back across restarts, and peers reject new streams far behind their own clock)
        stamp = int((time.time() - 1420070400) * 1e5)
        self.codecs = [Codec(v.sysid, 1, signing_key, initial_timestamp=stamp) for v in cfg.vehicles]
        self.faults = faults or {}
        if layout == "px4":
            remote = base_port or 14540
            local = 14580 if base_port is None else (base_port + 40 if base_port else 0)
            self.local_ports = [local + i if local else 0 for i in range(n)]
            self.remote_ports = remote_ports or [remote + i for i in range(n)]
        elif layout == "ardupilot":
            base = 5760 if base_port is None else base_port
            self.local_ports = [base + 10 * i if base else 0 for i in range(n)]
            self.remote_ports = []
        else:
            base = 0 if base_port is None else base_port
            self.local_ports = [base + i if base else 0 for i in range(n)]
            self.remote_ports = []
        self._udp: list[UdpSocket | None] = [None] * n
        self._tcp_servers: list[asyncio.base_events.Server] = []
        self._tcp_writers: list[set[asyncio.StreamWriter]] = [set() for _ in range(n)]
        self._peers: list[dict[tuple[str, int], float]] = [dict() for _ in range(n)]
        self._task: asyncio.Task[None] | None = None
        self._rng = random.Random(cfg.seed)
        self.sent = [0] * n
        self.received = [0] * n
        self.ports: list[int] = []
        """The bound ports, one per vehicle (known after :meth:`start`)."""

    # -- life cycle --------------------------------------------------------------------------
    async def start(self) -> None:
        """Bind every endpoint and start the clock."""
        self.ports = []
        for i, port in enumerate(self.local_ports):
            if self.layout == "ardupilot":
                srv = await asyncio.start_server(lambda r, w, i=i: self._tcp_client(i, r, w), self.host, port)
                self._tcp_servers.append(srv)
                self.ports.append(srv.sockets[0].getsockname()[1])
            else:
                udp = UdpSocket(lambda data, addr, i=i: self._received(i, data, ("udp", addr)))
                self.ports.append(udp.open(self.host, port))
                self._udp[i] = udp
                if self.layout == "px4":
                    self._peers[i][(self.host, self.remote_ports[i])] = float("inf")
        self.clock = SimClock(self.clock.speedup)
        self.clock.bound = self.fleet.t + self.max_lag_s
        self._task = asyncio.create_task(self._run(), name="sim-fleet")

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
        for i, udp in enumerate(self._udp):
            if udp is not None:
                udp.close()
                self._udp[i] = None
        for writers in self._tcp_writers:
            for w in list(writers):
                w.close()
        for srv in self._tcp_servers:
            srv.close()
            await srv.wait_closed()
        self._tcp_servers = []

    async def __aenter__(self) -> FleetServer:
        await self.start()
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.stop()

    # -- traffic -----------------------------------------------------------------------------
    def _link_up(self, i: int, now: float) -> bool:
        f = self.faults.get(i)
        if f is None:
            return True
        if f.link_drop_at is not None and now >= f.link_drop_at:
            return False
        return True

    def _received(self, i: int, data: bytes, peer: tuple[str, Any]) -> None:
        now = self.clock.now()
        f = self.faults.get(i)
        if not self._link_up(i, now) or (f and f.packet_loss and self._rng.random() < f.packet_loss):
            return
        if peer[0] == "udp":
            self._peers[i].setdefault(peer[1], now)
            self._peers[i][peer[1]] = max(self._peers[i][peer[1]], now)
        self.received[i] += 1
        for msg in self.codecs[i].decode(data, datagram=peer[0] == "udp"):
            if msg.get_srcSystem() == self.cfg.vehicles[i].sysid:
                continue  # our own echo
            if msg.get_msgId() == 256:  # SETUP_SIGNING: the key lives with the link, not the autopilot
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
        if f is not None:
            if not self._link_up(i, now):
                return
            if f.packet_loss and self._rng.random() < f.packet_loss:
                return
        data = self.codecs[i].encode(spec)
        self.sent[i] += 1
        if batch is not None:
            batch.setdefault(i, []).append(data)
        elif f and f.latency_s > 0:
            asyncio.get_running_loop().call_later(f.latency_s, self._transmit, i, data)
        else:
            self._transmit(i, data)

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
        udp = self._udp[i]
        if udp is not None:
            for addr in self._peers[i]:
                try:
                    udp.sendto(data, addr)
                except OSError:
                    pass
        for w in list(self._tcp_writers[i]):
            if w.is_closing():
                self._tcp_writers[i].discard(w)
            else:
                w.write(data)

    async def _tcp_client(self, i: int, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self._tcp_writers[i].add(writer)
        try:
            while True:
                data = await reader.read(4096)
                if not data:
                    break
                self._received(i, data, ("tcp", None))
        except (ConnectionError, asyncio.CancelledError):
            pass
        finally:
            self._tcp_writers[i].discard(writer)
            writer.close()

    def _apply_faults(self, now: float) -> None:
        for i, f in self.faults.items():
            ap = self.fleet.autopilots[i]
            for name, at, fault in (("failure", f.failure_at, "failure"), ("gps", f.gps_loss_at, "gps_loss"),
                                    ("battery", f.low_battery_at, "low_battery")):
                if at is not None and now >= at and name not in f._done:
                    f._done.add(name)
                    ap.inject(fault, now)

    async def _run(self) -> None:
        next_sim = 0.0
        while True:
            now = self.clock.now()
            if now < next_sim:
                await asyncio.sleep(self.clock.wall(next_sim - now))
                continue
            self._apply_faults(now)
            batch: dict[int, list[bytes]] = {}
            for i, spec in self.fleet.advance(now):
                self._send(i, spec, now, batch)
            self._flush(batch)
            next_sim = self.fleet._next_tick
            # the clock waits for the physics: at most max_lag_s ahead of the fleet's state
            self.clock.bound = self.fleet.t + self.max_lag_s
            # yield so sockets are served even when running flat out
            await asyncio.sleep(0)

    def ports_text(self) -> str:
        """Where each vehicle listens, one line each."""
        lines = []
        for i, v in enumerate(self.cfg.vehicles):
            if self.layout == "px4":
                lines.append(f"vehicle {i} sysid {v.sysid} ({v.autopilot}): udp 127.0.0.1:{self.ports[i]} -> "
                             f"127.0.0.1:{self.remote_ports[i]}  (connect: udpin://0.0.0.0:{self.remote_ports[i]})")
            elif self.layout == "ardupilot":
                lines.append(f"vehicle {i} sysid {v.sysid} ({v.autopilot}): tcp 127.0.0.1:{self.ports[i]}  "
                             f"(connect: tcp://127.0.0.1:{self.ports[i]})")
            else:
                lines.append(f"vehicle {i} sysid {v.sysid} ({v.autopilot}): udp 127.0.0.1:{self.ports[i]}  "
                             f"(connect: udp://127.0.0.1:{self.ports[i]})")
        return "\n".join(lines)
