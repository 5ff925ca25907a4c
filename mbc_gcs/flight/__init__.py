"""The flight: bring-up, take-off, the closed MBC loop over MAVLink, the end action, the log.

A flight is a few parts with one job each, wired together by :func:`~mbc_gcs.flight.run.fly`:

- :mod:`.options`: :class:`FlightOptions`, :class:`FlightError` and the shared numbers.
- :mod:`.context`: the small typed state the parts share: the :class:`~.context.Events`, the
  :class:`~.context.Fleet` (telemetry cache, vehicle interfaces, the MBC set, the frames), the
  :class:`~.context.Targets` the stream sends, the :class:`~.context.Outcome`.
- :mod:`.ingress`: the links, and the checks on everything that arrives (bindings, content
  checks, position gate, rejected counts), forwarding to watchers.
- :mod:`.bringup`: the dry run's simulator, the preflight wait, the take-off.
- :mod:`.streams`: the 1 Hz ground-station heartbeat and the set-point stream, both behind the
  controller's watchdog.
- :mod:`.supervisor`: the state machine per vehicle, lost / failsafe / taken vehicles out of the
  MBC set, the watchdog, the dashboard feed.
- :mod:`.loop`: the MBC iterations.
- :mod:`.end`: land, RTL or hold for everyone.
- :mod:`.record`: the log directory (flight.tlog, rejected.tlog, iterations.jsonl, summary.json).

Why this cut: each part is a unit a reader can follow a value through (a measured position goes
ingress -> cache -> loop -> targets -> streams) and a test can build alone; the old one-class
flight sent every reader back to it from each lower module. ``dry_run`` starts the simulator in
the same process with homes from the mission; everything else is the same path.
"""

from .options import FlightError, FlightOptions
from .run import Flight, fly

__all__ = ("Flight", "FlightError", "FlightOptions", "fly")
