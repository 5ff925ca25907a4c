"""A serial line made of two pseudo-terminals joined back to back (what socat's pty,link does): each
end is a real tty device that pyserial opens, and bytes written at one end come out at the other."""

from __future__ import annotations

import os
import select
import threading
from pathlib import Path


class PtyLine:
    """Two tty devices joined by a thread. ``a`` and ``b`` are stable symlinks to the devices
    (``relink`` swaps the ``b`` side for a new device, as a USB radio unplugged and plugged back)."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.a = folder / "tty-a"
        self.b = folder / "tty-b"
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._ma, self._sa = os.openpty()
        self._mb, self._sb = os.openpty()
        self._link(self.a, self._sa)
        self._link(self.b, self._sb)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    @staticmethod
    def _link(path: Path, slave_fd: int) -> None:
        tmp = path.with_suffix(".new")
        tmp.unlink(missing_ok=True)
        tmp.symlink_to(os.ttyname(slave_fd))
        tmp.replace(path)

    def _run(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                ma, mb = self._ma, self._mb
            try:
                r, _, _ = select.select([ma, mb], [], [], 0.05)
            except (OSError, ValueError):
                continue
            for src in r:
                dst = mb if src == ma else ma
                try:
                    data = os.read(src, 65536)
                    os.write(dst, data)
                except OSError:
                    pass  # an end is away (being swapped): the bytes are lost, as on a radio

    def relink_b(self) -> None:
        """The ``b`` device disappears (its holders get an error) and a new one takes its name."""
        new_m, new_s = os.openpty()
        with self._lock:
            old_m, old_s = self._mb, self._sb
            self._mb, self._sb = new_m, new_s
        self._link(self.b, new_s)
        os.close(old_m)
        os.close(old_s)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        for fd in (self._ma, self._sa, self._mb, self._sb):
            try:
                os.close(fd)
            except OSError:
                pass
