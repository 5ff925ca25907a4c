"""What a broadcast-mode agent computes (issue 14): its own step from the broadcast alone.

An agent knows the mission (and so the team, the seed, K and the codes) and its own id; each
iteration it gets the broadcast (docs/broadcast.md) and its own position. It draws the run's
perturbation signs itself (:class:`~mbc_gcs.engine.SignSource`, the ground station's draws, row
by row the same) and takes its own row Delta_i^(k); its step is the MBC law

    u_i = -a / sum(lambda) * sum_k lambda_k sigma^(k) / c * Delta_i^(k)

(PBC: K = 1), then the mission's local rules as the engine applies them: smoothing, the
dead-band, the altitude policy under the step cap, the domain. A target the ground station
changed (the safety filter, a relocation) arrives as an override and replaces its own. An agent
the broadcast does not list as active holds. Pure: no sockets, no clock.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .broadcast import OVERRIDE_RELOCATION, OVERRIDE_SAFETY, Broadcast, Override
from .engine import SignSource, StepResult, altitude_targets, combine_step, lambda_weights, mbc_law, smooth_step
from .mission import Mission

__all__ = ("AgentCore", "AgentStep", "ground_broadcast")

FloatArray = NDArray[np.float64]

BROADCAST_VARIANTS = ("mbc", "pbc")
"""Variants whose whole computation on the ground is the broadcast (BC probes physically, Lloyd
needs every agent's cell)."""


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

    def _signs(self, iteration: int) -> FloatArray:
        """This agent's signs of ``iteration``, shape (K, n): the draws of the iterations it
        missed are made (and dropped) on the way."""
        if iteration < self.signs.drawn - 1:
            raise ValueError(f"iteration {iteration} is behind the signs drawn ({self.signs.drawn})")
        while self.signs.drawn <= iteration:
            self._delta = self.signs.draw()[:, self.index, :]
        assert self._delta is not None
        return self._delta

    def step(self, b: Broadcast, position: FloatArray) -> AgentStep:
        """The agent's target for broadcast ``b`` from its own ``position`` [m, ENU]."""
        x = np.asarray(position, dtype=float).reshape(1, 3)
        if not np.all(np.isfinite(x)):
            raise ValueError("the agent's position must be finite")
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
        target = np.clip(x + combine_step(self.mission, x, v, zt), self.dom_lo, self.dom_hi)[0]
        over = next((o for o in b.overrides if o.agent_id == self.agent_id), None)
        if over is not None:
            target = np.array(over.target_enu, dtype=float)
        step = target - x[0]
        self.velocity = step[None, : self.nc].copy()
        return AgentStep(b.iteration, target, step, overridden=over is not None, active=True)


def ground_broadcast(r: StepResult, ids: list[int], relocating: set[int] | frozenset[int] = frozenset()) -> Broadcast:
    """What the ground station broadcasts for one engine step: the gains, the broadcast values,
    the active set, and an override for every active agent whose final target is not its own
    computation (``r.local_targets``): kind relocation for the agents in ``relocating`` (indices),
    safety for the others (the safety filter or the free way changed it).

    Args:
        r: the engine's step result.
        ids: the agents' ids, by index.
        relocating: indices of the agents on a relocation (``Engine.transit`` before the step).
    """
    if r.local_targets is None:
        raise ValueError("the step result has no local targets")
    changed = [int(k) for k in r.active if np.any(r.targets[k] != r.local_targets[k])]
    return Broadcast(
        iteration=r.t, a=float(r.a), c=float(r.c), sigma=tuple(float(v) for v in r.sigma),
        active=frozenset(ids[int(k)] for k in r.active),
        overrides=tuple(Override(ids[k], OVERRIDE_RELOCATION if k in relocating else OVERRIDE_SAFETY,
                                 (float(r.targets[k][0]), float(r.targets[k][1]), float(r.targets[k][2]))) for k in changed),
    )
