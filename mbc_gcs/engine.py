"""The coverage engine: BC, PBC, MBC and Lloyd, one vectorised ``step()`` per iteration.

Pure numpy/scipy, no I/O and no clock: :meth:`Engine.step` takes the agents' positions (mission
ENU metres, shape (N, 3)) and returns the next commanded positions, J and what the broadcast
carried. A seeded generator draws every random sign, so a run is reproducible from its seed and
its measured positions.

Per iteration t (thesis eqs. 3.9-3.13, Darmaraju et al. 2022):

- virtual chain xhat^(0) = x, xhat^(k+1) = xhat^(k) + c(t) Delta^(k), Delta in {-1, +1}^n;
- broadcast sigma^(k) = J(xhat^(k+1)) - J(xhat^(k)), k = 0..K-1;
- control u_i = -a(t) / sum(lambda) * sum_k lambda^(k) sigma^(k) / c(t) * Delta_i^(k);
- gains a(t) = a0 / (t + 1 + A)^alpha, c(t) = c0 / (t + 1)^gamma.

Beyond the law, as the thesis code did (appendix B): velocity smoothing, clamping to the domain and
an altitude policy, then the safety filter (:mod:`mbc_gcs.safety`). New: the lookahead
(``controller.lookahead``) flies the way a fork of the controller predicts, in straight lines.
J here is mass-normalised (the mean squared coverage distance, m^2), so gains carry over across
grids and densities.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import hadamard

from .coverage import Box, CoverageGrid, PassResult, _compiled
from .limits import SpeedLimits, StepCaps, step_caps, with_speed_limits
from .mission import Mission, flown_lookahead
from .safety import SafetyFilter, SafetyReport

__all__ = (
    "NUMERICS",
    "Engine",
    "SignSource",
    "StepResult",
    "altitude_targets",
    "build_grid",
    "build_safety",
    "combine_step",
    "gain_a",
    "gain_c",
    "lambda_weights",
    "mbc_law",
    "smooth_step",
)

FloatArray = NDArray[np.float64]

NUMERICS = 4
"""The engine's floating-point numerics: a log's commanded positions re-run bit for bit only
with the numerics that flew it (``replay --verify``). 1: before 2026-12-20; 2: the bucketed
candidate sums of the many-agent chain and the idempotent step cap; 3 (2026-12-21): above 48
agents a cell's nearest agents come from the coverage grid's own bucket search, equidistant
agents (two at one spot) in index order, where the k-d tree ordered them by its traversal,
and the many-agent chain sums its cells near a boundary in cell order (a compiled loop; BLAS's
matrix product summed them before, in an order of its own); 4 (2026-12-21): up to 24 agents
the chain's cells near a boundary are summed by a compiled loop against every agent (the
squared distances axis by axis; the expanded |q|^2 - 2 p.q + |p|^2 of a matrix product
before), a pass sums its agents' parts of J in index order, and above 48 agents the
safety filter's push-apart rounds take their pairs from its own bucket search (a k-d tree's
order before). Flight logs record it."""

NO_MOTION_WINDOW = 10
"""Iterations of swallowed steps (far from the centroids) before the no-motion warning."""

RELOCATION_WINDOW = 20
"""Iterations over which J must have dropped less than RELOCATION_STALL before a relocation check."""
RELOCATION_STALL = 0.01
"""Relative drop of J over RELOCATION_WINDOW below which J counts as stalled."""
RELOCATION_SETTLE_SHARE = 0.5
"""A move needs this share of the iterations the controller first took to settle, left after its way
(a team settles again faster than from its start: only the moved agent's neighbours re-adjust)."""
RELOCATION_BACKOFF_MAX = 8
"""A check that finds no move waits RELOCATION_WINDOW x 2^k iterations, k up to this."""


@dataclass
class Transit:
    """An agent on its way to a relocation target."""

    target: FloatArray
    """Where it goes [m], the controlled coordinates."""
    started: int
    """Iteration it set off."""
    deadline: int
    """Iteration by which it gives up and rejoins its controller."""


def lambda_weights(k: int, schedule: str, rho: float = 0.5) -> FloatArray:
    """Weights lambda^(0..K-1) of the virtual steps.

    ``flat``: all 1; ``geometric``: rho^k; ``linear``: (K - k) / K.
    """
    ks = np.arange(k, dtype=float)
    if schedule == "flat":
        return np.ones(k)
    if schedule == "geometric":
        return rho**ks
    if schedule == "linear":
        return (k - ks) / k
    raise ValueError(f"unknown lambda schedule {schedule!r}")


def gain_a(t: int | FloatArray, a0: float, big_a: float, alpha: float) -> Any:
    """a(t) = a0 / (t + 1 + A)^alpha."""
    return a0 / (np.asarray(t, dtype=float) + 1.0 + big_a) ** alpha


def gain_c(t: int | FloatArray, c0: float, gamma: float) -> Any:
    """c(t) = c0 / (t + 1)^gamma."""
    return c0 / (np.asarray(t, dtype=float) + 1.0) ** gamma


def build_grid(mission: Mission, cell_m: float | None = None) -> CoverageGrid:
    """The grid J is evaluated on: the domain's ground plane (policy ``target``) or its volume.

    Obstacles remove density where they are solid: in the volume, their inside; on the ground
    plane, the footprint of those that reach the target altitude (an agent cannot hover there).
    Under the geodesic metric (:attr:`Mission.metric`) the grid measures distance along paths
    round those obstacles grown by the obstacle margin, in the plane or (policy free) in space,
    over a low one too (:class:`mbc_gcs.geodesic.GeodesicGrid`).
    """
    cell = cell_m if cell_m is not None else mission.controller.grid_m
    dom = mission.domain
    planar = mission.altitude.policy == "target"
    n = 2 if planar else 3
    dens = [(Box(tuple(b.min[:n]), tuple(b.max[:n])), b.weight / mission.density.default)
            for b in mission.density.boxes]
    if planar:
        holes = [Box(tuple(o.min[:2]), tuple(o.max[:2])) for o in mission.blocking_obstacles()]
    else:
        holes = [Box(tuple(o.min), tuple(o.max)) for o in mission.obstacles]
    if mission.metric == "geodesic":
        from .geodesic import GeodesicGrid

        g = mission.safety.obstacle_margin_m
        blocked = [([v - g for v in o.min[:n]], [v + g for v in o.max[:n]]) for o in mission.blocking_obstacles()]
        return GeodesicGrid(dom.min[:n], dom.max[:n], cell, density_boxes=dens, holes=holes, blocked=blocked)
    return CoverageGrid(dom.min[:n], dom.max[:n], cell, density_boxes=dens, holes=holes)


def build_safety(mission: Mission, caps: StepCaps | None = None) -> SafetyFilter:
    """The safety filter of a mission (geofence, obstacles, separation, step caps, AOI
    ceilings); ``caps`` default to the mission's (:func:`~mbc_gcs.limits.step_caps`)."""
    fence = mission.geofence_box()
    s = mission.safety
    extra = []
    if mission.altitude.policy == "target":
        top = max(fence.max[2], mission.domain.max[2]) + 1e3
        for cap in mission.altitude.aoi_caps:
            # starts just above the cap, so agents hovering at the cap are outside it
            extra.append(
                (np.array([cap.min[0], cap.min[1], cap.cap_m + 0.05]), np.array([cap.max[0], cap.max[1], top]))
            )
    return SafetyFilter(
        np.array(fence.min),
        np.array(fence.max),
        s.geofence_margin_m,
        [(np.array(o.min), np.array(o.max)) for o in mission.obstacles],
        s.obstacle_margin_m,
        s.min_separation_m,
        caps if caps is not None else step_caps(mission),
        extra_boxes=extra,
    )


def altitude_targets(mission: Mission, ids: list[int], positions: FloatArray) -> FloatArray:
    """Target altitude of each agent [m], shape (N,): the target lowered by the id caps and by
    the caps of areas of interest whose footprint, grown by the lookahead, holds the agent.
    NaN under policy free."""
    alt = mission.altitude
    n = len(ids)
    if alt.policy != "target":
        return np.full(n, np.nan)
    zt = np.full(n, alt.target_m)
    for cap in alt.id_caps:
        mine = np.array([i in cap.ids for i in ids])
        zt = np.where(mine, np.minimum(zt, cap.cap_m), zt)
    la = alt.lookahead_m
    # Hysteresis: an agent already down at the cap keeps it a little farther out, so one that
    # hovers near the border does not climb and descend in turn.
    hyst = 2.0 * mission.controller.step_cap_m
    for aoi in alt.aoi_caps:
        low = positions[:, 2] <= aoi.cap_m + 0.5
        reach = np.where(low, la + hyst, la)
        inside = (
            (positions[:, 0] >= aoi.min[0] - reach)
            & (positions[:, 0] <= aoi.max[0] + reach)
            & (positions[:, 1] >= aoi.min[1] - reach)
            & (positions[:, 1] <= aoi.max[1] + reach)
        )
        zt = np.where(inside, np.minimum(zt, aoi.cap_m), zt)
    return zt


@dataclass
class StepResult:
    """One iteration's output."""

    t: int
    """Iteration index (0 for the first step)."""
    targets: FloatArray
    """Commanded positions [m, ENU], shape (N, 3); inactive agents keep their position."""
    j: float
    """Coverage J at the input positions, mass-normalised [m^2] (planar or volumetric)."""
    j_alt: float
    """Altitude term sum_i (m_i / M)(z_i - z_target_i)^2 at the input positions [m^2]."""
    sigma: FloatArray
    """The broadcast vector (normalised J differences), shape (K,); empty for Lloyd."""
    a: float
    """Step gain a(t) used (including the annealing scale)."""
    c: float
    """Probe size c(t) used [m]."""
    gain_scale: float
    """Current annealing scale of a(t)."""
    mass: FloatArray
    """Normalised mass of each active agent's cell, shape (N_active,)."""
    z_target: FloatArray
    """Target altitude of every agent [m], shape (N,) (NaN under policy free)."""
    safety: SafetyReport
    active: NDArray[np.intp]
    """Indices of the agents the step ran over."""
    events: list[str] = field(default_factory=list)
    local_targets: FloatArray | None = None
    """What each agent's own computation gives from this iteration's broadcast [m, ENU], shape
    (N, 3): the targets before the ground station's relocation, free way and safety filter."""

    @property
    def j_total(self) -> float:
        """J plus the altitude term [m^2]: what convergence is measured on."""
        return self.j + self.j_alt


class SignSource:
    """The perturbation signs of a run: K and the codes from the mission and the team's size, one
    draw per iteration from the run's seed, for every agent at once. The engine holds one; in
    broadcast mode each agent holds its own, built the same way, and takes its own row of the
    same draws (docs/broadcast.md).

    Args:
        mission: the validated mission.
        variant: the controller variant (PBC and BC probe with one sign vector, K = 1).
        n: agents in the team (every agent, active or not).
        nc: coordinates the controller moves (2 or 3).
        seed: the run's seed.
    """

    def __init__(self, mission: Mission, variant: str, n: int, nc: int, seed: int) -> None:
        c = mission.controller
        self.n, self.nc = n, nc
        self.k = 1 if variant in ("pbc", "bc") else c.K
        """Virtual steps per iteration."""
        self.hadamard: FloatArray | None = None
        self.foldover = c.perturbation == "foldover"
        self.kind = "rademacher" if variant in ("mbc", "pbc", "bc") else "none"
        """The signs used: foldover, hadamard or rademacher (the fallback); none for Lloyd."""
        if variant == "mbc" and c.perturbation in ("hadamard", "foldover"):
            order = 1
            # one column per agent coordinate, column 0 excluded
            want = n * nc + 1 if self.foldover else max(self.k, n * nc + 1)
            while order < want:
                order *= 2
            if order <= c.max_hadamard_k:
                self.k = 2 * order if self.foldover else order
                self.hadamard = hadamard(order).astype(float)
                self._hadamard_t = np.ascontiguousarray(self.hadamard.T)
                self.kind = c.perturbation
        self.rng = np.random.default_rng(seed)
        self.drawn = 0
        """Draws made so far (one per iteration that used signs)."""

    def draw(self) -> FloatArray:
        """The next iteration's signs, shape (K, N, n)."""
        self.drawn += 1
        if self.hadamard is not None:
            h = self.hadamard
            # Random row order: the chain stays a short random walk (low-sequency columns in
            # natural order would drift c K / 2 away); random columns and signs per iteration.
            rows = self.rng.permutation(h.shape[0])
            # Column 0 of a Sylvester matrix is all ones: its chain carries the curvature term
            # (c / 2) Delta' H Delta straight into the estimate, so it is never used.
            cols = 1 + self.rng.permutation(h.shape[1] - 1)[: self.n * self.nc]
            flips = self.rng.integers(0, 2, size=self.n * self.nc).astype(float) * 2.0 - 1.0
            # built transposed, one row per agent coordinate, so that the codes come out in column
            # order: each coordinate's signs side by side in memory, as the chain's sums along K
            # run fastest, and as numpy's column indexing laid them out before (the layout steers
            # einsum's order of summation: part of the numerics)
            picked = self._hadamard_t.take(cols, axis=0).take(rows, axis=1)
            picked *= flips[:, None]
            if self.foldover:  # each code followed by its negative
                both = np.empty((picked.shape[0], self.k))
                both[:, 0::2] = picked
                np.negative(picked, out=both[:, 1::2])
                picked = both
            codes: FloatArray = picked.T
            return codes.reshape(self.k, self.n, self.nc)
        return self.rng.integers(0, 2, size=(self.k, self.n, self.nc)).astype(float) * 2.0 - 1.0

    def fork(self) -> SignSource:
        """A copy that draws the same signs from here on without advancing this one (the
        Hadamard matrices shared: draws only read them)."""
        twin = copy.copy(self)
        twin.rng = copy.deepcopy(self.rng)
        return twin


class Engine:
    """Runs one coverage controller over a mission.

    Args:
        mission: the validated mission.
        seed: overrides ``controller.seed``.
        variant: overrides ``controller.variant``.
        smoothing: overrides ``controller.smoothing``.
        anneal: False disables gain annealing.
        grid: a prebuilt grid (shared between runs of the same mission).
        iterations: the iterations the run will have (default ``controller.iterations``); a
            relocation is only started with time left to fly it and settle again.
        mode: the mode flown (default ``controller.mode``): ``controller.lookahead`` applies in
            central mode only.
        lookahead: False flies each iteration's step (``controller.lookahead`` off).
    """

    def __init__(
        self,
        mission: Mission,
        *,
        seed: int | None = None,
        variant: str | None = None,
        smoothing: float | None = None,
        anneal: bool = True,
        grid: CoverageGrid | None = None,
        iterations: int | None = None,
        mode: str | None = None,
        lookahead: bool = True,
    ) -> None:
        self.mission = mission
        self.horizon = int(iterations if iterations is not None else mission.controller.iterations)
        """Iterations the run will have."""
        c = mission.controller
        self.variant = variant or c.variant
        self.seed = c.seed if seed is None else seed
        self.agents = mission.agent_list()
        self.n = len(self.agents)
        self.ids = [a.id for a in self.agents]
        self.planar = mission.altitude.policy == "target"
        self.nc = 2 if self.planar else 3
        """Coordinates the coverage controller moves (x, y; or x, y, z)."""
        self.grid = grid if grid is not None else build_grid(mission)
        self.caps = step_caps(mission)
        """The step caps of one iteration (the norm cap and the vehicles' speed limits)."""
        self.safety = build_safety(mission, self.caps)
        self.sign_source = SignSource(mission, self.variant, self.n, self.nc, self.seed)
        """The run's perturbation signs (a broadcast-mode agent holds the same one)."""
        self.k = self.sign_source.k
        self.signs = self.sign_source.kind
        """The signs actually used: foldover, hadamard or rademacher (the fallback)."""
        self.lam = lambda_weights(self.k, c.lambda_.schedule, c.lambda_.rho)
        self.smoothing = c.smoothing if smoothing is None else smoothing
        if self.variant == "lloyd":
            self.smoothing = 0.0 if smoothing is None else smoothing
        self.anneal = c.anneal if anneal else None
        self.dom_lo = np.array(mission.domain.min)
        self.dom_hi = np.array(mission.domain.max)
        self.t = 0
        self.velocity = np.zeros((self.n, self.nc))
        self._goal = np.full((self.n, self.nc), np.nan)
        self.gain_scale = 1.0
        self._j_hist: list[float] = []
        self._last_anneal = 0
        self._bc: tuple[NDArray[np.float64], float] | None = None
        self._still = 0
        self.no_motion = False
        """True once the no-motion warning was given (see :meth:`_watch_motion`)."""
        self.relocate = mission.relocation
        """Whether stalled runs look for a relocation (:mod:`mbc_gcs.relocation`)."""
        self._reloc_rng = np.random.default_rng([self.seed, 13])
        self._next_check = RELOCATION_WINDOW
        self._fails = 0
        self._settle_t: int | None = None
        self.transit: dict[int, Transit] = {}
        """Agents (by index) on their way to a relocation target."""
        self.relocations: list[dict[str, Any]] = []
        """Every relocation started: iteration, agent id, from, to, polished J before and after."""
        geo = getattr(self.grid, "geo", None)
        self._bends = geo is not None and bool(geo.boxes)
        """Whether steps can meet a blocked box (the geodesic metric with obstacles)."""
        own = variant is None or variant == c.variant  # a reference run (Lloyd's) flies its own steps
        self.lookahead = flown_lookahead(mission, mode) if lookahead and own else None
        """The lookahead flown (``controller.lookahead``), or None: each iteration's step."""
        self._way: FloatArray | None = None
        self._way_t = 0
        self._way_active: NDArray[np.bool_] | None = None

    # -- pieces ------------------------------------------------------------------------------
    def warm(self) -> None:
        """Compile the engine's loops now (the grid's, the safety filter's and the chain's
        displacements), so that the first step of a flight does not stall the event loop beside
        it (see :meth:`CoverageGrid.warm`)."""
        self.grid.warm()
        self.safety.warm()
        chain_displacements(np.ones((2, 2, self.nc))[:, [0, 1]], 1.0)  # any layout (one compiled version)

    def a0(self, n_active: int) -> float:
        """The numerator a0 of a(t); 'auto' makes the first step step_gain x a Lloyd step."""
        g = self.mission.controller.gains
        if g.a0 != "auto":
            return float(g.a0)
        # dJn/dx_i = 2 (m_i / M)(x_i - c_i) ~ (2 / N)(x_i - c_i): a = N / 2 is a Lloyd step.
        return float(g.step_gain * 0.5 * n_active * (1.0 + g.A) ** g.alpha)

    def gains(self, t: int, n_active: int) -> tuple[float, float]:
        """(a(t) with the annealing scale, c(t))."""
        g = self.mission.controller.gains
        a = float(gain_a(t, self.a0(n_active), g.A, g.alpha)) * self.gain_scale
        return a, float(gain_c(t, g.c0, g.gamma))

    def z_targets(self, positions: FloatArray) -> FloatArray:
        """Target altitude of each agent [m], shape (N,); NaN under policy free."""
        return altitude_targets(self.mission, self.ids, positions)

    def draw(self) -> FloatArray:
        """The signs of this iteration, shape (K, N, n) (drawn for every agent)."""
        return self.sign_source.draw()

    def broadcast(
        self, xc: FloatArray, delta: FloatArray, c: float
    ) -> tuple[FloatArray, FloatArray, PassResult]:
        """The MBC broadcast: J along the virtual chain and sigma.

        Args:
            xc: controlled coordinates of the active agents [m], shape (N, n).
            delta: signs, shape (K, N, n).
            c: probe size [m].

        Returns:
            Normalised J at xhat^(0..K), shape (K+1,); sigma, shape (K,); the full pass at x.
        """
        disp = chain_displacements(delta, c)
        jv, base = self.grid.chain_values(xc, disp)
        jv = jv / self.grid.total_mass
        return jv, np.diff(jv), base

    def mbc_control(self, sigma: FloatArray, delta: FloatArray, a: float, c: float) -> FloatArray:
        """u_i = -a / sum(lambda) sum_k lambda_k sigma_k / c Delta_i^(k)[-1], shape (N, n)."""
        return mbc_law(self.lam, sigma, delta, a, c)

    def pbc_control(self, xc: FloatArray, delta: FloatArray, a: float, c: float) -> tuple[FloatArray, float, float, PassResult]:
        """PBC (Ito et al. 2020): one virtual probe, u = -a (J(x + c D) - J(x)) / c D^[-1]."""
        d = delta[0]
        jv, base = self.grid.chain_values(xc, np.stack([np.zeros_like(xc), c * d]))
        j0, j1 = jv / self.grid.total_mass
        return -a * (j1 - j0) / c / d, j0, j1 - j0, base

    # -- the step ----------------------------------------------------------------------------
    def step(self, positions: FloatArray, active: NDArray[np.bool_] | None = None) -> StepResult:
        """One iteration from the agents' positions.

        Args:
            positions: current positions [m, ENU], shape (N, 3).
            active: which agents take part (default all); the others hold and are ignored.

        Returns:
            The commanded positions and what the iteration computed.
        """
        r = self._step(positions, active)
        if self.lookahead is None:
            return r
        return self._fly_way(np.asarray(positions, dtype=float), r)

    def _step(self, positions: FloatArray, active: NDArray[np.bool_] | None) -> StepResult:
        """One iteration of the controller itself (:meth:`step` without the lookahead)."""
        x = np.asarray(positions, dtype=float)
        if x.shape != (self.n, 3):
            raise ValueError(f"positions must have shape ({self.n}, 3), got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError("positions must be finite")
        act = np.ones(self.n, dtype=bool) if active is None else np.asarray(active, dtype=bool)
        idx = np.flatnonzero(act)
        t = self.t
        events: list[str] = []
        xa = x[idx]
        xc = xa[:, : self.nc]
        na = len(idx)
        a, c = self.gains(t, na)
        sigma = np.zeros(0)
        u = np.zeros((na, self.nc))
        probe = u
        if na == 0:
            raise ValueError("no active agent")
        if self.variant in ("mbc", "pbc"):
            delta_all = self.draw()
            delta = delta_all[:, idx]
            if self.variant == "mbc":
                jv, sigma, base = self.broadcast(xc, delta, c)
                u = self.mbc_control(sigma, delta, a, c)
                j = float(jv[0])
            else:
                u, j, s0, base = self.pbc_control(xc, delta, a, c)
                sigma = np.array([s0])
        elif self.variant == "lloyd":
            base = self.grid.full_pass(xc)
            j = base.j / self.grid.total_mass
            step_gain = self.mission.controller.gains.step_gain
            u = step_gain * (base.centroid - xc)
        elif self.variant == "bc":
            base = self.grid.full_pass(xc)
            j = base.j / self.grid.total_mass
            if t % 2 == 0:
                d = self.draw()[0][idx]
                self._bc = (d, j)
                probe = c * d
                sigma = np.array([j])
            else:
                assert self._bc is not None
                d, j_before = self._bc
                probe = -c * d
                u = -a * (j - j_before) / c / d
                sigma = np.array([j - j_before])
        else:  # pragma: no cover - validated by the mission model
            raise ValueError(f"unknown variant {self.variant!r}")

        mass = base.mass / self.grid.total_mass
        zt = self.z_targets(x)
        j_alt = float(np.sum(mass * (xa[:, 2] - zt[idx]) ** 2)) if self.planar else 0.0

        # smoothing and dead-band act on the gradient step; BC's physical probe always flies
        probing = self.variant == "bc"
        v = u if probing and t % 2 == 0 else self._smooth(u, idx, xc, a)
        dead = self.mission.controller.deadband_m
        if dead > 0:
            small = np.sqrt(np.sum(v * v, axis=1)) < dead
            v[small] = 0.0
            if not probing or t % 2 == 1:
                self._watch_motion(bool(small.all()), base.centroid - xc, dead, events)
        # what each agent computes from the broadcast alone (broadcast mode): its own law,
        # smoothing, dead-band, altitude policy and domain; the ground's changes below (a
        # relocation, the free way, the safety filter) travel as overrides
        own_step = self._combine(xa, v + probe if probing else v, zt[idx])
        local = x.copy()
        local[idx] = np.clip(xa + own_step, self.dom_lo, self.dom_hi)
        moving = self._transit_steps(idx, xc, v, events)
        if moving.any():  # relocating agents fly their way, not their controller's step
            if probing:
                probe = np.where(moving[:, None], 0.0, probe)
            step3 = self._combine(xa, v + probe if probing else v, zt[idx])
        else:
            step3 = own_step.copy()
        if self._bends:
            step3[:, : self.nc] = self._along_free_way(xc, step3[:, : self.nc])
        proposal = x.copy()
        proposal[idx] = np.clip(xa + step3, self.dom_lo, self.dom_hi)
        targets, rep = self.safety.apply(x, proposal)
        applied = targets[idx] - xa
        if not probing:
            self.velocity[idx] = applied[:, : self.nc]
        elif t % 2 == 1:
            self.velocity[idx] = applied[:, : self.nc] - probe
        if rep.held:
            events.append(f"safety held {len(rep.held)} agent(s)")
        # gain annealing on a stalled J
        jt = j + j_alt
        self._j_hist.append(jt)
        an = self.anneal
        if an is not None and self.variant != "lloyd" and t >= an.window and t - self._last_anneal >= an.window:
            past = self._j_hist[t - an.window]
            if self.transit:  # J rises while an agent relocates: not a stall
                self._last_anneal = t
            elif jt > (1.0 - an.threshold) * past:
                self.gain_scale *= an.factor
                self._last_anneal = t
        if self.relocate and not self.transit and t >= self._next_check:
            self._check_relocation(idx, xc, base, jt, events)
        self.t += 1
        return StepResult(
            t=t,
            targets=targets,
            j=j,
            j_alt=j_alt,
            sigma=sigma,
            a=a,
            c=c,
            gain_scale=self.gain_scale,
            mass=mass,
            z_target=zt,
            safety=rep,
            active=idx,
            events=events,
            local_targets=local,
        )

    # -- lookahead -----------------------------------------------------------------------------
    def fork(self) -> Engine:
        """A copy of the controller in its present state that can run ahead without changing
        this one: its own signs' and relocations' generators, gain scale, histories and
        smoothing state; the mission, grid, caps and safety filter shared (never changed by a
        step). The copy flies each iteration's step (no lookahead of its own)."""
        sim = copy.copy(self)
        sim.lookahead = None
        sim._way = None
        sim.sign_source = self.sign_source.fork()
        sim._reloc_rng = copy.deepcopy(self._reloc_rng)
        sim.velocity = self.velocity.copy()
        sim._goal = self._goal.copy()
        sim._j_hist = list(self._j_hist)
        sim.transit = dict(self.transit)
        sim.relocations = []
        return sim

    def predict(self, start: FloatArray, iterations: int, active: NDArray[np.bool_] | None = None) -> FloatArray:
        """The way the controller would fly from ``start`` (shape (N, 3)) with perfect tracking
        for up to ``iterations`` iterations (L), run ahead on a :meth:`fork`: positions
        (N, L + 1, 3), ``start`` first. It ends early when an iteration moves no agent (the
        dead-band swallowed every step)."""
        sim = self.fork()
        y = np.asarray(start, dtype=float)
        ways = [y]
        for _ in range(iterations):
            nxt = sim._step(y, active).targets
            if np.array_equal(nxt, y):
                break
            ways.append(nxt)
            y = nxt
        return np.stack(ways, axis=1)

    def _fly_way(self, x: FloatArray, r: StepResult) -> StepResult:
        """The lookahead (``controller.lookahead``): this iteration's targets replaced by a
        straight step towards the farthest point of each agent's predicted way that the straight
        line from where it is reaches clear of every no-go box (its own step, the way's first
        point, when none does), shrunk into the step caps with its direction kept, then the
        safety filter. The way is predicted from this iteration's targets every ``every``
        iterations, and again when the active set changes."""
        la = self.lookahead
        assert la is not None
        act = np.zeros(self.n, dtype=bool)
        act[r.active] = True
        if (self._way is None or r.t - self._way_t >= la.every or self._way_active is None
                or not np.array_equal(act, self._way_active)):
            self._way = self.predict(r.targets, la.iterations, act)
            self._way_t = r.t
            self._way_active = act
        way = self._way
        idx = r.active
        ends = way[idx]  # (n, L + 1, 3)
        starts = np.repeat(x[idx], ends.shape[1], axis=0)
        clear = self.safety.clear_segments(starts, ends.reshape(-1, 3)).reshape(ends.shape[:2])
        last = ends.shape[1] - 1 - np.argmax(clear[:, ::-1], axis=1)
        pick = np.where(clear.any(axis=1), last, 0)
        goal = ends[np.arange(len(idx)), pick]
        proposal = x.copy()
        proposal[idx] = np.clip(x[idx] + self.caps.shrink(goal - x[idx]), self.dom_lo, self.dom_hi)
        targets, rep = self.safety.apply(x, proposal)
        self.velocity[idx] = (targets[idx] - x[idx])[:, : self.nc]
        events = [e for e in r.events if not e.startswith("safety held")]
        if rep.held:
            events.append(f"safety held {len(rep.held)} agent(s)")
        return replace(r, targets=targets, safety=rep, events=events)

    # -- relocation ----------------------------------------------------------------------------
    def _transit_steps(self, idx: NDArray[np.intp], xc: FloatArray, v: FloatArray, events: list[str]) -> NDArray[np.bool_]:
        """Replace the controller's step of every relocating agent by a step along the free way
        to its target (in place in ``v``); end the transits that arrived or ran out of time.
        Returns which of the active agents are relocating."""
        moving = np.zeros(len(idx), dtype=bool)
        if not self.transit:
            return moving
        pos = {int(i): k for k, i in enumerate(idx)}
        arrive = max(1.0, float(np.max(self.grid.cell)))
        for i in list(self.transit):
            tr = self.transit[i]
            k = pos.get(i)
            if k is None:  # the agent left the run (lost, excluded)
                del self.transit[i]
                continue
            left = float(np.linalg.norm(tr.target - xc[k]))
            if left <= arrive or self.t >= tr.deadline:
                del self.transit[i]
                how = "arrived" if left <= arrive else f"stopped {left:.1f} m short (out of time)"
                events.append(f"relocation: agent {self.ids[i]} {how} after {self.t - tr.started} iterations")
                self.gain_scale = 1.0  # a new basin: the controller starts from its full gain
                self._next_check = self.t + RELOCATION_WINDOW
                continue
            way = _ahead(self.grid.route(xc[k], tr.target), xc[k])
            goal = tr.target if way is None else way[0]
            v[k] = goal - xc[k]
            moving[k] = True
        return moving

    def _along_free_way(self, xc: FloatArray, step: FloatArray) -> FloatArray:
        """Steps whose straight line would cross a blocked box to a free end follow the free way
        to that end instead: towards the first corner of the way, no farther than that corner (a
        set-point is flown in a straight line) nor than the step's own length. A step that ends
        inside a blocked box (a gradient step overshooting a corner) is left to the safety
        filter, which stops it at the face and slides it along."""
        out = step.copy()
        length = np.sqrt(np.sum(step * step, axis=1))
        free_end = getattr(self.grid, "geo").free(xc + step)  # noqa: B009 (only a geodesic grid bends)
        for k in np.flatnonzero((length > 1e-9) & free_end):
            way = _ahead(self.grid.route(xc[k], xc[k] + step[k]), xc[k])
            if way is None or len(way) < 2:
                continue
            leg = way[0] - xc[k]
            d = float(np.linalg.norm(leg))
            if d > 1e-9:
                out[k] = leg * (min(d, length[k]) / d)
        return out

    def _back_off(self) -> None:
        """No move this time: the next check waits RELOCATION_WINDOW x 2^k iterations."""
        self._fails = min(self._fails + 1, RELOCATION_BACKOFF_MAX)
        self._next_check = self.t + RELOCATION_WINDOW * 2**self._fails

    def _check_relocation(self, idx: NDArray[np.intp], xc: FloatArray, base: PassResult, jt: float, events: list[str]) -> None:
        """When J has stalled, look for one agent to relocate (:func:`mbc_gcs.relocation.propose`);
        ``base`` is this iteration's full pass at ``xc``."""
        t = self.t
        if t < RELOCATION_WINDOW or len(idx) < 2:
            return
        if jt <= (1.0 - RELOCATION_STALL) * self._j_hist[t - RELOCATION_WINDOW]:
            return  # still improving
        if self._settle_t is None:
            self._settle_t = t  # how long this controller takes to settle, from its start
        left = self.horizon - t
        settle = RELOCATION_SETTLE_SHARE * self._settle_t
        if left < settle:
            return  # no time to settle again after a move
        from .relocation import propose

        move = propose(self.grid, xc, base, self._reloc_rng)
        if move is None:
            self._back_off()
            return
        i = int(idx[move.agent])
        way = self.grid.route(xc[move.agent], move.target)
        cap = min(self.caps.norm_m, self.caps.horizontal_m)
        length = 0.0 if way is None else float(np.sum(np.linalg.norm(np.diff(np.vstack([xc[move.agent][None, :], way]), axis=0), axis=1)))
        if way is None or left < settle + 2.0 * length / cap:
            # no way there, or the way and the settling would not fit in the iterations left
            self._back_off()
            return
        self._fails = 0
        self.transit[i] = Transit(target=move.target, started=t + 1, deadline=t + 1 + int(np.ceil(3.0 * length / cap)) + RELOCATION_WINDOW)
        where = ", ".join(f"{v:.1f}" for v in move.target)
        self.relocations.append({"iteration": t, "id": self.ids[i], "from": xc[move.agent].tolist(), "to": move.target.tolist(),
                                 "way_m": round(length, 2), "j_polished_before": move.j_now, "j_polished_after": move.j_after})
        events.append(f"relocation: agent {self.ids[i]} to ({where}) along {length:.0f} m, "
                      f"polished J {move.gain * 100:.1f} % lower")

    def _smooth(self, u: FloatArray, idx: NDArray[np.intp], xc: FloatArray, a: float) -> FloatArray:
        """The gradient step after smoothing (controller.smoothing, smoothing_mode)."""
        target_mode = self.mission.controller.smoothing_mode == "target" and self.variant != "lloyd"
        v, goal = smooth_step(u, xc, self.velocity[idx], self._goal[idx], self.smoothing, target_mode, a, len(idx))
        if goal is not None:
            self._goal[idx] = goal
        return v

    def _watch_motion(self, swallowed: bool, to_centroid: FloatArray, dead: float, events: list[str]) -> None:
        """Warn once when the dead-band swallows every step for a window of iterations while the
        agents are still far from their cells' centroids (a configuration that cannot move)."""
        far = float(np.sqrt(np.max(np.sum(to_centroid * to_centroid, axis=1)))) if len(to_centroid) else 0.0
        if swallowed and far > max(1.0, 10.0 * dead):
            self._still += 1
        else:
            self._still = 0
        if self._still == NO_MOTION_WINDOW and not self.no_motion:
            self.no_motion = True
            events.append(
                f"no motion: every {self.variant.upper()} step was under deadband_m {dead:g} m for "
                f"{NO_MOTION_WINDOW} iterations while an agent is {far:.1f} m from its cell's centroid; "
                "lower controller.deadband_m or raise the gains (docs/algorithm.md, 'Per-variant defaults')"
            )

    def use_limits(self, limits: SpeedLimits) -> None:
        """Fly under these speed limits from now on (a flight's, read from its vehicles at
        preflight): the mission's ``controller.speed_limits`` become them, and the step caps
        and the safety filter follow."""
        self.mission = with_speed_limits(self.mission, limits)
        self.caps = step_caps(self.mission)
        self.safety = build_safety(self.mission, self.caps)

    def _combine(self, xa: FloatArray, v: FloatArray, zt: FloatArray) -> FloatArray:
        """The 3D step from the coverage step and the altitude policy, under the step cap."""
        return combine_step(self.mission, xa, v, zt, self.caps)


def chain_displacements(delta: FloatArray, c: float) -> FloatArray:
    """The virtual chain's displacements from x: 0, then the running sums of the steps c delta^(k),
    shape (K+1, N, n), the sums in order (numpy's cumsum's), laid out in memory with the axes in
    the order the signs have them (as np.concatenate of the zero row and the cumsum laid them
    out; the layout steers einsum's order of summation over the chain). One compiled loop
    instead of cumsum, which took 9 ms at K = 2,048 and 256 agents."""
    k, n_agents, nc = delta.shape
    order = sorted(range(3), key=lambda ax: -delta.strides[ax])  # outermost axis first
    shape = (k + 1, n_agents, nc)
    out = np.empty([shape[ax] for ax in order]).transpose(np.argsort(order))
    _accumulate(delta, float(c), out)
    return out


@_compiled
def _accumulate(delta: FloatArray, c: float, out: FloatArray) -> None:  # pragma: no cover - compiled
    """out[0] = 0 and out[k + 1] = out[k] + c delta[k], for every agent and coordinate (delta
    (K, N, n) and out (K+1, N, n) in any layout)."""
    k, n_agents, nc = delta.shape
    for i in range(n_agents):
        for d in range(nc):
            acc = 0.0
            out[0, i, d] = 0.0
            for t in range(k):
                acc += c * delta[t, i, d]
                out[t + 1, i, d] = acc


def mbc_law(lam: FloatArray, sigma: FloatArray, delta: FloatArray, a: float, c: float) -> FloatArray:
    """The MBC control u_i = -a / sum(lambda) sum_k lambda_k sigma_k / c Delta_i^(k)[-1] of the
    agents whose signs ``delta`` (shape (K, N, n)) are given, from the broadcast alone: the ground
    station's for every agent, an agent's own for its row (broadcast mode)."""
    lam = lam[: len(sigma)]
    # Delta^[-1] (element-wise reciprocal) equals Delta for +-1 entries.
    u: FloatArray = -a / lam.sum() * np.einsum("k,k,kid->id", lam, sigma / c, 1.0 / delta)
    return u


def smooth_step(u: FloatArray, xc: FloatArray, velocity: FloatArray, goal: FloatArray, s: float, target_mode: bool,
                a: float, n_active: int) -> tuple[FloatArray, FloatArray | None]:
    """The gradient step ``u`` (shape (N, n)) after smoothing, and the new smoothed goals (target
    mode) or None. Per agent: each row uses only its own position, previous step and goal, so an
    agent can run it on its own row (broadcast mode).

    Args:
        u: the controller's steps; xc: the positions they start from [m].
        velocity: each agent's previous applied step [m]; goal: its smoothed goal (NaN: none yet).
        s: the smoothing factor (0: none); target_mode: average the goal each step implies.
        a: the step gain a(t); n_active: agents in the iteration (the Lloyd-step scale N / 2).
    """
    if s <= 0:
        return u, None
    if target_mode:
        # The goal this step implies: u = -a g_hat is a Lloyd step of size a / (N/2) towards
        # x - (N/2) g_hat. Average that goal (it moves slowly) instead of the step itself.
        lloyd = 0.5 * n_active
        implied = xc + u * (lloyd / a)
        prev = np.array(goal, dtype=float)
        fresh = ~np.all(np.isfinite(prev), axis=1)
        prev[fresh] = implied[fresh]
        new_goal = s * prev + (1.0 - s) * implied
        out: FloatArray = (a / lloyd) * (new_goal - xc)
        return out, new_goal
    smoothed: FloatArray = s * velocity + (1.0 - s) * u
    return smoothed, None


def combine_step(mission: Mission, xa: FloatArray, v: FloatArray, zt: FloatArray, caps: StepCaps | None = None) -> FloatArray:
    """The 3D steps (shape (N, 3)) from the coverage steps ``v`` and the altitude policy (the
    regulator towards ``zt`` under policy target), under the step caps (``caps``, default the
    mission's :func:`~mbc_gcs.limits.step_caps`); per agent, from its own position ``xa`` only.

    Policy free: the nearest step inside the caps. Policy target, priority shared: the nearest
    step inside the caps to (v, regulator); priority first: the regulator clipped to the vertical
    caps, and v in what is left of the norm cap and the horizontal one."""
    caps = caps if caps is not None else step_caps(mission)
    out = np.zeros((len(xa), 3))
    if mission.altitude.policy != "target":
        out[:, : v.shape[1]] = caps.project(v)
        return out
    dz = mission.altitude.gain * (zt - xa[:, 2])
    if mission.altitude.priority == "first":
        uz = caps.regulate(dz)
        budget = caps.horizontal_budget(uz)
        n = np.sqrt(np.sum(v * v, axis=1))
        scale = np.where(n > budget, budget / np.maximum(n, 1e-12), 1.0)
        out[:, :2] = v * scale[:, None]
        out[:, 2] = uz
    else:
        out[:] = caps.project(np.concatenate([v, dz[:, None]], axis=1))
    return out


def _ahead(way: FloatArray | None, x: FloatArray) -> FloatArray | None:
    """A way's waypoints without those the agent is already at (a corner it has reached: the
    way from there leaves from that same corner)."""
    if way is None:
        return None
    far = np.linalg.norm(way - x, axis=1) > 1e-3
    far[-1] = True  # the end stays (the arrival test ends the transit)
    out: FloatArray = way[far]
    return out
