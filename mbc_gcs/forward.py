"""Live forwarding: ``fly --forward URL`` lets QGroundControl, MAVProxy or a logger watch a flight.

MAVProxy's ``--out`` semantics: every frame from every vehicle (those the ground station
admitted: bound, checked) goes out to each watcher URL as it arrives, and what a watcher sends
goes to the vehicles, routed by its target system (to every vehicle when it targets none).
Frames a watcher sends under the ground station's own system id are dropped: the vehicles take
that id's heartbeat as proof the ground station is alive (ArduPilot's MAV_GCS_SYSID), and a
watcher must not keep a failsafe from acting after the ground station died (set QGC's own id to
another value, e.g. 254). ``readonly`` drops everything watchers send.

Sends never wait: UDP datagrams that the kernel cannot take are dropped, a TCP watcher that does
not read loses frames beyond a bounded buffer, so a dead or slow watcher never delays the
set-point stream.
"""

from __future__ import annotations

import contextlib
import logging
from collections import Counter
from collections.abc import Callable
from typing import Any

from .link import GCS_COMPID, Link, LinkError, MavCodec, create_link
from .protocol import mavlink

__all__ = ("Forwarder",)

log = logging.getLogger("mbc_gcs").getChild("forward")

_MODE_COMMANDS = frozenset({mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, mavlink.MAV_CMD_NAV_LAND,
                            mavlink.MAV_CMD_COMPONENT_ARM_DISARM})
"""DO_SET_MODE, NAV_RTL, NAV_LAND, ARM_DISARM: a watcher taking a vehicle."""


class Forwarder:
    """Watcher links beside the vehicles' links.

    Args:
        urls: the watchers.
        to_vehicle: sends raw frame bytes towards vehicle ``sysid`` (None: every vehicle).
        vehicle_ids: the mission's system ids.
        readonly: drop what the watchers send.
        gcs_sysid: our own system id.
        on_command: called with (sysid, url) when a watcher sends a vehicle a mode, land, RTL or
            arming command.
    """

    def __init__(self, urls: list[str], to_vehicle: Callable[[bytes, int | None], None], vehicle_ids: set[int],
                 readonly: bool = False, gcs_sysid: int = 255,
                 on_command: Callable[[int, str], None] | None = None) -> None:
        self.urls = list(urls)
        self.to_vehicle = to_vehicle
        self.vehicle_ids = set(vehicle_ids)
        self.readonly = readonly
        self.gcs_sysid = gcs_sysid
        self.on_command = on_command
        self.links: list[Link] = []
        self.forwarded = 0
        """Frames sent to watchers (per watcher: counted once per frame)."""
        self.from_watchers = 0
        self.dropped: Counter[str] = Counter()
        """Frames from watchers not passed on, by reason."""

    async def open(self) -> list[str]:
        """Open every watcher link; returns a line per watcher for the operator.

        Raises:
            LinkError: a watcher URL cannot be opened.
        """
        lines = []
        for url in self.urls:
            link = create_link(url, MavCodec(self.gcs_sysid, GCS_COMPID), self._from_watcher(url))
            await link.open()
            self.links.append(link)
            lines.append(f"forward {url}: {link.describe()}{' (read-only)' if self.readonly else ''}")
        return lines

    def from_vehicle(self, raw: bytes) -> None:
        """A frame from a vehicle: out to every watcher, never waiting."""
        for link in self.links:
            with contextlib.suppress(LinkError, OSError):
                link.send_raw(raw)
        self.forwarded += 1

    def _from_watcher(self, url: str) -> Callable[[Any, float], None]:
        def on_message(msg: Any, now: float) -> None:
            self.from_watchers += 1
            if self.readonly:
                self.dropped["readonly"] += 1
                return
            if msg.get_srcSystem() == self.gcs_sysid:
                self.dropped["gcs_sysid"] += 1
                return
            target = getattr(msg, "target_system", 0) or None
            if target is not None and target not in self.vehicle_ids:
                self.dropped["unknown_target"] += 1
                return
            kind = msg.get_type()
            cmd = getattr(msg, "command", None) if kind in ("COMMAND_LONG", "COMMAND_INT") else None
            if target is not None and self.on_command and (kind == "SET_MODE" or cmd in _MODE_COMMANDS):
                self.on_command(target, url)
            self.to_vehicle(bytes(msg.get_msgbuf()), target)

        return on_message

    async def close(self) -> None:
        for link in self.links:
            with contextlib.suppress(Exception):
                await link.close()
        self.links = []
