"""How to fly (:class:`FlightOptions`), the flight's error, and the numbers every part shares."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..link import GCS_COMPID
from ..protocol import mavlink

__all__ = ("GCS_COMPID", "FlightError", "FlightOptions")

LOST_AFTER_S = 3.0
"""A vehicle silent this long [mission s; at least a wall second] is lost and leaves the MBC set."""

MAVSDK_MAX_SPEEDUP = 10.0
"""Dry runs with MAVSDK agents run at most this fast: at 25x MAVSDK's callback thread cannot get
its telemetry into a busy event loop (it drops callbacks; measured, see docs/benchmarks.md)."""

_m = mavlink
STREAMS_HZ = {
    _m.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 20.0, _m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0, _m.MAVLINK_MSG_ID_ATTITUDE: 5.0,
    _m.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 1.0, _m.MAVLINK_MSG_ID_HOME_POSITION: 1.0,
    _m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2.0, _m.MAVLINK_MSG_ID_SYS_STATUS: 1.0, _m.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: 1.0,
    _m.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
}
"""The telemetry a flight asks each vehicle for [Hz by message id]: LOCAL_POSITION_NED 20,
GLOBAL_POSITION_INT 5, ATTITUDE 5, POSITION_TARGET_LOCAL_NED 1, HOME_POSITION 1,
EXTENDED_SYS_STATE 2, SYS_STATUS 1, GPS_GLOBAL_ORIGIN 1, GPS_RAW_INT 1 (PX4 sends several of
these at 50 Hz by default, GPS_RAW_INT at 5 Hz; a fleet does not need it: the fix is checked
before take-off, the position comes from LOCAL_POSITION_NED)."""

TLOG_MAX_DELAY_S = 0.1
"""flight.tlog is flushed this long [wall s] after the first packet not yet flushed, at the
latest (a SIGKILL loses at most that much of it; a flush per packet cost a system call each)."""

REJECTED_TLOG_MAX_BYTES = 50_000_000
"""rejected.tlog (what came in and was dropped) stops growing here: a flood cannot fill the disk."""

GCS_SYSID = 255
"""The ground station's system id (ArduPilot's MAV_GCS_SYSID default)."""

GCS_SYSID_PARAMS = ("MAV_GCS_SYSID", "SYSID_MYGCS")
"""ArduPilot's ground-station id: 4.7 and later, and the name before (only one exists on a vehicle)."""


class FlightError(Exception):
    """The flight cannot start or go on (listed reasons)."""


@dataclass
class FlightOptions:
    """How to fly."""

    dry_run: bool = False
    speedup: float = 20.0
    """Dry runs only: the simulator's (and the mission clock's) speed-up."""
    logs: Path = Path("logs")
    min_agents: int | None = None
    """Fly with at least this many healthy vehicles (default: all)."""
    iterations: int | None = None
    """Override the mission's iteration count."""
    feedforward: bool = True
    """Stream each MBC step as a ramp from the vehicle's position to its target over the
    iteration, with the ramp's velocity as a feed-forward (the vehicle flies the step in its
    iteration); False: the target alone (the vehicle closes on it, about 63 % of a step per
    iteration with a position gain of 1/s)."""
    signing_key: bytes | None = None
    takeoff_alt_m: float = 5.0
    """First climb (dimension 3; dimension 2 climbs to the target altitude)."""
    progress: Callable[[int, int, dict[str, Any]], Any] | None = None
    """Called with (iteration, total, info dict) after every iteration; may return an awaitable,
    which the controller awaits (a slow one stalls the controller and trips its watchdog)."""
    monitor: Callable[[dict[str, Any]], Any] | None = None
    """Called with status snapshots (a dict) about 4 times a wall second: the dashboard."""
    sim_faults: dict[int, Any] = field(default_factory=dict)
    sim_packet_loss: float = 0.0
    """Dry runs: the share of packets every simulated vehicle loses, both ways."""
    sim_wind_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Dry runs: the mean wind [m/s, NED]."""
    sim_gusts_m_s: float = 0.0
    """Dry runs: the gusts' standard deviation [m/s]."""
    sim_noise_m: float = 0.0
    """Dry runs: the position noise's standard deviation [m]."""
    sim_params: dict[str, float] = field(default_factory=dict)
    """Dry runs: parameters every simulated autopilot starts with (``MPC_Z_VEL_MAX_UP``: 2.0)."""
    sim_process: bool = True
    """Dry runs: the simulated fleet in a process of its own (its own core; the mission clock
    shared, held back whenever this side falls behind); False: in the ground station's event
    loop, as before (one core)."""
    sim_lag_s: float = 0.05
    """Dry runs with the fleet in its own process: how far [mission s] the simulation may run
    past the last time this side's event loop looked at the clock (its pulse, every quarter of
    this); ``mbc-gcs fly --sim-lag``. Every wall-time delay of this side (a busy event loop, a
    descheduled process) reaches the vehicles as at most this much mission time: at 0.2 s the
    9-agent dry run converged 3-8 iterations later than at 0.05, the more so at a high speed-up
    or on a busy host (docs/benchmarks.md, "The follower's lag")."""
    stop_action: str | None = None
    """On Ctrl-C / SIGTERM / a stalled controller: land, rtl or hold (default: the mission's
    ``stop_action``)."""
    preflight_timeout_s: float = 120.0
    """How long booting vehicles are waited for (heartbeat, GPS, origin, position) [s, wall]."""
    say: Callable[[str], Any] | None = None
    """Called with lines for the operator (links, what each vehicle waits for); default: log."""
    forward: list[str] = field(default_factory=list)
    """URLs every vehicle packet is forwarded to (QGroundControl, MAVProxy, a logger)."""
    forward_readonly: bool = False
    """Drop what the watchers send instead of passing it to the vehicles."""
    mode: str | None = None
    """central or broadcast (default: the mission's ``controller.mode``)."""
    broadcast_loss: float = 0.0
    """Broadcast-mode dry runs: the probability each vehicle misses a datagram on the shared radio."""
    broadcast_cut: tuple[float, float] | None = None
    """Broadcast-mode dry runs: (start, duration) [mission s after the first iteration] the radio's
    downlink is cut."""
    web: tuple[str, int] | None = None
    """Serve the browser view on (host, port) while the flight runs (port 0: any free port)."""
    web_control: bool = False
    """The browser view's land-all button (does what Ctrl-C does)."""
    web_rate_hz: float = 10.0
    """Snapshots per second the browser view is sent."""
