"""Telemetry logs in the standard .tlog format (what MAVProxy, QGC and pymavlink read).

Each record is an 8-byte big-endian microsecond Unix timestamp followed by one raw MAVLink
packet. The low two bits of the timestamp carry the link number; like MAVProxy, packets the
ground station sent are written with link 3, received ones with link 0. The writer flushes after
every record, so a crash loses at most the packet being written; or, with ``max_delay_s``, at
most that long after the packet was written (a flight's: 0.1 s, a write system call per tenth of
a second instead of one per packet).
"""

from __future__ import annotations

import struct
import time
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

__all__ = ("TlogWriter",)

_STAMP = struct.Struct(">Q")


class TlogWriter:
    """Appends packets to a .tlog file.

    Args:
        path: the file (created, with its folder).
        clock: the wall clock in seconds (injectable for tests).
        flush_every: flush after this many records (1: every record).
        max_delay_s: or instead, flush when the oldest record not flushed is this old [wall s]
            (the owner calls :meth:`flush` that often when there is no traffic).
    """

    def __init__(self, path: str | Path, clock: Callable[[], float] = time.time, flush_every: int = 1,
                 max_delay_s: float = 0.0) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f: BinaryIO | None = open(self.path, "ab")
        self._clock = clock
        self._flush_every = max(1, flush_every)
        self._pending = 0
        self._max_delay_s = max_delay_s
        self._first_pending = 0.0
        self._last_us = 0
        self.records = 0
        self.bytes = 0
        """Bytes written so far."""

    def write(self, packet: bytes, outgoing: bool, flush: bool = True) -> None:
        """Append one packet (received: link 0; sent: link 3). ``flush=False``: the caller flushes
        (:meth:`flush`) after a batch, e.g. once per datagram."""
        if self._f is None:
            return
        us = int(self._clock() * 1e6)
        us = max(us, self._last_us)  # never backwards
        self._last_us = us
        stamp = (us & ~3) | (3 if outgoing else 0)
        self._f.write(_STAMP.pack(stamp) + packet)
        self.records += 1
        self.bytes += 8 + len(packet)
        if not self._pending:
            self._first_pending = time.monotonic()
        self._pending += 1
        if flush and (self._max_delay_s > 0 or self._pending >= self._flush_every):
            self.flush()

    def flush(self, force: bool = False) -> None:
        """Flush what was written without flushing (with ``max_delay_s``: once it is due, or
        ``force``)."""
        if self._f is None or not self._pending:
            return
        if self._max_delay_s > 0 and not force and time.monotonic() - self._first_pending < self._max_delay_s:
            return
        self._f.flush()
        self._pending = 0

    def close(self) -> None:
        """Flush and close."""
        if self._f is not None:
            self._f.flush()
            self._f.close()
            self._f = None

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
