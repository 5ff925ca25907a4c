"""Simulated autopilots: a shared core and one class per personality, chosen by name.

- :mod:`sim.autopilots.core`: :class:`Autopilot`, what every personality does (parameters,
  commands and ACKs, set-point acceptance, arming checks, streams, battery, failsafes, telemetry
  packing), and :class:`VehicleConfig`.
- :mod:`sim.autopilots.px4`, :mod:`sim.autopilots.ardupilot`: everything that differs (modes and
  their encodings, arming and take-off rules, frames, fences, failsafes, texts, default streams,
  parameter names). A reader learns one autopilot's rules from its one file.

A personality registers itself with :func:`register`; :func:`create` builds the one a
:class:`VehicleConfig` names. A third personality (an older ArduPilot, INAV) is one new module
that subclasses :class:`Autopilot` and registers a name; nothing else changes.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

from .core import Autopilot, VehicleConfig

__all__ = ("PERSONALITIES", "Autopilot", "VehicleConfig", "create", "register")

PERSONALITIES: dict[str, type[Autopilot]] = {}
"""Personality name -> its class."""

_A = TypeVar("_A", bound=type[Autopilot])


def register(name: str) -> Callable[[_A], _A]:
    """Class decorator: make an :class:`Autopilot` subclass available as ``name``."""

    def deco(cls: _A) -> _A:
        cls.name = name
        PERSONALITIES[name] = cls
        return cls

    return deco


def create(cfg: VehicleConfig, *args: Any, **kwargs: Any) -> Autopilot:
    """The autopilot ``cfg.autopilot`` names (the rest as :class:`Autopilot` takes it)."""
    cls = PERSONALITIES.get(cfg.autopilot)
    if cls is None:
        raise ValueError(f"unknown autopilot personality {cfg.autopilot!r} (known: {', '.join(sorted(PERSONALITIES))})")
    return cls(cfg, *args, **kwargs)


from . import ardupilot, px4  # noqa: E402,F401  (register the personalities)
