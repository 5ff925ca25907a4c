"""A serial port on the asyncio event loop (pyserial), reopened when the device comes back.

Telemetry radios (SiK, RFD900), USB autopilots and one end of a pseudo-terminal pair all look
the same from here: a device path and a baud rate. Bytes go to ``on_data`` as they arrive;
writes are queued (bounded) and flushed when the device can take them, so a slow radio never
blocks the event loop. When the device disappears (a USB radio pulled, the other end of a
pseudo-terminal closed) the port closes, says so once, and tries to reopen it every
``retry_s`` until it is back.

Used by the simulator's vehicles and by the ground station's serial links (transport, not
simulation, like :mod:`sim.udp`).
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable

__all__ = ("SerialPort",)

log = logging.getLogger(__name__)


class SerialPort:
    """One serial device.

    Args:
        device: its path (``/dev/ttyUSB0``, ``/dev/pts/3``).
        baud: the line rate.
        on_data: called with every chunk of bytes read.
        retry_s: wait between tries to reopen a device that went away.
        max_queue: most bytes waiting to be written; frames beyond it are dropped (counted).
    """

    def __init__(self, device: str, baud: int, on_data: Callable[[bytes], None], retry_s: float = 1.0,
                 max_queue: int = 16384) -> None:
        self.device = device
        self.baud = baud
        self.on_data = on_data
        self.retry_s = retry_s
        self.max_queue = max_queue
        self._ser: object | None = None
        self._fd: int | None = None
        self._out = bytearray()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._retry: asyncio.TimerHandle | None = None
        self._closed = False
        self.dropped = 0
        """Bytes not written because the queue was full or the device was away."""
        self.reopened = 0
        self.on_state: Callable[[bool, str], None] | None = None
        """Called with (connected, detail) when the device goes away or comes back."""

    @property
    def connected(self) -> bool:
        return self._ser is not None

    def open(self) -> None:
        """Open the device now.

        Raises:
            OSError: it cannot be opened (missing, busy, no permission).
        """
        self._loop = asyncio.get_running_loop()
        self._closed = False
        self._open()

    def _open(self) -> None:
        import serial

        try:
            ser = serial.Serial(self.device, self.baud, timeout=0, write_timeout=0, exclusive=True)
        except (serial.SerialException, ValueError) as e:
            err = getattr(e, "errno", None)
            raise OSError(err or 0, str(e).split(": ", 1)[-1] if str(e) else "cannot open") from None
        self._ser = ser
        self._fd = ser.fileno()
        assert self._loop is not None
        self._loop.add_reader(self._fd, self._readable)
        if self._out:
            self._loop.add_writer(self._fd, self._writable)

    def _readable(self) -> None:
        import serial

        ser = self._ser
        if ser is None:
            return
        try:
            data = ser.read(4096)  # type: ignore[attr-defined]
        except (serial.SerialException, OSError) as e:
            self._lost(str(e))
            return
        if data:
            self.on_data(bytes(data))

    def write(self, data: bytes) -> None:
        """Queue bytes to send; dropped (and counted) while the device is away or the queue full."""
        if self._ser is None or len(self._out) + len(data) > self.max_queue:
            self.dropped += len(data)
            return
        start = not self._out
        self._out += data
        if start:
            self._writable()

    def _writable(self) -> None:
        import serial

        ser = self._ser
        if ser is None or self._loop is None:
            return
        try:
            n = ser.write(bytes(self._out))  # type: ignore[attr-defined]
        except (serial.SerialException, OSError) as e:
            self._lost(str(e))
            return
        del self._out[: n or 0]
        assert self._fd is not None
        if self._out:
            self._loop.add_writer(self._fd, self._writable)
        else:
            self._loop.remove_writer(self._fd)

    def _release(self) -> None:
        if self._ser is not None:
            if self._loop is not None and not self._loop.is_closed() and self._fd is not None:
                self._loop.remove_reader(self._fd)
                self._loop.remove_writer(self._fd)
            try:
                self._ser.close()  # type: ignore[attr-defined]
            except OSError:
                pass
        self._ser = None
        self._fd = None
        self.dropped += len(self._out)
        self._out.clear()

    def _lost(self, why: str) -> None:
        log.warning("serial %s: %s; reopening every %g s", self.device, why, self.retry_s)
        self._release()
        if self.on_state:
            self.on_state(False, why)
        self._schedule()

    def _schedule(self) -> None:
        if not self._closed and self._loop is not None and not self._loop.is_closed():
            self._retry = self._loop.call_later(self.retry_s, self._try_reopen)

    def _try_reopen(self) -> None:
        self._retry = None
        if self._closed:
            return
        try:
            self._open()
        except OSError:
            self._schedule()
            return
        self.reopened += 1
        log.warning("serial %s: back", self.device)
        if self.on_state:
            self.on_state(True, "reopened")

    def close(self) -> None:
        self._closed = True
        if self._retry is not None:
            self._retry.cancel()
            self._retry = None
        self._release()
