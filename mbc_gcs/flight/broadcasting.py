"""Broadcast mode on the ground (``controller.mode: broadcast``): one message per iteration for
the whole fleet, and the agents' reports.

Per iteration :class:`GroundBroadcast` turns the engine's step into a broadcast
(:func:`~mbc_gcs.agentcore.ground_broadcast`: the gains, the K values sigma, the active set and an
override for every target the safety filter or a relocation changed, so no agent moves before its
override is known) and sends it once on every link (TUNNEL frames to system 0). Each agent's
report (which iteration it applied, from which position, what it commanded) is checked: the
report must come from the vehicle it names, decode, and its step must be the one recomputed from
the broadcast of its iteration, the position it reports and its smoothing state
(:class:`~mbc_gcs.agentcore.StepVerifier`); the largest difference is
``agent_step_mismatch_max_m``. The first applied report of a vehicle ends the ground station's
own set-point stream to it: from then on only broadcasts, heartbeats and commands go over the
radio. Broadcasts and reports go into iterations.jsonl, so ``replay --verify`` checks both.
"""

from __future__ import annotations

import contextlib
from collections import Counter
from typing import Any

import numpy as np

from ..agentcore import StepVerifier, ground_broadcast
from ..broadcast import REPORT_HOLDING, REPORT_PAYLOAD_TYPE, Broadcast, BroadcastError, decode_report, encode_body, tunnel_messages
from ..engine import StepResult
from ..link import LinkError
from .context import FlightContext
from .record import FlightRecorder

__all__ = ("MISMATCH_LIMIT_M", "GroundBroadcast")

KEEP = 64
"""Iterations of broadcasts (and commanded targets) kept to check late reports against."""
MISMATCH_LIMIT_M = 1e-6
"""A report whose step differs more than this from the recomputed one is a mismatch (an event)."""


class GroundBroadcast:
    """The ground station's side of broadcast mode for one flight."""

    def __init__(self, ctx: FlightContext, flog: FlightRecorder, links: Any) -> None:
        self.fleet, self.targets, self.events, self.clock, self.say = ctx.fleet, ctx.targets, ctx.events, ctx.clock, ctx.say
        self.m = ctx.mission
        self.flog = flog
        self.links = links
        self.ids = ctx.fleet.ids
        self.sent: dict[int, Broadcast] = {}
        self.commanded: dict[int, np.ndarray] = {}
        self.verifier: StepVerifier | None = None
        self.frames: list[int] = []
        """Frames per broadcast."""
        self.overrides: Counter[int] = Counter()
        """Overrides sent, by kind (1 safety, 2 relocation)."""
        self.reports: Counter[str] = Counter()
        self.applied: Counter[int] = Counter()
        """Applied reports per vehicle."""
        self.holding: dict[int, bool] = {}
        self.took_over: set[int] = set()
        self.mismatch_max_m = 0.0
        self.offset_max_m = 0.0
        """Largest distance between an agent's target and the engine's for it (the agent flies
        from its own, fresher position: the difference is what that freshness is worth)."""
        self.last_iteration = -1
        self.ended = False
        """The end broadcast went out: holding reports are expected from everyone, not events."""

    def start(self, seed: int) -> None:
        self.verifier = StepVerifier(self.m, seed)
        self.links.on_tunnel = self.on_tunnel

    def send(self, r: StepResult, relocating: set[int]) -> Broadcast:
        """Broadcast one engine step (``relocating``: indices of the agents in transit before it)."""
        b = ground_broadcast(r, self.ids, relocating)
        self._send(b)
        for o in b.overrides:
            self.overrides[o.kind] += 1
        self.commanded[b.iteration] = r.targets.copy()
        self._trim()
        return b

    def send_end(self) -> None:
        """After the last iteration: a broadcast with nobody active, so every agent holds where it
        is at once (the end action's command follows)."""
        if self.last_iteration < 0:
            return
        self.ended = True
        self._send(Broadcast(self.last_iteration + 1, 0.0, 0.0, tuple(self.sent[self.last_iteration].sigma), frozenset(), ()))

    def _send(self, b: Broadcast) -> None:
        specs = tunnel_messages(b)
        for link in self.links.links.values():
            with link.batch():  # its frames in as few datagrams as they fit
                for spec in specs:
                    with contextlib.suppress(LinkError, OSError):
                        link.send(spec)
        self.sent[b.iteration] = b
        self.last_iteration = b.iteration
        self.frames.append(len(specs))
        self.flog.record({"kind": "broadcast", "iteration": b.iteration, "t": round(self.clock.now(), 3),
                          "body": encode_body(b).hex()})

    def _trim(self) -> None:
        for d in (self.sent, self.commanded):
            for old in [t for t in d if t < self.last_iteration - KEEP]:
                del d[old]

    def on_tunnel(self, msg: Any) -> None:
        """A TUNNEL frame from a vehicle's side (admitted by the bindings: it came from where that
        vehicle is): a report, or nothing of ours."""
        if int(msg.payload_type) != REPORT_PAYLOAD_TYPE:
            return
        src = msg.get_srcSystem()
        n = max(0, min(int(msg.payload_length), len(msg.payload)))
        payload = bytes(msg.payload[:n])
        try:
            rep = decode_report(payload)
        except BroadcastError:
            self.reports["malformed"] += 1
            return
        if rep.agent_id != src:
            self.reports["wrong_sender"] += 1  # agent k speaks for vehicle k only
            return
        self.flog.record({"kind": "report", "t": round(self.clock.now(), 3), "from": src, "payload": payload.hex()})
        self.reports["received"] += 1
        if rep.status == REPORT_HOLDING:
            self.reports["holding"] += 1
            if not self.holding.get(src) and not self.ended:
                self.holding[src] = True
                self.events("agent_holding", vehicle=src, iteration=rep.iteration)
            return
        if self.holding.get(src):
            self.holding[src] = False
            self.events("agent_resumed", vehicle=src, iteration=rep.iteration)
        self.applied[src] += 1
        if src not in self.took_over:
            self.took_over.add(src)
            self.targets.stop(src)  # its agent streams now: no set-points over the radio
            self.events("agent_control", vehicle=src, iteration=rep.iteration)
        b = self.sent.get(rep.iteration)
        mis = None if b is None or self.verifier is None else self.verifier.mismatch(b, rep)
        if mis is None:
            self.reports["unchecked"] += 1
            return
        self.reports["checked"] += 1
        if mis > self.mismatch_max_m:
            self.mismatch_max_m = mis
        if mis > MISMATCH_LIMIT_M:
            self.reports["mismatch"] += 1
            if self.reports["mismatch"] <= 5:
                self.events("agent_mismatch", vehicle=src, iteration=rep.iteration, mismatch_m=mis)
        want = self.commanded.get(rep.iteration)
        if want is not None:
            k = self.ids.index(src)
            self.offset_max_m = max(self.offset_max_m, float(np.linalg.norm(np.array(rep.target_enu) - want[k])))

    def summary(self) -> dict[str, Any]:
        fr = sorted(self.frames)
        return {
            "broadcasts": len(self.frames), "frames_per_broadcast": fr[len(fr) // 2] if fr else None,
            "overrides_by_kind": {"safety": self.overrides[1], "relocation": self.overrides[2]},
            "reports": dict(sorted(self.reports.items())),
            "applied_per_vehicle": {str(a): self.applied[a] for a in self.ids},
            "agent_target_offset_max_m": round(self.offset_max_m, 4),
            "agents_in_control": sorted(self.took_over),
        }

