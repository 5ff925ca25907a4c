"""A simulated fleet in a process of its own, its clock shared with the caller's.

:class:`FleetProcess` starts ``python -m sim.process`` (this module), hands it the fleet's
configuration on its standard input, and follows its clock (:class:`~sim.clock.FollowerClock`).
The physics, the autopilots and the simulator's sockets then run on one core and the caller (a
dry run's ground station) on another. The caller's event loop pulses the shared clock each time it is about to wait
for I/O (it has done all it had to do: :func:`pulse_before_waiting`) and every
``follower_lag_s / 4`` simulated seconds; the simulation stands still ``follower_lag_s`` past
the last pulse, so a caller that falls behind slows the simulation instead of missing it. (A
timer alone pulses too seldom at a high speed-up: asyncio waits at least a millisecond, 40
simulated milliseconds at 40x.)

The child's life line is its standard input: ``stop`` (or the end of the file, when the caller
dies) stops the fleet and closes its sockets. It ignores the terminal's Ctrl-C, which is the
caller's to handle (a dry run lands its vehicles first).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import os
import pickle
import signal
import subprocess
import sys
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from .clock import ClockBoard, FollowerClock

__all__ = ("FleetProcess",)

log = logging.getLogger("sim")

START_TIMEOUT_S = 60.0
"""Wall seconds the child may take to import, bind its ports and say where they are."""
STOP_TIMEOUT_S = 10.0


class FleetProcess:
    """A :class:`~sim.server.FleetServer` in a child process, with the same ``start``/``stop``,
    ``clock`` (here the follower's), ``ports``, ``sent`` and ``received`` (the last two known
    after :meth:`stop`).

    Args:
        cfg: the fleet (:class:`~sim.fleet.FleetConfig`).
        follower_lag_s: how far [simulated s] the simulation may run past this side's last
            pulse.
        log_level: the child's logging level (its lines go to this process's standard error).
        **server: the other :class:`~sim.server.FleetServer` arguments (speedup, layout,
            signing_key, faults, ...).
    """

    def __init__(self, cfg: Any, *, follower_lag_s: float = 0.2, log_level: int = logging.WARNING, **server: Any) -> None:
        if not follower_lag_s > 0:
            raise ValueError("follower_lag_s must be positive")
        self.cfg = cfg
        self.server = server
        self.follower_lag_s = follower_lag_s
        self.log_level = log_level
        self.speedup = float(server.get("speedup", 1.0))
        self.clock: FollowerClock | None = None
        self.ports: list[int] = []
        n = len(cfg.vehicles)
        self.sent = [0] * n
        self.received = [0] * n
        self._proc: subprocess.Popen[bytes] | None = None
        self._board: ClockBoard | None = None
        self._pulse: asyncio.Task[None] | None = None
        self._unhook: Callable[[], None] | None = None
        self.exited: int | None = None
        """The child's exit code if it died before :meth:`stop`."""

    async def start(self) -> None:
        """Start the child and wait for its ports.

        Raises:
            OSError: the child could not start, bind its endpoints or answer in time (the
                child's reason in the message).
        """
        try:
            board = self._board = ClockBoard.create(self.speedup)
        except OSError as e:
            raise OSError(f"simulator process: cannot share its clock (a file in {tempfile.gettempdir()}): {e}") from None
        spec = {"cfg": self.cfg, "server": self.server, "clock_path": board.path, "follower_lag_s": self.follower_lag_s,
                "log_level": self.log_level}
        env = dict(os.environ)
        here = str(Path(__file__).resolve().parent.parent)  # this very sim package, whatever the child's path
        env["PYTHONPATH"] = here + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        try:
            data = pickle.dumps(spec)
            self._proc = subprocess.Popen([sys.executable, "-m", "sim.process"], stdin=subprocess.PIPE,
                                          stdout=subprocess.PIPE, env=env, start_new_session=True)
        except (OSError, pickle.PicklingError) as e:
            self._drop_board()
            raise OSError(f"simulator process: cannot start it: {e}") from None
        try:
            reply = await asyncio.wait_for(asyncio.to_thread(self._hello, data), START_TIMEOUT_S)
        except BaseException as e:
            self._kill()
            self._drop_board()
            if isinstance(e, TimeoutError):
                raise OSError(f"simulator process: no answer in {START_TIMEOUT_S:.0f} s") from None
            raise
        ports = reply.get("ports")
        if "error" in reply or not _ints(ports, len(self.sent)):
            self._kill()
            self._drop_board()
            raise OSError(f"simulator process: {reply.get('error', reply)}")
        board.unlink()  # mapped by both: the name is no longer needed
        self.ports = list(reply["ports"])
        self.clock = FollowerClock(board, self.follower_lag_s)
        self._unhook = pulse_before_waiting(asyncio.get_running_loop(), self.clock.pulse)
        self._pulse = asyncio.create_task(self._pulses(), name="sim-clock-pulse")

    def _hello(self, data: bytes) -> dict[str, Any]:
        """(A worker thread.) Send the spec, read the first line back."""
        proc = self._proc
        assert proc is not None and proc.stdin is not None and proc.stdout is not None
        try:
            proc.stdin.write(data)
            proc.stdin.flush()
        except OSError:
            pass  # the child died: its (empty) answer says so
        line = proc.stdout.readline()
        try:
            reply = json.loads(line)
        except ValueError:
            code = proc.poll()
            return {"error": f"exited (code {code})" if code is not None else f"unreadable answer {line[:80]!r}"}
        return reply if isinstance(reply, dict) else {"error": f"unreadable answer {line[:80]!r}"}

    async def _pulses(self) -> None:
        """Pulse the shared clock; if the child dies (killed, crashed), let the clock run on by
        itself: its board would stand still for ever, and with it every timer of the caller
        (which then finds its vehicles silent, as it would real ones that fell out of the sky)."""
        clock, proc = self.clock, self._proc
        assert clock is not None and proc is not None
        period_wall = self.follower_lag_s / 4 / self.speedup
        while (code := proc.poll()) is None:
            clock.pulse()
            await asyncio.sleep(period_wall)
        clock.detach()
        self.exited = code
        log.error("simulator process: exited unexpectedly (code %s); its vehicles are gone", code)

    async def stop(self) -> None:
        """Stop the fleet (its sockets closed) and the child; the clock runs on unbounded."""
        if self._unhook is not None:
            self._unhook()
            self._unhook = None
        if self._pulse is not None:
            self._pulse.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._pulse
            self._pulse = None
        if self.clock is not None:
            self.clock.release()
        final: dict[str, Any] = {}
        if self._proc is not None and self._proc.poll() is None:
            try:
                final = await asyncio.wait_for(asyncio.to_thread(self._goodbye), STOP_TIMEOUT_S)
            except TimeoutError:
                log.warning("simulator process: no answer to stop in %.0f s; killed", STOP_TIMEOUT_S)
        self._kill()
        if _ints(final.get("sent"), len(self.sent)) and _ints(final.get("received"), len(self.sent)):
            self.sent, self.received = list(final["sent"]), list(final["received"])
        if self.clock is not None:
            lost = final.get("lost_s")
            self.clock.detach(float(lost) if isinstance(lost, (int, float)) and math.isfinite(lost) else None)
        self._drop_board()

    def _goodbye(self) -> dict[str, Any]:
        """(A worker thread.) Ask the child to stop; its last line has its counters."""
        proc = self._proc
        assert proc is not None and proc.stdin is not None and proc.stdout is not None
        try:
            proc.stdin.write(b"stop\n")
            proc.stdin.flush()
        except OSError:
            return {}
        for line in proc.stdout:
            with contextlib.suppress(ValueError):
                reply = json.loads(line)
                if isinstance(reply, dict) and "lost_s" in reply:
                    return reply
        return {}

    def _kill(self) -> None:
        proc, self._proc = self._proc, None
        if proc is None:
            return
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        for pipe in (proc.stdin, proc.stdout):
            if pipe is not None:
                with contextlib.suppress(OSError):
                    pipe.close()

    def _drop_board(self) -> None:
        board = self._board
        if board is None:
            return
        board.unlink()
        board.close()  # the follower, detached, no longer reads it
        self._board = None

    async def __aenter__(self) -> FleetProcess:
        await self.start()
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.stop()


def _ints(value: Any, n: int) -> bool:
    """``value`` is a list of ``n`` non-negative integers (what the child says is checked before
    it is used)."""
    return isinstance(value, list) and len(value) == n and all(type(v) is int and v >= 0 for v in value)


# -- the child -------------------------------------------------------------------------------
async def _serve(spec: dict[str, Any]) -> int:
    from .server import FleetServer

    board = ClockBoard(spec["clock_path"])
    server = FleetServer(spec["cfg"], clock_board=board, follower_lag_s=spec["follower_lag_s"], **spec["server"])
    try:
        await server.start()
    except (OSError, ValueError) as e:
        print(json.dumps({"error": (e.strerror if isinstance(e, OSError) else None) or str(e)}), flush=True)
        return 1
    print(json.dumps({"ports": server.ports}), flush=True)
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()

    def wait_for_stop() -> None:  # a line ("stop") or the end of the file (the caller died)
        sys.stdin.buffer.readline()
        with contextlib.suppress(RuntimeError):  # the loop has already ended
            loop.call_soon_threadsafe(stop.set)

    threading.Thread(target=wait_for_stop, name="sim-stdin", daemon=True).start()
    await stop.wait()
    await server.stop()
    print(json.dumps({"lost_s": server.clock.lost_s, "sent": server.sent, "received": server.received}), flush=True)
    board.close()
    return 0

def pulse_before_waiting(loop: asyncio.AbstractEventLoop, pulse: Callable[[], None]) -> Callable[[], None] | None:
    """Call ``pulse`` each time ``loop`` is about to wait for I/O (before its selector's
    ``select``): the loop has run everything that was ready, so its side has caught up with the
    clock. Returns the undo, or None for a loop without a selector (another event loop
    implementation: the periodic pulse then does alone). Several hooks on one loop run in turn."""
    selector = getattr(loop, "_selector", None)  # asyncio's selector event loops (CPython's default)
    select = getattr(selector, "select", None)
    if selector is None or select is None:
        return None
    hooks: list[Callable[[], None]] | None = getattr(selector, "_mbc_pulse_hooks", None)
    if hooks is None:
        hooks = []
        original = select

        def hooked(timeout: float | None = None) -> Any:
            for hook in list(hooks):
                hook()
            return original(timeout)

        selector._mbc_pulse_hooks = hooks
        selector.select = hooked
    hooks.append(pulse)

    def undo() -> None:
        with contextlib.suppress(ValueError):
            hooks.remove(pulse)

    return undo


def main() -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the caller's Ctrl-C: it stops us when it is ready
    try:
        spec = pickle.load(sys.stdin.buffer)  # noqa: S301 - our own parent's data, on our own pipe
    except (EOFError, pickle.UnpicklingError, AttributeError, ImportError) as e:
        print(json.dumps({"error": f"no usable fleet on standard input ({e})"}), flush=True)
        return 2
    logging.basicConfig(level=spec.get("log_level", logging.WARNING), format="%(levelname)s %(name)s: %(message)s",
                        stream=sys.stderr)
    logging.getLogger("pymavlink").setLevel(logging.WARNING)
    return asyncio.run(_serve(spec))


if __name__ == "__main__":
    sys.exit(main())
