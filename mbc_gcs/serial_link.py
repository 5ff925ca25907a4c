"""Serial links: ``serial:///dev/ttyUSB0:57600`` (a telemetry radio, a USB autopilot).

Several vehicles behind one radio share the link and are told apart by system id (sticky
routing binds each to this link). When the device disappears the link says so and reopens it
every second until it is back; the flight sees the vehicles go silent meanwhile, as on any link.
pyserial does the device work (:mod:`sim.serialport`, shared with the simulator's vehicles).
"""

from __future__ import annotations

import logging

from sim.serialport import SerialPort  # transport only, as sim.udp

from .ingest import Bindings
from .link import Link, LinkError, MavCodec, OnMessage, _hint, parse_url
from .tlog import TlogWriter

__all__ = ("SerialLink",)

log = logging.getLogger("mbc_gcs").getChild("link")


class SerialLink(Link):
    """A serial device as a MAVLink link (a byte stream, like TCP)."""

    def __init__(self, url: str, codec: MavCodec, on_message: OnMessage, tlog: TlogWriter | None = None,
                 bindings: Bindings | None = None) -> None:
        super().__init__(url, codec, on_message, tlog, bindings)
        self.endpoint = parse_url(url)
        self._port: SerialPort | None = None

    async def open(self) -> None:
        ep = self.endpoint
        port = SerialPort(ep.host, ep.port, lambda data: self._deliver(data, datagram=False))
        try:
            port.open()
        except OSError as e:
            raise LinkError(f"{self.url}: cannot open {ep.host}: {e.strerror or e}{_hint(e, ep)}"
                            " (is the radio plugged in? `ls /dev/serial/by-id/`; permission: the dialout group)") from None
        self._port = port

    def describe(self) -> str:
        return f"serial {self.endpoint.host} at {self.endpoint.port} baud"

    @property
    def connected(self) -> bool:
        return self._port is not None and self._port.connected

    async def close(self) -> None:
        if self._port is not None:
            self._port.close()
            self._port = None

    def _write(self, data: bytes, sysid: int | None) -> None:
        if self._port is None:
            raise LinkError(f"{self.url}: not open")
        self._port.write(data)
