"""What a broadcast-mode agent computes (issue 14): its own step from the broadcast alone.

An agent knows the mission (and so the team, the seed, K and the codes) and its own id; each
iteration it gets the broadcast (docs/broadcast.md) and its own position. It draws the run's
perturbation signs itself (:class:`~mbc_gcs.engine.SignSource`, the ground station's draws, row
by row the same) and takes its own row Delta_i^(k); its step is the MBC law

    u_i = -a / sum(lambda) * sum_k lambda_k sigma^(k) / c * Delta_i^(k)

(PBC: K = 1), then the mission's local rules as the engine applies them: smoothing, the
dead-band, the altitude policy under the step cap, the domain. A target the ground station
changed (the safety filter, a relocation) arrives as an override and replaces its own. An agent
the broadcast does not list as active holds. Last, the agent checks the target itself (nothing
that arrives is trusted): a target outside the geofence, in or across an obstacle, or farther
than the step cap allows holds it where it is. Pure: no sockets, no clock.

:class:`StepVerifier` is the ground station's side: from a broadcast and an agent's report (the
position it used and its smoothing state) it recomputes the agent's step and says how far the
report is from it (``agent_step_mismatch_max_m``; ``replay --verify`` runs it again).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .broadcast import OVERRIDE_RELOCATION, OVERRIDE_SAFETY, REPORT_APPLIED, Broadcast, Override, Report
from .engine import SignSource, StepResult, altitude_targets, build_safety, combine_step, lambda_weights, mbc_law, smooth_step
from .limits import step_caps
from .mission import Mission

__all__ = ("AgentCore", "AgentStep", "StepVerifier", "ground_broadcast")

FloatArray = NDArray[np.float64]

BROADCAST_VARIANTS = ("mbc", "pbc")
"""Variants whose whole computation on the ground is the broadcast (BC probes physically, Lloyd
needs every agent's cell)."""

OVERRIDE_TOLERANCE_M = 1e-9
"""A final target this close to the agent's own computation is not overridden: the difference is
round-off (the safety filter re-capping a step the altitude policy had capped already)."""
CAP_SLACK = 0.2
"""An agent takes a target up to (1 + this) x each step cap + :data:`CAP_SLACK_M` from its own
position: the ground station capped the step from its own measurement, a telemetry frame older."""
CAP_SLACK_M = 0.5


@dataclass(frozen=True)
class AgentStep:
    """One iteration of one agent."""

    iteration: int
    target: FloatArray
    """Where it goes [m, mission ENU], shape (3,)."""
    step: FloatArray
    """target - position [m]."""
    overridden: bool
    """The ground station set the target."""
    active: bool
    """False: the broadcast does not list it; it holds."""
    refused: bool = False
    """The target broke a rule (geofence, obstacle, step cap) at the agent's own check: it holds."""


class AgentCore:
    """One agent's computation in broadcast mode.

    Args:
        mission: the validated mission (the ground station's, byte for byte).
        agent_id: this agent's id.
        seed: the run's seed (default the mission's).
    """

    def __init__(self, mission: Mission, agent_id: int, seed: int | None = None) -> None:
        c = mission.controller
        if c.variant not in BROADCAST_VARIANTS:
            raise ValueError(f"broadcast mode needs MBC or PBC (the mission's variant is {c.variant})")
        ids = [a.id for a in mission.agent_list()]
        if agent_id not in ids:
            raise ValueError(f"agent {agent_id} is not in the mission (ids {ids[0]}..{ids[-1]})")
        self.mission = mission
        self.agent_id = agent_id
        self.index = ids.index(agent_id)
        self.planar = mission.altitude.policy == "target"
        self.nc = 2 if self.planar else 3
        self.signs = SignSource(mission, c.variant, len(ids), self.nc, c.seed if seed is None else seed)
        self.lam = lambda_weights(self.signs.k, c.lambda_.schedule, c.lambda_.rho)
        self.smoothing = c.smoothing
        self.target_mode = c.smoothing_mode == "target"
        self.velocity = np.zeros((1, self.nc))
        self.goal = np.full((1, self.nc), np.nan)
        self.dom_lo = np.array(mission.domain.min, dtype=float)
        self.dom_hi = np.array(mission.domain.max, dtype=float)
        self._delta: FloatArray | None = None
        self.caps = step_caps(mission)
        """The step caps (the mission's norm cap and speed limits), as the ground station's engine has them."""
        # the safety filter's own-command rules, with the caps' slack
        self.check = build_safety(mission, self.caps.scaled(1 + CAP_SLACK, CAP_SLACK_M))

    def state(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """The smoothing state (previous step, smoothed goal; x y z, z 0 in the plane) a report carries."""
        v = np.zeros(3)
        g = np.full(3, np.nan)
        v[: self.nc] = self.velocity[0]
        if np.all(np.isfinite(self.goal)):
            g[: self.nc] = self.goal[0]
            g[self.nc:] = 0.0
        return (float(v[0]), float(v[1]), float(v[2])), (float(g[0]), float(g[1]), float(g[2]))

    def restore(self, velocity: tuple[float, float, float], goal: tuple[float, float, float]) -> None:
        """Set the smoothing state (from a report)."""
        self.velocity = np.array(velocity, dtype=float)[None, : self.nc]
        self.goal = np.array(goal, dtype=float)[None, : self.nc]

    def allowed(self, x: FloatArray, target: FloatArray) -> bool:
        """The agent's own check of a target from its position ``x``: inside the geofence (less
        its margin), in no obstacle (grown by its margin) nor across one, within the step cap
        (with :data:`CAP_SLACK`)."""
        if not np.all(np.isfinite(target)):
            return False
        return not bool(self.check.solo_violations(x.reshape(1, 3), target.reshape(1, 3))[0])

    def _signs(self, iteration: int) -> FloatArray:
        """This agent's signs of ``iteration``, shape (K, n): the draws of the iterations it
        missed are made (and dropped) on the way."""
        if iteration < self.signs.drawn - 1:
            raise ValueError(f"iteration {iteration} is behind the signs drawn ({self.signs.drawn})")
        while self.signs.drawn <= iteration:
            self._delta = self.signs.draw()[:, self.index, :]
        assert self._delta is not None
        return self._delta

    def step(self, b: Broadcast, position: FloatArray, delta: FloatArray | None = None) -> AgentStep:
        """The agent's target for broadcast ``b`` from its own ``position`` [m, ENU]; ``delta``:
        its signs of the iteration, shape (K, n) (default: drawn here)."""
        x = np.asarray(position, dtype=float).reshape(1, 3)
        if not np.all(np.isfinite(x)):
            raise ValueError("the agent's position must be finite")
        if delta is None:
            delta = self._signs(b.iteration)
        if self.agent_id not in b.active:
            return AgentStep(b.iteration, x[0].copy(), np.zeros(3), overridden=False, active=False)
        sigma = np.asarray(b.sigma, dtype=float)
        if len(sigma) != self.signs.k:
            raise ValueError(f"the broadcast carries {len(sigma)} values, this mission's chain {self.signs.k}")
        u = mbc_law(self.lam, sigma, delta[:, None, :], b.a, b.c)  # the engine's law on its own row
        xc = x[:, : self.nc]
        v, goal = smooth_step(u, xc, self.velocity, self.goal, self.smoothing, self.target_mode, b.a, len(b.active))
        if goal is not None:
            self.goal = goal
        dead = self.mission.controller.deadband_m
        if dead > 0 and float(np.sqrt(np.sum(v * v))) < dead:
            v = np.zeros_like(v)
        zt = altitude_targets(self.mission, [self.agent_id], x)
        target = np.clip(x + combine_step(self.mission, x, v, zt, self.caps), self.dom_lo, self.dom_hi)[0]
        over = next((o for o in b.overrides if o.agent_id == self.agent_id), None)
        if over is not None:
            target = np.array(over.target_enu, dtype=float)
        refused = not self.allowed(x[0], target)
        if refused:
            target = x[0].copy()
        step = target - x[0]
        self.velocity = step[None, : self.nc].copy()
        return AgentStep(b.iteration, target, step, overridden=over is not None, active=True, refused=refused)


class StepVerifier:
    """The ground station's check of the agents' reports: each report's step recomputed from the
    broadcast of its iteration, the position it reports and the smoothing state it reports.

    Args:
        mission: the mission the agents fly.
        seed: the run's seed.
        window: iterations of signs kept (a report older than that cannot be checked).
    """

    def __init__(self, mission: Mission, seed: int, window: int = 32) -> None:
        ids = [a.id for a in mission.agent_list()]
        self.cores = {aid: AgentCore(mission, aid, seed) for aid in ids}
        first = self.cores[ids[0]]
        self.signs = SignSource(mission, mission.controller.variant, len(ids), first.nc, seed)
        self.window = window
        self._draws: dict[int, FloatArray] = {}

    def _delta(self, iteration: int, index: int) -> FloatArray | None:
        while self.signs.drawn <= iteration:
            t = self.signs.drawn
            self._draws[t] = self.signs.draw()
            for old in [t for t in self._draws if t <= self.signs.drawn - 1 - self.window]:
                del self._draws[old]
        d = self._draws.get(iteration)
        return None if d is None else d[:, index, :]

    def mismatch(self, b: Broadcast, r: Report) -> float | None:
        """The largest difference [m] between the report's target and step and the ones
        recomputed for it; None when it cannot be checked (a holding report, an agent not in the
        mission, an iteration older than the window)."""
        core = self.cores.get(r.agent_id)
        if core is None or r.status != REPORT_APPLIED or r.iteration != b.iteration:
            return None
        delta = self._delta(r.iteration, core.index)
        if delta is None:
            return None
        core.restore(r.velocity_enu, r.goal_enu)
        s = core.step(b, np.array(r.position_enu), delta)
        return float(max(np.max(np.abs(s.target - np.array(r.target_enu))), np.max(np.abs(s.step - np.array(r.step_enu)))))


def ground_broadcast(r: StepResult, ids: list[int], relocating: set[int] | frozenset[int] = frozenset()) -> Broadcast:
    """What the ground station broadcasts for one engine step: the gains, the broadcast values,
    the active set, and an override for every active agent whose final target is not its own
    computation (``r.local_targets``): kind relocation for the agents in ``relocating`` (indices),
    safety for the others (the safety filter or the free way changed it by more than
    :data:`OVERRIDE_TOLERANCE_M`).

    Args:
        r: the engine's step result.
        ids: the agents' ids, by index.
        relocating: indices of the agents on a relocation (``Engine.transit`` before the step).
    """
    if r.local_targets is None:
        raise ValueError("the step result has no local targets")
    changed = [int(k) for k in r.active if np.max(np.abs(r.targets[k] - r.local_targets[k])) > OVERRIDE_TOLERANCE_M]
    return Broadcast(
        iteration=r.t, a=float(r.a), c=float(r.c), sigma=tuple(float(v) for v in r.sigma),
        active=frozenset(ids[int(k)] for k in r.active),
        overrides=tuple(Override(ids[k], OVERRIDE_RELOCATION if k in relocating else OVERRIDE_SAFETY,
                                 (float(r.targets[k][0]), float(r.targets[k][1]), float(r.targets[k][2]))) for k in changed),
    )
