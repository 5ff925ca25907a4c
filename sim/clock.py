"""The simulation clock, and the same clock shared with a process beside the simulator.

:class:`SimClock` is the simulator's time: speed-up x wall time, standing still while the
physics cannot keep up. A dry run's ground station follows it. In one process it reads the
object; with the simulator in a process of its own (:mod:`sim.process`) the two share a
:class:`ClockBoard`, a few doubles in a file mapping:

- the simulator writes its clock's state (``t0``, ``bound``, ``lost_s``) and reads the
  follower's pulse: the follower's time when its event loop last ran. Its clock also stands
  still more than ``follower_lag_s`` past the pulse (:class:`SharedSimClock`), so a ground
  station that cannot keep up (a busy or blocked event loop, a starved process) slows the
  simulation down instead of seeing whole simulated seconds go by between two of its looks.
- the follower (:class:`FollowerClock`) computes the same reading from the same numbers and
  writes its pulse.

The two processes read ``time.monotonic()`` (one system clock on Linux and macOS: the same
timeline in both). Each double is written by one side only, with one aligned 8-byte store;
a reader that sees one value new and another old computes a time a little early, never late,
and readings are kept from going back.
"""

from __future__ import annotations

import contextlib
import math
import mmap
import os
import tempfile
import time

__all__ = ("ClockBoard", "FollowerClock", "SharedSimClock", "SimClock")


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

    def limit(self) -> float:
        """The time the clock stands still at now."""
        return self.bound

    def now(self) -> float:
        t = (time.monotonic() - self.t0) * self.speedup
        limit = self.limit()
        if t > limit:
            self.t0 += (t - limit) / self.speedup
            self.lost_s += t - limit
            return limit
        return t

    def held(self) -> bool:
        """The clock stands still for someone other than the physics (see SharedSimClock)."""
        return False

    def wall(self, sim_seconds: float) -> float:
        """Wall seconds for a span of simulation time."""
        return sim_seconds / self.speedup


class ClockBoard:
    """The shared numbers: a file mapping of a few doubles (see the module's docstring).

    The creating side (:meth:`create`) makes the file; the other opens it by path, after which
    the creator may remove the name (the mapping lives on in both processes).
    """

    T0, BOUND, LOST, SPEEDUP, PULSE = range(5)
    _SIZE = 64

    def __init__(self, path: str) -> None:
        self.path = path
        fd = os.open(path, os.O_RDWR)
        try:
            self._mm = mmap.mmap(fd, self._SIZE)
        finally:
            os.close(fd)
        self.d = memoryview(self._mm).cast("d")
        """The doubles, indexed by T0, BOUND, LOST, SPEEDUP, PULSE."""

    @classmethod
    def create(cls, speedup: float) -> ClockBoard:
        """A new board in the temporary directory (no follower pulse yet: unbounded)."""
        fd, path = tempfile.mkstemp(prefix="mbc-sim-clock-")
        try:
            os.write(fd, bytes(cls._SIZE))
        finally:
            os.close(fd)
        board = cls(path)
        board.d[cls.T0] = time.monotonic()
        board.d[cls.BOUND] = math.inf
        board.d[cls.SPEEDUP] = speedup
        board.d[cls.PULSE] = math.inf
        return board

    def unlink(self) -> None:
        """Remove the file's name (both mappings stay valid)."""
        with contextlib.suppress(OSError):
            os.unlink(self.path)

    def close(self) -> None:
        self.d.release()
        self._mm.close()


class SharedSimClock(SimClock):
    """The simulator's clock, published on a board; it also stands still ``follower_lag_s``
    past the follower's last pulse (an infinite pulse: no follower)."""

    def __init__(self, speedup: float, board: ClockBoard, follower_lag_s: float) -> None:
        self.board = board
        self.follower_lag_s = follower_lag_s
        self._held = False
        super().__init__(speedup)
        board.d[ClockBoard.SPEEDUP] = speedup
        board.d[ClockBoard.T0] = self.t0
        board.d[ClockBoard.LOST] = 0.0

    @property
    def bound(self) -> float:
        return self._bound

    @bound.setter
    def bound(self, value: float) -> None:
        self._bound = value
        self.board.d[ClockBoard.BOUND] = value

    def limit(self) -> float:
        follower = self.board.d[ClockBoard.PULSE] + self.follower_lag_s
        self._held = follower < self._bound
        return min(self._bound, follower)

    def now(self) -> float:
        t0 = self.t0
        t = super().now()
        if self.t0 != t0:
            self.board.d[ClockBoard.T0] = self.t0
            self.board.d[ClockBoard.LOST] = self.lost_s
        return t

    def held(self) -> bool:
        return self._held


class FollowerClock:
    """The simulator's clock read in another process, from its board: the same reading as
    :meth:`SharedSimClock.now` there. :meth:`pulse` tells the simulator how far this side has
    got (call it from the event loop, often: see :mod:`sim.process`)."""

    def __init__(self, board: ClockBoard, follower_lag_s: float) -> None:
        self.board = board
        self.follower_lag_s = follower_lag_s
        self.speedup = board.d[ClockBoard.SPEEDUP]
        self._last = 0.0
        self._pulse = math.inf
        self._final_lost: float | None = None

    def now(self) -> float:
        if self._final_lost is not None:  # detached: runs on unbounded from the last reading
            return self._last + (time.monotonic() - self._detached_at) * self.speedup
        d = self.board.d
        t = min((time.monotonic() - d[ClockBoard.T0]) * self.speedup, d[ClockBoard.BOUND], self._pulse + self.follower_lag_s)
        if t > self._last:
            self._last = t
        return self._last

    def pulse(self) -> None:
        """This side's event loop ran at the current time: the simulator may go on to a lag past it."""
        self._pulse = self.now()
        self.board.d[ClockBoard.PULSE] = self._pulse

    def release(self) -> None:
        """Stop holding the simulator back (this side stops pulsing)."""
        self._pulse = math.inf
        self.board.d[ClockBoard.PULSE] = math.inf

    @property
    def lost_s(self) -> float:
        """Simulated seconds the clock stood still so far."""
        return self._final_lost if self._final_lost is not None else float(self.board.d[ClockBoard.LOST])

    def detach(self, lost_s: float | None = None) -> None:
        """The simulator has stopped: keep its last numbers and run on unbounded (as a stopped
        server's clock does)."""
        if self._final_lost is None:
            self.now()
            self._final_lost = self.lost_s if lost_s is None else lost_s
            self._detached_at = time.monotonic()
