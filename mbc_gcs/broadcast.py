"""The broadcast wire format (issue 14): one message per iteration for the whole fleet.

In broadcast mode the ground station sends, per iteration, what every agent needs and nothing per
agent: the iteration, the gains used (a and c after annealing), the K broadcast values sigma^(k),
the set of active agents, and the targets the safety filter (or a relocation) changed. Each agent
turns that into its own step with its own perturbations. The message travels in MAVLink TUNNEL
frames (id 385, target system 0) with a payload type from the private range, split over as many
frames as it needs; an agent answers with one report frame per iteration. docs/broadcast.md is the
specification; this module is its one implementation on this side: pure bytes in, bytes out, no
sockets, no clock.

Nothing that arrives is trusted: every frame is checked (version, kind, sizes, index), the frames
of one broadcast are tied together by the iteration and a CRC-32 of the whole body, and the body
is decoded only when complete and its CRC matches; numbers must be finite, counts must fit.
:class:`Assembler` hands out a broadcast only when it is complete and newer than the last one it
handed out (stale and partial ones are counted and dropped).
"""

from __future__ import annotations

import math
import struct
import zlib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

from .protocol import MessageSpec

__all__ = (
    "BROADCAST_PAYLOAD_TYPE",
    "FRAME_PAYLOAD_MAX",
    "REPORT_PAYLOAD_TYPE",
    "Assembler",
    "Broadcast",
    "BroadcastError",
    "Override",
    "Report",
    "decode_body",
    "decode_report",
    "encode_body",
    "encode_report",
    "frames",
    "report_message",
    "tunnel_messages",
)

VERSION = 1
BROADCAST_PAYLOAD_TYPE = 0xBC01
"""TUNNEL payload_type of a broadcast frame (private range: above 32767)."""
REPORT_PAYLOAD_TYPE = 0xBC02
"""TUNNEL payload_type of an agent's report."""
FRAME_PAYLOAD_MAX = 128
"""TUNNEL's payload field [bytes]."""

_HEADER = struct.Struct("<BIIBB")  # version, iteration, crc32 of the body, frame index, frame count
_CHUNK = FRAME_PAYLOAD_MAX - _HEADER.size
MAX_FRAMES = 64
"""Most frames one broadcast may take (7,424 bytes of body): more is refused as malformed."""
MAX_K = 900
"""Most broadcast values one message may carry."""
MAX_PENDING = 4
"""Unfinished broadcasts an assembler keeps at once (more: the oldest is dropped)."""

_BODY_HEAD = struct.Struct("<ddH")  # a, c, K
_OVERRIDE = struct.Struct("<BBddd")  # agent id, kind, target x, y, z (mission ENU) [m]
_REPORT = struct.Struct("<BIBB15d")
# version, iteration, agent id, status, then x y z each of: the position used, the target, the step,
# the smoothing state before the step (previous step, smoothed goal; NaN goal: none yet)

OVERRIDE_SAFETY = 1
"""The safety filter changed this agent's target."""
OVERRIDE_RELOCATION = 2
"""The agent relocates: its target comes from the ground station (docs/algorithm.md section 6)."""

REPORT_APPLIED = 0
"""The agent applied its step for the iteration."""
REPORT_HOLDING = 1
"""The agent holds (no valid broadcast for two periods, or it is not active)."""


class BroadcastError(ValueError):
    """A frame or a body that does not follow docs/broadcast.md."""


@dataclass(frozen=True)
class Override:
    """A target the ground station set for one agent."""

    agent_id: int
    kind: int
    """:data:`OVERRIDE_SAFETY` or :data:`OVERRIDE_RELOCATION`."""
    target_enu: tuple[float, float, float]
    """The commanded position [m, mission ENU]."""


@dataclass(frozen=True)
class Broadcast:
    """What one iteration's broadcast carries."""

    iteration: int
    a: float
    """Step gain a(t), with the annealing scale."""
    c: float
    """Probe size c(t) [m]."""
    sigma: tuple[float, ...]
    """The broadcast values sigma^(0..K-1) (normalised J differences) [m^2]."""
    active: frozenset[int]
    """Ids of the agents that take part in this iteration (the others hold)."""
    overrides: tuple[Override, ...] = ()


@dataclass(frozen=True)
class Report:
    """An agent's answer: which iteration it applied and what it commanded."""

    iteration: int
    agent_id: int
    status: int
    """:data:`REPORT_APPLIED` or :data:`REPORT_HOLDING`."""
    position_enu: tuple[float, float, float]
    """The position the agent computed its step from [m, mission ENU] (its own measurement)."""
    target_enu: tuple[float, float, float]
    """The position it commanded [m, mission ENU]."""
    step_enu: tuple[float, float, float]
    """The step it applied [m]."""
    velocity_enu: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Its smoothing state before the step: the previous step it applied [m] (z 0 in the plane)."""
    goal_enu: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    """Its smoothing state before the step: the smoothed goal (target-mode smoothing) [m]; all
    NaN: none yet. With the two, the ground station recomputes the step from the report alone."""


def _finite(values: Iterable[float], what: str) -> None:
    for v in values:
        if not math.isfinite(v):
            raise BroadcastError(f"{what} is not finite")


def encode_body(b: Broadcast) -> bytes:
    """The body of a broadcast (docs/broadcast.md, "Body")."""
    if not 0 <= b.iteration < 2**32:
        raise BroadcastError(f"iteration {b.iteration} does not fit 32 bits")
    if len(b.sigma) > MAX_K:
        raise BroadcastError(f"{len(b.sigma)} broadcast values: at most {MAX_K}")
    _finite((b.a, b.c, *b.sigma), "a gain or a broadcast value")
    ids = sorted(b.active)
    if ids and not (1 <= ids[0] and ids[-1] <= 255):
        raise BroadcastError("agent ids are 1 to 255")
    n_bytes = (ids[-1] + 7) // 8 if ids else 0
    bitmap = bytearray(n_bytes)
    for i in ids:
        bitmap[(i - 1) // 8] |= 1 << ((i - 1) % 8)
    out = bytearray(_BODY_HEAD.pack(b.a, b.c, len(b.sigma)))
    out += struct.pack(f"<{len(b.sigma)}d", *b.sigma)
    out += struct.pack("<B", n_bytes) + bitmap
    if len(b.overrides) > 255:
        raise BroadcastError("at most 255 overrides")
    out += struct.pack("<B", len(b.overrides))
    for o in b.overrides:
        if not 1 <= o.agent_id <= 255 or o.kind not in (OVERRIDE_SAFETY, OVERRIDE_RELOCATION):
            raise BroadcastError(f"override for agent {o.agent_id} of kind {o.kind}: invalid")
        _finite(o.target_enu, f"agent {o.agent_id}'s override")
        out += _OVERRIDE.pack(o.agent_id, o.kind, *o.target_enu)
    if len(out) > MAX_FRAMES * _CHUNK:
        raise BroadcastError(f"a body of {len(out)} bytes takes more than {MAX_FRAMES} frames")
    return bytes(out)


def decode_body(iteration: int, body: bytes) -> Broadcast:
    """A broadcast from its iteration and body; :class:`BroadcastError` if malformed."""
    try:
        a, c, k = _BODY_HEAD.unpack_from(body, 0)
        pos = _BODY_HEAD.size
        if k > MAX_K:
            raise BroadcastError(f"{k} broadcast values: at most {MAX_K}")
        sigma = struct.unpack_from(f"<{k}d", body, pos)
        pos += 8 * k
        (n_bytes,) = struct.unpack_from("<B", body, pos)
        pos += 1
        bitmap = body[pos:pos + n_bytes]
        if len(bitmap) != n_bytes:
            raise BroadcastError("the active set is cut short")
        pos += n_bytes
        active = frozenset(8 * j + bit + 1 for j, byte in enumerate(bitmap) for bit in range(8) if byte >> bit & 1)
        (n_over,) = struct.unpack_from("<B", body, pos)
        pos += 1
        overrides = []
        for _ in range(n_over):
            aid, kind, x, y, z = _OVERRIDE.unpack_from(body, pos)
            pos += _OVERRIDE.size
            if aid == 0 or kind not in (OVERRIDE_SAFETY, OVERRIDE_RELOCATION):
                raise BroadcastError(f"override for agent {aid} of kind {kind}: invalid")
            _finite((x, y, z), f"agent {aid}'s override")
            overrides.append(Override(aid, kind, (x, y, z)))
    except struct.error as e:
        raise BroadcastError(f"the body is cut short ({e})") from None
    if pos != len(body):
        raise BroadcastError(f"{len(body) - pos} bytes after the body's end")
    _finite((a, c, *sigma), "a gain or a broadcast value")
    ids = [o.agent_id for o in overrides]
    if len(set(ids)) != len(ids):
        raise BroadcastError("two overrides for one agent")
    return Broadcast(iteration=iteration, a=a, c=c, sigma=tuple(sigma), active=active, overrides=tuple(overrides))


def frames(b: Broadcast) -> list[bytes]:
    """The TUNNEL payloads (each at most 128 bytes) that carry ``b``."""
    body = encode_body(b)
    crc = zlib.crc32(body)
    chunks = [body[i:i + _CHUNK] for i in range(0, len(body), _CHUNK)] or [b""]
    return [_HEADER.pack(VERSION, b.iteration, crc, k, len(chunks)) + chunk for k, chunk in enumerate(chunks)]


def _tunnel(payload_type: int, payload: bytes, target_system: int = 0) -> MessageSpec:
    return ("tunnel", {"target_system": target_system, "target_component": 0, "payload_type": payload_type,
                       "payload_length": len(payload), "payload": list(payload.ljust(FRAME_PAYLOAD_MAX, b"\0"))})


def tunnel_messages(b: Broadcast) -> list[MessageSpec]:
    """``b`` as TUNNEL messages to every system (target system 0), ready for the link's encoder."""
    return [_tunnel(BROADCAST_PAYLOAD_TYPE, p) for p in frames(b)]


def encode_report(r: Report) -> bytes:
    """An agent's report as one TUNNEL payload."""
    if not 0 <= r.iteration < 2**32 or not 1 <= r.agent_id <= 255 or r.status not in (REPORT_APPLIED, REPORT_HOLDING):
        raise BroadcastError("a report needs an iteration, an agent id 1-255 and a known status")
    _finite((*r.position_enu, *r.target_enu, *r.step_enu, *r.velocity_enu), "a report's position, target, step or state")
    _goal_ok(r.goal_enu)
    return _REPORT.pack(VERSION, r.iteration, r.agent_id, r.status, *r.position_enu, *r.target_enu, *r.step_enu,
                        *r.velocity_enu, *r.goal_enu)


def _goal_ok(goal: Sequence[float]) -> None:
    """A smoothed goal is three finite numbers or three NaN (none yet)."""
    if not all(math.isnan(v) for v in goal) and not all(math.isfinite(v) for v in goal):
        raise BroadcastError("a report's goal is three finite numbers or none")


def decode_report(payload: bytes) -> Report:
    """A report from its TUNNEL payload; :class:`BroadcastError` if malformed."""
    if len(payload) != _REPORT.size:
        raise BroadcastError(f"a report is {_REPORT.size} bytes, not {len(payload)}")
    version, it, aid, status, *vals = _REPORT.unpack(payload)
    if version != VERSION:
        raise BroadcastError(f"report version {version}, expected {VERSION}")
    if aid == 0 or status not in (REPORT_APPLIED, REPORT_HOLDING):
        raise BroadcastError(f"report from agent {aid} with status {status}: invalid")
    _finite(vals[:12], "a report's position, target, step or state")
    _goal_ok(vals[12:])
    px, py, pz, tx, ty, tz, sx, sy, sz, vx, vy, vz, gx, gy, gz = vals
    return Report(iteration=it, agent_id=aid, status=status, position_enu=(px, py, pz), target_enu=(tx, ty, tz),
                  step_enu=(sx, sy, sz), velocity_enu=(vx, vy, vz), goal_enu=(gx, gy, gz))


def report_message(r: Report, target_system: int = 0) -> MessageSpec:
    """``r`` as a TUNNEL message (to the ground station's system id, or 0)."""
    return _tunnel(REPORT_PAYLOAD_TYPE, encode_report(r), target_system)


@dataclass
class Assembler:
    """Collects broadcast frames and hands out complete, current broadcasts.

    A broadcast is handed out once, when every frame of it arrived (in any order) and the body's
    CRC matches, and only if it is newer than the last one handed out. Frames of an older
    iteration are stale; when frames of a newer iteration arrive, unfinished older ones are
    dropped as partial. Every refusal is counted in :attr:`refused` by reason.
    """

    last: int = -1
    """The iteration of the last broadcast handed out (-1: none yet)."""
    refused: dict[str, int] = field(default_factory=dict)
    _parts: dict[tuple[int, int], tuple[int, dict[int, bytes]]] = field(default_factory=dict)
    """Unfinished broadcasts by (iteration, CRC): their frame count and the parts there by index."""

    def _refuse(self, why: str) -> None:
        self.refused[why] = self.refused.get(why, 0) + 1

    def feed(self, payload_type: int, payload: bytes | Sequence[int]) -> Broadcast | None:
        """One TUNNEL frame (its payload_type and its payload, cut to payload_length); returns a
        broadcast when this frame completes one."""
        if payload_type != BROADCAST_PAYLOAD_TYPE:
            return None
        data = bytes(payload)
        if len(data) < _HEADER.size or len(data) > FRAME_PAYLOAD_MAX:
            self._refuse("malformed")
            return None
        version, it, crc, index, count = _HEADER.unpack_from(data, 0)
        if version != VERSION or count == 0 or count > MAX_FRAMES or index >= count:
            self._refuse("malformed")
            return None
        if it <= self.last:
            self._refuse("stale")
            return None
        key = (it, crc)
        known = self._parts.get(key)
        if known is not None and known[0] != count:
            self._refuse("malformed")
            return None
        # frames of a newer iteration make the unfinished older ones partial
        for old in [k for k in self._parts if k[0] < it]:
            self._drop(old, "partial")
        if known is None and len(self._parts) >= MAX_PENDING:  # a flood of one iteration's variants
            self._drop(next(iter(self._parts)), "partial")
        parts = self._parts.setdefault(key, (count, {}))[1]
        parts[index] = data[_HEADER.size:]
        if len(parts) < count:
            return None
        body = b"".join(parts[k] for k in range(count))
        del self._parts[key]
        if zlib.crc32(body) != crc:
            self._refuse("crc")
            return None
        try:
            b = decode_body(it, body)
        except BroadcastError:
            self._refuse("malformed")
            return None
        # a complete broadcast: any other (same iteration, other crc) one is moot
        for other in [k for k in self._parts if k[0] <= it]:
            self._drop(other, "partial")
        self.last = it
        return b

    def _drop(self, key: tuple[int, int], why: str) -> None:
        self._parts.pop(key, None)
        self._refuse(why)

    def pending(self) -> list[dict[str, Any]]:
        """The unfinished broadcasts: iteration, frames there, frames needed."""
        return [{"iteration": k[0], "have": len(parts), "need": count} for k, (count, parts) in sorted(self._parts.items())]
