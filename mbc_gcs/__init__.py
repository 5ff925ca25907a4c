"""mbc-gcs: a ground station that flies quadrotor teams through Multi-step Broadcast Control
coverage missions (PX4 offboard, ArduPilot guided), with a built-in MAVLink simulator."""

from __future__ import annotations

__version__ = "0.1.0"

__all__ = ("__version__",)
