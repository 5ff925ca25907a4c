"""Relocation: the ground station's move out of a local minimum of J (issue 13).

Gradient methods (MBC, PBC, BC) and Lloyd all stop in the nearest local minimum of J. Among
buildings those minima are combinatorial: three agents on the light side of a wall and three on
the heavy side when four belong there. No small step changes that; moving one agent does.

When J has stalled, :func:`propose` looks for the one agent whose move lowers J most, in the
spirit of the swap step of k-means local search (Kanungo et al. 2004):

- the **donor** cost of every agent: how much J rises if it leaves (its cells go to their
  second-nearest agent), from the pass the iteration already made;
- **receiver** points: the cell with the largest share w_q d_q^2 of J and a few more drawn with
  probability proportional to it (k-means++ seeding); the gain of an agent at p is
  sum_q w_q max(0, d_q^2 - g(p, q)^2), g the grid's distance (geodesic where obstacles block);
- the few best (donor, receiver) pairs by that first-order estimate are checked exactly: both the
  present team and the moved one are polished by Lloyd iterations, and the move is taken only
  when the polished J is lower by at least ``min_gain`` (relative);
- nothing moves while the team is still well above its own polished J (``settled``): a slow
  controller (BC) that has not reached its local minimum is not in one.

The move names the agent and where it goes (its place in the polished configuration). The engine
then flies it there along the free way (:meth:`Engine.step`), while the others keep their own
controller. Pure numpy; the random draws come from the caller's generator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .coverage import CoverageGrid, PassResult
from .metrics import lloyd_polish

__all__ = ("Relocation", "propose")

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Relocation:
    """A move proposed by :func:`propose`."""

    agent: int
    """Index of the agent that moves (into the positions given to :func:`propose`)."""
    target: FloatArray
    """Where it goes [m], shape (n,)."""
    j_now: float
    """Normalised J of the present team after the Lloyd polish [m^2]."""
    j_after: float
    """Normalised J of the moved team after the same polish [m^2]."""

    @property
    def gain(self) -> float:
        """Relative drop of the polished J."""
        return 1.0 - self.j_after / self.j_now if self.j_now > 0 else 0.0


def donor_costs(grid: CoverageGrid, base: PassResult) -> FloatArray:
    """How much J (unnormalised) rises if each agent left: its cells go to their second-nearest
    agent, shape (N,)."""
    n = len(base.mass)
    d = np.sqrt(base.best_d2.astype(float))
    second = d + base.gap_d
    w = grid.weights
    use = (w > 0) & np.isfinite(second)
    out: FloatArray = np.zeros(n)
    np.add.at(out, base.owner[use], w[use] * (second[use] ** 2 - d[use] ** 2))
    # a cell no other agent reaches would be left uncovered: that agent is no donor
    lone = (w > 0) & ~np.isfinite(second)
    out[np.unique(base.owner[lone])] = np.inf
    return out


def receiver_points(grid: CoverageGrid, base: PassResult, rng: np.random.Generator, count: int) -> FloatArray:
    """Candidate points for a moved agent: the cell holding the largest share of J and
    ``count - 1`` more drawn in proportion to their share, shape (<= count, n)."""
    share = grid.weights * base.best_d2.astype(float)
    share = np.where(np.isfinite(share), share, 0.0)
    total = float(share.sum())
    if total <= 0:
        return np.zeros((0, grid.n))
    picks = [int(np.argmax(share))]
    if count > 1:
        more = rng.choice(share.size, size=count - 1, replace=True, p=share / total)
        picks.extend(int(k) for k in more)
    return grid.points[np.unique(picks)]


def propose(
    grid: CoverageGrid,
    x: FloatArray,
    base: PassResult,
    rng: np.random.Generator,
    *,
    min_gain: float = 0.02,
    settled: float = 0.02,
    receivers: int = 8,
    checked: int = 3,
    polish_iter: int = 60,
    polish_tol_m: float = 0.02,
) -> Relocation | None:
    """The best single-agent move out of the present configuration, or None.

    Args:
        grid: the coverage grid.
        x: the agents' coordinates on the grid [m], shape (N, n).
        base: the full pass at ``x``.
        rng: the generator of the receiver draws.
        min_gain: smallest relative drop of the polished J worth a move.
        settled: no move while J at ``x`` is more than this (relative) above the polished J of
            the present team: the team has not reached its own local minimum yet.
        receivers: receiver points tried.
        checked: (donor, receiver) pairs checked by polishing.
        polish_iter: Lloyd iterations of each polish (at most).
        polish_tol_m: a polish stops when no agent moves more than this [m].
    """
    x = np.asarray(x, dtype=float)
    n = len(x)
    if n < 2:
        return None
    # One Lloyd step already lowering J by more than ``settled`` means the polish would too: not
    # settled, and that costs one pass rather than a polish.
    if grid.value(base.centroid) < (1.0 - settled) * base.j:
        return None
    cost = donor_costs(grid, base)
    pts = receiver_points(grid, base, rng, receivers)
    if not len(pts):
        return None
    d2 = base.best_d2.astype(float)
    w = grid.weights
    gains = np.empty(len(pts))
    for k, p in enumerate(pts):
        g = grid.distance_from(p)
        gains[k] = float(np.dot(w, np.maximum(0.0, d2 - np.where(np.isfinite(g), g * g, np.inf))))
    # first-order estimate of the change in J of moving agent i to point k: it ignores how the
    # others spread after the move (often the larger part), so it only ranks the pairs checked
    est = cost[:, None] - gains[None, :]
    order = np.argsort(est, axis=None)
    pairs = [divmod(int(f), len(pts)) for f in order[:checked] if np.isfinite(est.flat[f])]
    if not pairs:
        return None
    _, j_now = lloyd_polish(grid, x, max_iter=polish_iter, tol_m=polish_tol_m)
    if base.j / grid.total_mass > (1.0 + settled) * j_now:
        return None  # not at the bottom of its own basin yet: the controller has work left
    best: Relocation | None = None
    for i, k in pairs:
        y = x.copy()
        y[i] = pts[k]
        y_end, j_after = lloyd_polish(grid, y, max_iter=polish_iter, tol_m=polish_tol_m)
        if j_after < (1.0 - min_gain) * j_now and (best is None or j_after < best.j_after):
            best = Relocation(agent=i, target=np.clip(y_end[i], grid.lo, grid.hi), j_now=j_now, j_after=j_after)
    return best
