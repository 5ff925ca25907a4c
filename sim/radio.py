"""A shared radio channel on the loopback: one ground side, many vehicles (broadcast-mode dry runs).

A multipoint telemetry radio (a SiK network, a mesh) puts what the ground station sends on the
air once and every vehicle's radio hears it; what a vehicle sends reaches the ground station.
:class:`RadioChannel` is that, over UDP on 127.0.0.1: the ground station sends to
:attr:`ground_port`, each vehicle side (an agent's ``--radio``) to :attr:`air_port`; a datagram
from the ground goes to every vehicle side heard so far, each copy lost on its own with
probability ``loss``; a datagram from a vehicle side goes to the ground side. :meth:`cut` stops
the ground's datagrams from reaching anyone for a while (a jammed or shadowed downlink). The
channel knows nothing of MAVLink: it counts datagrams and bytes.
"""

from __future__ import annotations

import random
from collections.abc import Callable
from dataclasses import dataclass

from .udp import UdpSocket

__all__ = ("RadioChannel", "RadioStats")


@dataclass
class RadioStats:
    down_datagrams: int = 0
    """Datagrams the ground side sent (each once, however many vehicles heard it)."""
    down_bytes: int = 0
    delivered: int = 0
    """Copies of them delivered to vehicle sides."""
    lost: int = 0
    """Copies lost to ``loss``."""
    cut: int = 0
    """Datagrams dropped while the channel was cut."""
    up_datagrams: int = 0
    up_bytes: int = 0


class RadioChannel:
    """A broadcast radio between one ground station and many vehicles.

    Args:
        loss: probability that a vehicle misses a datagram from the ground (each copy on its own).
        seed: the loss's random stream.
        clock: time for :meth:`cut` [s] (a simulator's clock; default: none, cuts are refused).
    """

    def __init__(self, loss: float = 0.0, seed: int = 0, clock: Callable[[], float] | None = None) -> None:
        if not 0.0 <= loss < 1.0:
            raise ValueError("loss is a probability below 1")
        self.loss = loss
        self.rng = random.Random(seed)
        self.clock = clock
        self.stats = RadioStats()
        self.ground_port = 0
        self.air_port = 0
        self._ground: UdpSocket | None = None
        self._air: UdpSocket | None = None
        self._ground_peer: tuple[str, int] | None = None
        self._air_peers: dict[tuple[str, int], None] = {}
        self._cut: tuple[float, float] | None = None

    def open(self) -> None:
        """Bind both sides on 127.0.0.1 (ephemeral ports; must run on the event loop)."""
        # the air side hears every vehicle: it reads as many per wake-up as a socket per vehicle would
        self._ground = UdpSocket(self._from_ground, batch=64)
        self._air = UdpSocket(self._from_air, batch=1024)
        self.ground_port = self._ground.open("127.0.0.1", 0)
        self.air_port = self._air.open("127.0.0.1", 0)

    def close(self) -> None:
        for s in (self._ground, self._air):
            if s is not None:
                s.close()
        self._ground = self._air = None

    def cut(self, start_s: float, duration_s: float) -> None:
        """Drop everything the ground sends from ``start_s`` for ``duration_s`` (clock time)."""
        if self.clock is None:
            raise ValueError("a cut needs the channel's clock")
        self._cut = (start_s, start_s + duration_s)

    def cut_now(self) -> bool:
        if self._cut is None or self.clock is None:
            return False
        t = self.clock()
        return self._cut[0] <= t < self._cut[1]

    def _from_ground(self, data: bytes, addr: tuple[str, int]) -> None:
        self._ground_peer = addr  # the ground side answers whoever sends to it (one station)
        st = self.stats
        st.down_datagrams += 1
        st.down_bytes += len(data)
        if self.cut_now():
            st.cut += 1
            return
        assert self._air is not None
        for peer in self._air_peers:
            if self.loss and self.rng.random() < self.loss:
                st.lost += 1
                continue
            self._air.sendto(data, peer)
            st.delivered += 1

    def _from_air(self, data: bytes, addr: tuple[str, int]) -> None:
        self._air_peers.setdefault(addr, None)
        st = self.stats
        st.up_datagrams += 1
        st.up_bytes += len(data)
        if self._ground is not None and self._ground_peer is not None:
            self._ground.sendto(data, self._ground_peer)
