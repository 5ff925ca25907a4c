"""The built-in quadrotor MAVLink simulator.

It is a vehicle: it speaks only MAVLink over UDP or TCP on 127.0.0.1 and does not import
mbc_gcs. Parts: :mod:`sim.quad` (vectorised dynamics), :mod:`sim.autopilots` (a shared
autopilot core and one class per personality, PX4 and ArduPilot, chosen by name; sans-IO),
:mod:`sim.fleet` (one clock for N vehicles), :mod:`sim.server`
(asyncio sockets, faults), :mod:`sim.codec` (pymavlink as a codec), :mod:`sim.cli`.
"""

__all__ = ("__version__",)

__version__ = "0.1.0"
