"""A UDP socket on the asyncio event loop that reads every datagram waiting when it wakes.

asyncio's datagram transport reads one datagram per socket per pass of the event loop. A loop
busy with other work then passes less often than datagrams arrive, and a backlog grows in the
kernel buffer: on a loaded machine set-points reached simulated vehicles whole seconds late (at
25 times real time). This endpoint drains the socket at each wake-up (up to ``batch``
datagrams, so one flooded socket cannot starve the loop), and sends without buffering: UDP may
drop, and a datagram the kernel cannot take now is dropped and counted, never queued behind
newer ones.

All the sockets of one event loop share a reading budget per pass of the loop
(:data:`READ_BUDGET_S`): once their reading (and the handling of what they read) has taken that
long in this pass, each further socket reads one datagram and the rest waits for the next pass.
epoll reports them again at once (level-triggered), so nothing is lost or reordered, and the
timers due in this pass (a set-point stream's tick) run after the budget's worth of reading and
a datagram per socket instead of after every socket's batch: at 250 vehicles one pass could hold
250 x 16 datagrams, about 0.15 s, and the stream missed its ticks.

Used by the simulator's vehicles and by the ground station's UDP links (the ground station
imports it from here: it is transport, not simulation).
"""

from __future__ import annotations

import asyncio
import errno
import logging
import math
import socket
import time
import weakref
from collections.abc import Callable

__all__ = ("READ_BUDGET_S", "UdpSocket")

log = logging.getLogger(__name__)

OnDatagram = Callable[[bytes, "tuple[str, int]"], None]

READ_BUDGET_S = 0.005
"""The longest the UDP sockets of one event loop read (and handle what they read) in one pass
of the loop [wall s]; the rest waits for the next pass."""


class _PassBudget:
    """The reading time left in this pass of one event loop."""

    __slots__ = ("armed", "left_s")

    def __init__(self) -> None:
        self.left_s = READ_BUDGET_S
        self.armed = False

    def spend(self, loop: asyncio.AbstractEventLoop) -> None:
        """The first read of a pass: the budget is back at the start of the next one (a callback
        scheduled now runs first in the next pass, before its I/O callbacks)."""
        if not self.armed:
            self.armed = True
            loop.call_soon(self._reset)

    def _reset(self) -> None:
        self.armed = False
        self.left_s = READ_BUDGET_S


_budgets: weakref.WeakKeyDictionary[asyncio.AbstractEventLoop, _PassBudget] = weakref.WeakKeyDictionary()


class UdpSocket:
    """A bound, non-blocking UDP socket whose datagrams go to ``on_datagram(data, addr)``.

    Args:
        on_datagram: called for every datagram received, in order.
        batch: most datagrams read per wake-up.
        rcvbuf: receive buffer to ask the kernel for [bytes] (0: the system's default).
    """

    def __init__(self, on_datagram: OnDatagram, batch: int = 16, rcvbuf: int = 1 << 20) -> None:
        self.on_datagram = on_datagram
        self.batch = batch
        self.rcvbuf = rcvbuf
        self.sock: socket.socket | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._budget: _PassBudget | None = None
        self.dropped = 0
        """Datagrams not sent because the kernel could not take them at once."""

    def open(self, host: str, port: int) -> int:
        """Bind to ``host:port`` (port 0: ephemeral) and start reading; returns the bound port.

        Raises:
            OSError: the address cannot be bound.
        """
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            if self.rcvbuf:
                try:
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.rcvbuf)
                except OSError:  # pragma: no cover - the default will do
                    pass
            sock.setblocking(False)
            sock.bind((host, port))
        except OSError:
            sock.close()
            raise
        self.sock = sock
        self._loop = asyncio.get_running_loop()
        budget = _budgets.get(self._loop)
        if budget is None:
            budget = _budgets[self._loop] = _PassBudget()
        self._budget = budget
        self._loop.add_reader(sock.fileno(), self._readable)
        return int(sock.getsockname()[1])

    @property
    def port(self) -> int | None:
        return None if self.sock is None else int(self.sock.getsockname()[1])

    def _readable(self) -> None:
        budget, loop = self._budget, self._loop
        if budget is None or loop is None:
            return
        # once this pass has read its budget, each further socket reads one datagram: every socket
        # moves on in every pass (the loop reports them in the same order each time, so a budget
        # that stopped them altogether starved the last ones, a radio's, on a loaded machine)
        budget.spend(loop)
        t0 = time.perf_counter()
        try:
            self._read(t0 + budget.left_s)
        finally:
            budget.left_s -= time.perf_counter() - t0

    def _read(self, stop_at: float = math.inf) -> None:
        """Read up to ``batch`` datagrams, until none waits or the clock (perf_counter) passes
        ``stop_at``."""
        sock = self.sock
        for _ in range(self.batch):
            if sock is None or sock is not self.sock:  # closed by a handler
                return
            try:
                data, addr = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as e:  # e.g. ICMP port unreachable from an earlier send
                log.debug("udp %s: %s", self.port, e)
                continue
            self.on_datagram(data, addr)
            if time.perf_counter() >= stop_at:
                return

    def sendto(self, data: bytes, addr: tuple[str, int]) -> None:
        """Send one datagram; dropped (and counted) when the kernel cannot take it now.

        Raises:
            OSError: the socket is closed, or the address is unusable.
        """
        if self.sock is None:
            raise OSError(errno.EBADF, "socket closed")
        try:
            self.sock.sendto(data, addr)
        except (BlockingIOError, InterruptedError):
            self.dropped += 1
        except ConnectionRefusedError:  # an ICMP error from an earlier datagram: UDP carries on
            pass

    def close(self) -> None:
        if self.sock is not None:
            if self._loop is not None and not self._loop.is_closed():
                self._loop.remove_reader(self.sock.fileno())
            self.sock.close()
            self.sock = None
