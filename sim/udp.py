"""A UDP socket on the asyncio event loop that reads every datagram waiting when it wakes.

asyncio's datagram transport reads one datagram per socket per pass of the event loop. A loop
busy with other work then passes less often than datagrams arrive, and a backlog grows in the
kernel buffer: on a loaded machine set-points reached simulated vehicles whole seconds late (at
25 times real time). This endpoint drains the socket at each wake-up (up to ``batch``
datagrams, so one flooded socket cannot starve the loop), and sends without buffering: UDP may
drop, and a datagram the kernel cannot take now is dropped and counted, never queued behind
newer ones.

Used by the simulator's vehicles and by the ground station's UDP links (the ground station
imports it from here: it is transport, not simulation).
"""

from __future__ import annotations

import asyncio
import errno
import logging
import socket
from collections.abc import Callable

__all__ = ("UdpSocket",)

log = logging.getLogger(__name__)

OnDatagram = Callable[[bytes, "tuple[str, int]"], None]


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
        self._loop.add_reader(sock.fileno(), self._readable)
        return int(sock.getsockname()[1])

    @property
    def port(self) -> int | None:
        return None if self.sock is None else int(self.sock.getsockname()[1])

    def _readable(self) -> None:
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
