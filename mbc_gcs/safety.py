"""The safety filter: hard limits on every commanded position, with a guarantee.

Given the current positions x (N, 3) and the proposed next positions p (N, 3), all in mission ENU
metres, :meth:`SafetyFilter.apply` returns commanded positions that

- move no agent farther than the step cap,
- stay inside the geofence shrunk by its margin (the floor is the geofence floor),
- never enter an obstacle box grown by the obstacle margin, nor cross one on the straight segment
  from x to the command (a blocked step slides along the face it meets),
- keep every pair at least the minimum separation apart, at the commanded positions and all along
  the straight segments flown to them (pairs closer than that already may not get closer).

Agents whose steps would still bring them too close move together (each group takes its mean
step, so its inner distances do not change). The guarantee comes from a final check with a
fallback: an agent whose command still breaks a
rule is held at its current position, and the check repeats until nothing breaks. Holding every
agent is always valid when the current positions are, so the loop ends with valid commands.
Proposals are improved before that fallback (sliding along obstacles, pushing close pairs apart),
so agents are rarely held.

Pure numpy, with numba-compiled loops; no I/O, no clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from .coverage import _bucket_ids, _compiled, _counting_sort, _inlined
from .limits import StepCaps

__all__ = ("SafetyFilter", "SafetyReport", "segment_box_hits", "swept_min_distance")

FloatArray = NDArray[np.float64]

_BACKOFF_M = 1e-3
"""How far before an obstacle face a blocked step stops [m]."""

_BRUTE_MAX = 48
"""Up to this many agents, pairs are found by checking all of them (above: in buckets)."""


@dataclass
class SafetyReport:
    """What the filter changed in one call."""

    capped: int = 0
    """Agents whose step was shortened to the cap."""
    fenced: int = 0
    """Agents whose command was moved inside the geofence."""
    slid: int = 0
    """Agents whose step was deflected along an obstacle face."""
    pushed: int = 0
    """Agents moved apart to keep the separation."""
    held: list[int] = field(default_factory=list)
    """Indices of agents held at their current position by the final check."""


def segment_box_hits(
    x: FloatArray, p: FloatArray, lo: FloatArray, hi: FloatArray
) -> tuple[NDArray[np.bool_], FloatArray, NDArray[np.intp], NDArray[np.bool_]]:
    """Where the straight segments x -> p first enter the closed box [lo, hi] (slab method).

    Args:
        x: segment starts, shape (M, 3).
        p: segment ends, shape (M, 3).
        lo, hi: box corners, shape (3,).

    Returns:
        ``hit`` (M,): the segment touches the box and starts outside it; ``t_in`` (M,): the
        fraction of the segment at the entry; ``axis`` (M,): the axis of the entry face;
        ``inside`` (M,): the start itself is inside the box.
    """
    d = p - x
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - x) / d
        t2 = (hi - x) / d
    tmin_ax = np.minimum(t1, t2)
    tmax_ax = np.maximum(t1, t2)
    flat = d == 0
    inside_slab = (x >= lo) & (x <= hi)
    tmin_ax = np.where(flat, np.where(inside_slab, -np.inf, np.inf), tmin_ax)
    tmax_ax = np.where(flat, np.where(inside_slab, np.inf, -np.inf), tmax_ax)
    t_in = tmin_ax.max(axis=1)
    t_out = tmax_ax.min(axis=1)
    axis = tmin_ax.argmax(axis=1)
    inside = np.all(inside_slab, axis=1)
    hit = (~inside) & (t_in <= t_out) & (t_in <= 1.0) & (t_out >= 0.0)
    return hit, t_in, axis, inside


def swept_min_distance(x: FloatArray, p: FloatArray, pairs: NDArray[np.intp]) -> FloatArray:
    """Closest approach of agent pairs that fly straight from x to p in the same time.

    Args:
        x, p: starts and ends, shape (N, 3).
        pairs: index pairs, shape (P, 2).

    Returns:
        The minimum distance over the step for each pair, shape (P,).
    """
    if pairs.size == 0:
        return np.zeros(0)
    x = np.ascontiguousarray(x, dtype=float)
    p = np.ascontiguousarray(p, dtype=float)
    if x.shape[1] != 3:
        return _swept_numpy(x, p, pairs)
    dist: FloatArray = _swept(x, p, np.ascontiguousarray(pairs, dtype=np.intp))
    return dist


def _swept_numpy(x: FloatArray, p: FloatArray, pairs: NDArray[np.intp]) -> FloatArray:
    """:func:`swept_min_distance` in numpy, for any number of axes (the compiled one's reference)."""
    i, j = pairs[:, 0], pairs[:, 1]
    r0 = x[i] - x[j]
    dr = (p[i] - x[i]) - (p[j] - x[j])
    dd = np.sum(dr * dr, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(dd > 0, -np.sum(r0 * dr, axis=1) / dd, 0.0)
    t = np.clip(t, 0.0, 1.0)
    r = r0 + t[:, None] * dr
    dist: FloatArray = np.sqrt(np.sum(r * r, axis=1))
    return dist


@_compiled
def _swept(x: FloatArray, p: FloatArray, pairs: NDArray[np.intp]) -> FloatArray:  # pragma: no cover - compiled
    """:func:`_swept_numpy` for three axes in one compiled loop: the same arithmetic in the same
    order (the sums axis by axis), so the same numbers to the bit."""
    out = np.empty(pairs.shape[0])
    for q in range(pairs.shape[0]):
        out[q] = _swept_pair(x, p, pairs[q, 0], pairs[q, 1])
    return out


@_compiled
def _swept_pair(x: FloatArray, p: FloatArray, i: int, j: int) -> float:  # pragma: no cover - compiled
    """The closest approach of agents i and j flying x -> p (three axes), by
    :func:`_swept_numpy`'s arithmetic in its order."""
    r00 = x[i, 0] - x[j, 0]
    r01 = x[i, 1] - x[j, 1]
    r02 = x[i, 2] - x[j, 2]
    d0 = (p[i, 0] - x[i, 0]) - (p[j, 0] - x[j, 0])
    d1 = (p[i, 1] - x[i, 1]) - (p[j, 1] - x[j, 1])
    d2 = (p[i, 2] - x[i, 2]) - (p[j, 2] - x[j, 2])
    dd = (d0 * d0 + d1 * d1) + d2 * d2
    t = -((r00 * d0 + r01 * d1) + r02 * d2) / dd if dd > 0 else 0.0
    t = min(max(t, 0.0), 1.0)
    e0 = r00 + t * d0
    e1 = r01 + t * d1
    e2 = r02 + t * d2
    return math.sqrt((e0 * e0 + e1 * e1) + e2 * e2)


class SafetyFilter:
    """Hard limits on commanded positions.

    Args:
        fence_lo, fence_hi: the geofence box [m], shape (3,).
        fence_margin_m: commanded positions stay this far inside the fence (not above the floor).
        obstacles: obstacle boxes as (lo, hi) pairs [m].
        obstacle_margin_m: clearance from obstacles [m].
        min_separation_m: minimum distance between agents [m].
        step_cap_m: the longest step per call [m], or the step caps per axis
            (:class:`~mbc_gcs.limits.StepCaps`: also horizontally, up and down).
        extra_boxes: more no-go boxes (lo, hi) that are not obstacles, e.g. the airspace above an
            area of interest's altitude cap; no margin is added to them.
    """

    def __init__(
        self,
        fence_lo: FloatArray,
        fence_hi: FloatArray,
        fence_margin_m: float,
        obstacles: list[tuple[FloatArray, FloatArray]],
        obstacle_margin_m: float,
        min_separation_m: float,
        step_cap_m: float | StepCaps,
        extra_boxes: list[tuple[FloatArray, FloatArray]] = (),  # type: ignore[assignment]
    ) -> None:
        lo = np.asarray(fence_lo, dtype=float)
        hi = np.asarray(fence_hi, dtype=float)
        self.fence_lo = lo
        self.fence_hi = hi
        self.keep_lo = np.array([lo[0] + fence_margin_m, lo[1] + fence_margin_m, lo[2]])
        """Lower corner of the box commanded positions are kept in [m]."""
        self.keep_hi = hi - fence_margin_m
        """Upper corner of the box commanded positions are kept in [m]."""
        self.obstacles = [(np.asarray(a, float), np.asarray(b, float)) for a, b in obstacles]
        self.margin = float(obstacle_margin_m)
        self.no_go = [(a - self.margin, b + self.margin) for a, b in self.obstacles] + [
            (np.asarray(a, float), np.asarray(b, float)) for a, b in extra_boxes
        ]
        """Boxes commanded segments never enter [m]."""
        self.d_s = float(min_separation_m)
        caps = step_cap_m if isinstance(step_cap_m, StepCaps) else StepCaps(float(step_cap_m), math.inf, math.inf, math.inf)
        self.caps = caps
        """The step caps (norm, horizontal, up, down) [m]."""
        self.cap = float(caps.norm_m)
        """The longest step in any direction [m] (the reach of the pair checks)."""

    # -- the pieces ------------------------------------------------------------------------
    def _cap(self, x: FloatArray, p: FloatArray) -> tuple[FloatArray, int]:
        d = p - x
        over = self.caps.outside(d, tol=0.0)
        if not np.any(over):
            return p, 0
        p = p.copy()
        p[over] = x[over] + self.caps.project(d[over])
        return p, int(np.count_nonzero(over))

    def _fence(self, p: FloatArray) -> tuple[FloatArray, int]:
        q = np.clip(p, self.keep_lo, self.keep_hi)
        moved = int(np.count_nonzero(np.any(q != p, axis=1)))
        return q, moved

    def _slide(self, x: FloatArray, p: FloatArray) -> tuple[FloatArray, int]:
        """Deflect steps that would enter a no-go box along the face they meet."""
        slid = np.zeros(len(x), dtype=bool)
        for _ in range(4):
            changed = False
            for lo, hi in self.no_go:
                hit, t_in, axis, inside = segment_box_hits(x, p, lo, hi)
                if np.any(inside):
                    # Already inside (a measured position): allow only the shortest way out.
                    idx = np.flatnonzero(inside)
                    p[idx] = _exit_point(x[idx], lo, hi)
                if not np.any(hit):
                    continue
                idx = np.flatnonzero(hit)
                d = p[idx] - x[idx]
                length = np.sqrt(np.sum(d * d, axis=1))
                back = np.where(length > 0, _BACKOFF_M / np.maximum(length, 1e-12), 0.0)
                t_stop = np.clip(t_in[idx] - back, 0.0, 1.0)
                rest = d * (1.0 - t_stop)[:, None]
                rest[np.arange(idx.size), axis[idx]] = 0.0
                p[idx] = x[idx] + d * t_stop[:, None] + rest
                slid[idx] = True
                changed = True
            if not changed:
                break
        return p, int(np.count_nonzero(slid))

    def _push(self, p: FloatArray, movable: NDArray[np.bool_]) -> tuple[FloatArray, int]:
        """Move pairs closer than the separation apart along the line joining them (up to six
        rounds, :func:`_push_rounds`)."""
        if self.d_s <= 0 or len(p) < 2:
            return p, 0
        q = np.ascontiguousarray(p, dtype=float).copy()
        pushed = _push_rounds(q, np.ascontiguousarray(movable, dtype=np.bool_), self.d_s)
        return q, int(np.count_nonzero(pushed))

    def _move_together(self, x: FloatArray, p: FloatArray, near: _Near | None = None) -> tuple[FloatArray, NDArray[np.intp] | None]:
        """Agents whose steps would bring them too close (at the end or along the way) move
        together instead: every group of such pairs takes the group's mean step, so the distances
        inside the group stay as they are. Without this, two agents at the separation distance that
        both need to climb could hold each other in place for good (each step, both held).

        Returns the new commands and the broken pairs found (None: no pair was broken, so the
        commands are ``p`` itself)."""
        pairs = self._broken_pairs(x, p, near)
        if pairs.size == 0:
            return p, None
        label = _group_labels(len(x), np.ascontiguousarray(pairs))
        members = np.unique(pairs)
        step = p - x
        q = p.copy()
        # each group's mean step, its members' steps summed in index order as
        # step[group].mean(axis=0) sums them (np.bincount adds in the order it is given)
        _, gid = np.unique(label[members], return_inverse=True)
        size = np.bincount(gid)
        mean = np.stack([np.bincount(gid, weights=step[members, d]) for d in range(step.shape[1])], axis=1) / size[:, None]
        q[members] = x[members] + mean[gid]
        # a group whose mean step would carry one of them into an obstacle (or out of the fence)
        # keeps its own steps: the fallback then holds one of each broken pair
        solo = self.solo_violations(x, q) & ~self.solo_violations(x, p)
        if solo.any():
            back = np.bincount(gid, weights=solo[members], minlength=len(size))[gid] > 0
            q[members[back]] = p[members[back]]
        return q, pairs

    def _near(self, x: FloatArray, reach: float, near: _Near | None) -> tuple[NDArray[np.intp], FloatArray]:
        """Pairs (i < j) of ``x`` closer than ``reach`` and their distances; from ``near`` (the
        pairs of the same ``x`` within a longer reach, found once per call of :meth:`apply`) when
        it reaches that far: near's reach has 1e-6 m to spare, so a reach longer by rounding
        alone (a capped step a hair over the cap) is still served from it)."""
        if near is not None and reach <= near.reach + 1e-9:
            keep = near.now < min(reach, near.reach)
            return near.pairs[keep], near.now[keep]
        if len(x) < 2:
            return np.zeros((0, 2), dtype=np.intp), np.zeros(0)
        pairs, now = _close_pairs(np.ascontiguousarray(x, dtype=float), float(reach))
        return pairs, now

    def _pair_check(
        self, x: FloatArray, p: FloatArray, near: _Near | None
    ) -> tuple[NDArray[np.intp], FloatArray, NDArray[np.bool_]]:
        """The pairs (i < j) close enough for their straight steps x -> p to break the
        separation rule, shape (P, 2); the distance each must keep [m], shape (P,); and which do
        break it, shape (P,)."""
        step = np.sqrt(np.sum((p - x) ** 2, axis=1))
        reach = self.d_s + 2.0 * float(step.max(initial=0.0)) + 1e-6
        pairs, now = self._near(x, reach, near)
        floor = np.minimum(self.d_s, now) - 1e-9
        broken = swept_min_distance(x, p, pairs) < floor
        return pairs, floor, broken

    def _broken_pairs(self, x: FloatArray, p: FloatArray, near: _Near | None = None) -> NDArray[np.intp]:
        """Pairs (i < j) whose straight steps x -> p break the separation rule, shape (P, 2)."""
        if self.d_s <= 0 or len(x) < 2:
            return np.zeros((0, 2), dtype=np.intp)
        pairs, _, broken = self._pair_check(x, p, near)
        out: NDArray[np.intp] = pairs[broken]
        return out

    def _hold(self, x: FloatArray, p: FloatArray, held: NDArray[np.bool_], pairs_clean: bool = False,
              near: _Near | None = None) -> None:
        """The fallback, in place on ``p`` and ``held``: agents that break a rule on their own
        hold; then, while a pair breaks the separation, one agent of it holds.

        Pairs only: one agent of a pair holds and the other may go on (both holding would leave
        two agents that need to pass each other, e.g. at a gap, stuck for good). An agent paired
        with a held one holds; otherwise the one in the most broken pairs holds (ties: the
        higher index), and the rest is checked again.

        Whether a pair is broken depends on its two agents only, so after a hold only the pairs
        of the agents just held are checked again (the candidates are found once: holding
        shortens steps, so no pair comes within reach). The result is that of checking every
        pair each round. ``pairs_clean``: the caller found no broken pair in ``p``, so unless an
        agent holds here (a held agent can be in the way of another), none is checked.
        """
        p[held] = x[held]  # held on entry (a NaN proposal): the passes before may have moved it
        solo = self.solo_violations(x, p) & ~held
        held |= solo
        p[solo] = x[solo]
        # holding never makes an agent's own command break a rule (it stays where it is), so
        # from here on only pairs can
        if self.d_s <= 0 or len(x) < 2 or (pairs_clean and not held.any()):
            return
        cand, floor, broken = self._pair_check(x, p, near)
        if not broken.any():
            return
        _hold_pairs(np.ascontiguousarray(x), p, held, np.ascontiguousarray(cand), floor, broken)

    @staticmethod
    def warm() -> None:
        """Compile the filter's loops (the fallback, the swept distances, the pair search and
        the push, the groups) now (seconds on a fresh numba cache), so the first check of a
        flight does not stall the event loop beside it (see :meth:`CoverageGrid.warm`)."""
        x = np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]])
        p = np.array([[2.0, 0.0, 0.0], [3.0, 0.0, 0.0]])  # a pair that closes to 1 m of 2
        pair = np.array([[0, 1]], dtype=np.intp)
        _hold_pairs(x, p, np.zeros(2, dtype=bool), pair, np.full(1, 2.0), np.ones(1, dtype=bool))
        swept_min_distance(x, p, pair)
        many = np.random.default_rng(0).uniform(0.0, 50.0, (_BRUTE_MAX + 2, 3))
        _close_pairs(many, 5.0)  # both ways: every pair, and buckets
        _close_pairs(x, 5.0)
        _push_rounds(p.copy(), np.ones(2, dtype=np.bool_), 2.0)
        _group_labels(2, pair)

    # -- the check ---------------------------------------------------------------------------
    def violations(self, x: FloatArray, p: FloatArray) -> NDArray[np.bool_]:
        """Agents whose command x -> p breaks a rule (the fallback's test), shape (N,)."""
        bad = self.solo_violations(x, p)
        broken = self._broken_pairs(x, p)
        bad[broken[:, 0]] = True
        bad[broken[:, 1]] = True
        return bad

    def clear_segments(self, x: FloatArray, p: FloatArray) -> NDArray[np.bool_]:
        """Which straight segments x -> p (rows, shape (M, 3)) touch no no-go box (an obstacle
        grown by the margin, an area's ceiling) and do not start inside one, shape (M,)."""
        ok = np.ones(len(x), dtype=bool)
        for lo, hi in self.no_go:
            hit, _, _, inside = segment_box_hits(x, p, lo, hi)
            ok &= ~(hit | inside)
        return ok

    def solo_violations(self, x: FloatArray, p: FloatArray) -> NDArray[np.bool_]:
        """Agents whose own command breaks the step cap, the geofence or an obstacle, shape (N,)."""
        bad = np.zeros(len(x), dtype=bool)
        bad |= self.caps.outside(p - x, tol=1e-9 * (1.0 + self.cap))
        bad |= np.any((p < self.keep_lo - 1e-9) | (p > self.keep_hi + 1e-9), axis=1)
        for lo, hi in self.no_go:
            hit, _, _, inside = segment_box_hits(x, p, lo, hi)
            # From inside, only a step that leaves is allowed.
            end_in = np.all((p > lo) & (p < hi), axis=1)
            bad |= hit | (inside & end_in & np.any(p != x, axis=1))
        return bad

    def apply(self, x: FloatArray, p: FloatArray) -> tuple[FloatArray, SafetyReport]:
        """Commanded positions from current ``x`` and proposed ``p`` (both (N, 3)) [m]."""
        x = np.asarray(x, dtype=float)
        p = np.array(p, dtype=float)
        if p.shape != x.shape:
            raise ValueError("current and proposed positions must have the same shape")
        rep = SafetyReport()
        # A NaN or infinite proposal is never flown: the agent holds.
        nonfinite = ~np.all(np.isfinite(p), axis=1)
        p[nonfinite] = x[nonfinite]
        p, rep.capped = self._cap(x, p)
        p, rep.fenced = self._fence(p)
        p, rep.slid = self._slide(x, p)
        movable = np.ones(len(x), dtype=bool)
        p, rep.pushed = self._push(p, movable)
        if rep.pushed:  # pushed positions are capped, fenced and slid again
            p, _ = self._cap(x, p)
            p, _ = self._fence(p)
            p, _ = self._slide(x, p)
        near = None
        if self.d_s > 0 and len(x) > _BRUTE_MAX:
            # the pairs both checks below start from, found once: every step is capped by now
            # (a longer one, fenced from outside the fence, makes them look again)
            reach = self.d_s + 2.0 * self.cap + 1e-6
            near = _Near(reach, *self._near(x, reach, None))
        p, grouped = self._move_together(x, p, near)
        held = nonfinite.copy()
        self._hold(x, p, held, pairs_clean=grouped is None, near=near)
        rep.held = [int(i) for i in np.flatnonzero(held)]
        return p, rep


@dataclass(frozen=True)
class _Near:
    """The pairs of one set of positions within ``reach`` [m], and their distances [m]."""

    reach: float
    pairs: NDArray[np.intp]
    now: FloatArray


def _exit_point(x: FloatArray, lo: FloatArray, hi: FloatArray) -> FloatArray:
    """The nearest point just outside the box for points inside it, shape (M, 3)."""
    out = x.copy()
    below = x - lo
    above = hi - x
    dist = np.concatenate([below, above], axis=1)  # (M, 6)
    k = dist.argmin(axis=1)
    rows = np.arange(len(x))
    ax = k % 3
    to_lo = k < 3
    out[rows, ax] = np.where(to_lo, lo[ax] - _BACKOFF_M, hi[ax] + _BACKOFF_M)
    return out


@_compiled
def _close_pairs(p: FloatArray, r: float) -> tuple[NDArray[np.intp], FloatArray]:  # pragma: no cover - compiled
    """The pairs (i < j) of the points ``p`` (N, 3) closer than ``r``, shape (P, 2), and their
    distances, shape (P,) (the squared distance summed axis by axis).

    Up to :data:`_BRUTE_MAX` points every pair is checked, in order (by i, then j); above, the
    points are sorted into cubic buckets at least ``r`` wide (a counting sort), and the points of
    each bucket are checked against those of its own and of the 26 round it (each pair once), in
    bucket order. One compiled pass instead of a k-d tree built and queried three times per
    iteration."""
    n = p.shape[0]
    r2 = r * r
    if n <= _BRUTE_MAX:
        out = np.empty((max(n * (n - 1) // 2, 1), 2), dtype=np.intp)
        dist = np.empty(out.shape[0])
        npair = 0
        for i in range(n):
            for j in range(i + 1, n):
                s2 = _rows_apart2(p, i, j)
                if s2 < r2:
                    out[npair, 0] = i
                    out[npair, 1] = j
                    dist[npair] = math.sqrt(s2)
                    npair += 1
        return out[:npair].copy(), dist[:npair].copy()
    lo = np.empty(3)
    ext = np.empty(3)
    for d in range(3):
        lo[d] = p[:, d].min()
        ext[d] = p[:, d].max() - lo[d]
    nb = np.ones(3, dtype=np.int64)
    h = r if r > 0.0 else 1.0
    while True:  # at most about 8 buckets per point (wider buckets for a wide spread)
        tot = 1.0
        for d in range(3):
            tot *= float(int(ext[d] / h) + 1)
        if tot <= 8.0 * n + 64.0:
            break
        h *= 2.0
    for d in range(3):
        nb[d] = int(ext[d] / h) + 1
    nb0, nb1, nb2 = nb[0], nb[1], nb[2]
    start, order = _counting_sort(_bucket_ids(p, lo, h, nb, 3), nb0 * nb1 * nb2)
    ps = np.empty((n, 3))  # the points in bucket order, for sequential reads
    for t in range(n):
        for d in range(3):
            ps[t, d] = p[order[t], d]
    # the pairs checked bound the pairs found: room for them all when that is not much,
    # else a counting pass first
    bound = _scan_pairs(ps, order, start, nb0, nb1, nb2, r2, np.empty((0, 2), dtype=np.intp), np.empty(0), 0)
    if bound > 4_000_000:
        bound = _scan_pairs(ps, order, start, nb0, nb1, nb2, r2, np.empty((0, 2), dtype=np.intp), np.empty(0), 1)
    out = np.empty((bound, 2), dtype=np.intp)
    dist = np.empty(bound)
    npair = _scan_pairs(ps, order, start, nb0, nb1, nb2, r2, out, dist, 2)
    return out[:npair].copy(), dist[:npair].copy()


@_inlined
def _rows_apart2(p: FloatArray, i: int, j: int) -> float:  # pragma: no cover - compiled
    """The squared distance between rows i and j of ``p`` (shape (M, 3)), axis by axis in order."""
    e = p[i, 0] - p[j, 0]
    s2 = e * e
    e = p[i, 1] - p[j, 1]
    s2 += e * e
    e = p[i, 2] - p[j, 2]
    s2 += e * e
    return float(s2)


@_compiled
def _scan_pairs(ps: FloatArray, order: NDArray[np.int64], start: NDArray[np.int64], nb0: int, nb1: int, nb2: int,
                r2: float, out: NDArray[np.intp], dist: FloatArray, mode: int) -> int:  # pragma: no cover - compiled
    """:func:`_close_pairs`'s scan of the buckets: each bucket with itself and with the 13 of
    its 26 neighbours that come after it in (i0, i1, i2) order, so each pair once. ``mode`` 0:
    count the pairs checked; 1: count the pairs closer than sqrt(``r2``); 2: write those into
    ``out`` and their distances into ``dist``. Returns the count."""
    npair = 0
    for c0 in range(nb0):
        for c1 in range(nb1):
            for c2 in range(nb2):
                b = (c0 * nb1 + c1) * nb2 + c2
                if start[b] == start[b + 1]:
                    continue
                for o0 in range(0, 2):
                    if c0 + o0 >= nb0:
                        continue
                    for o1 in range(-1 if o0 else 0, 2):
                        if c1 + o1 < 0 or c1 + o1 >= nb1:
                            continue
                        for o2 in range(-1 if (o0 or o1) else 0, 2):
                            if c2 + o2 < 0 or c2 + o2 >= nb2:
                                continue
                            b2 = ((c0 + o0) * nb1 + (c1 + o1)) * nb2 + (c2 + o2)
                            if mode == 0:
                                m = start[b + 1] - start[b]
                                npair += m * (m - 1) // 2 if b2 == b else m * (start[b2 + 1] - start[b2])
                                continue
                            for t in range(start[b], start[b + 1]):
                                u0 = t + 1 if b2 == b else start[b2]
                                for u in range(u0, start[b2 + 1]):
                                    s2 = _rows_apart2(ps, t, u)
                                    if s2 < r2:
                                        if mode == 2:
                                            i, j = order[t], order[u]
                                            out[npair, 0] = min(i, j)
                                            out[npair, 1] = max(i, j)
                                            dist[npair] = math.sqrt(s2)
                                        npair += 1
    return npair


@_compiled
def _group_labels(n: int, pairs: NDArray[np.intp]) -> NDArray[np.intp]:  # pragma: no cover - compiled
    """The connected groups of ``n`` agents linked by ``pairs`` (P, 2): each agent's label, the
    lowest index in its group (union-find)."""
    parent = np.arange(n)
    for q in range(pairs.shape[0]):
        a = pairs[q, 0]
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        b = pairs[q, 1]
        while parent[b] != b:
            parent[b] = parent[parent[b]]
            b = parent[b]
        if a < b:
            parent[b] = a
        elif b < a:
            parent[a] = b
    for k in range(n):  # parents have lower indices: one pass in index order resolves all
        parent[k] = parent[parent[k]]
    return parent


@_compiled
def _push_rounds(p: FloatArray, movable: NDArray[np.bool_], d_s: float) -> NDArray[np.bool_]:  # pragma: no cover - compiled
    """:meth:`SafetyFilter._push`'s rounds, in place on ``p`` (N, 3); returns which agents were
    pushed. Each round, every pair closer than ``d_s`` moves apart along the line joining them
    by the overlap (+ 2 mm), shared by the movable ones of the two; the moves of a round are
    summed as numpy's np.add.at summed them (the first agents' in pair order, then the
    second agents'), and added at once.

    The pairs within d_s + 2 m of where the rounds started are looked up once: while no agent
    has been pushed more than 1 m from there, every pair now closer than d_s is among them."""
    n = p.shape[0]
    pushed = np.zeros(n, dtype=np.bool_)
    margin = 1.0
    p0 = p.copy()
    cand, _ = _close_pairs(p0, d_s + 2.0 * margin)
    delta = np.empty((n, 3))
    root3 = math.sqrt(3.0)
    for _ in range(6):
        far = 0.0
        for i in range(n):
            for d in range(3):
                far = max(far, abs(p[i, d] - p0[i, d]))
        if far * root3 > margin:
            p0[:] = p
            cand, _ = _close_pairs(p0, d_s + 2.0 * margin)
        delta[:] = 0.0
        anyclose = False
        close = np.zeros(cand.shape[0], dtype=np.bool_)
        move_j = np.empty((cand.shape[0], 3))
        for c in range(cand.shape[0]):
            i = cand[c, 0]
            j = cand[c, 1]
            r0 = p[i, 0] - p[j, 0]
            r1 = p[i, 1] - p[j, 1]
            r2 = p[i, 2] - p[j, 2]
            dist = math.sqrt((r0 * r0 + r1 * r1) + r2 * r2)
            if not dist < d_s:
                continue
            anyclose = True
            if dist > 1e-9:
                s = max(dist, 1e-9)
                e0, e1, e2 = r0 / s, r1 / s, r2 / s
            else:
                e0, e1, e2 = 1.0, 0.0, 0.0
            overlap = d_s - dist + 2e-3
            wi = 1.0 if movable[i] else 0.0
            wj = 1.0 if movable[j] else 0.0
            tot = wi + wj
            share_i = wi / tot if tot > 0 else 0.0
            share_j = wj / tot if tot > 0 else 0.0
            ki = overlap * share_i
            kj = overlap * share_j
            delta[i, 0] += e0 * ki
            delta[i, 1] += e1 * ki
            delta[i, 2] += e2 * ki
            move_j[c, 0] = -e0 * kj
            move_j[c, 1] = -e1 * kj
            move_j[c, 2] = -e2 * kj
            close[c] = True
            if share_i > 0:
                pushed[i] = True
            if share_j > 0:
                pushed[j] = True
        if not anyclose:
            break
        for c in range(cand.shape[0]):  # the j sides after all the i sides, as np.add.at adds them
            if close[c]:
                j = cand[c, 1]
                for d in range(3):
                    delta[j, d] += move_j[c, d]
        for i in range(n):
            for d in range(3):
                p[i, d] = p[i, d] + delta[i, d]
    return pushed


@_compiled
def _hold_pairs(x: FloatArray, p: FloatArray, held: NDArray[np.bool_], pairs: NDArray[np.intp], floor: FloatArray,
                broken: NDArray[np.bool_]) -> None:  # pragma: no cover - compiled
    """:meth:`SafetyFilter._hold`'s loop over broken pairs, in place on ``p``, ``held`` and
    ``broken``: while a pair of ``pairs`` (P, 2) breaks the separation, hold the free agents of
    the broken pairs that have a held agent, or else the agent in the most broken pairs (ties:
    the higher index); then check again the pairs of the agents just held by
    :func:`_swept_pair`, so the same numbers to the bit. One
    compiled loop instead of a round of numpy calls per hold (64 rounds per iteration at 1,024
    agents); each round reads the list of the pairs broken so far, not every pair."""
    n = x.shape[0]
    npairs = pairs.shape[0]
    ci = pairs[:, 0]
    cj = pairs[:, 1]
    # each agent's pairs (CSR: of_pair[start[k]:start[k + 1]] are agent k's)
    start = np.zeros(n + 1, dtype=np.int64)
    for q in range(npairs):
        start[ci[q] + 1] += 1
        start[cj[q] + 1] += 1
    for k in range(n):
        start[k + 1] += start[k]
    fill = start[:-1].copy()
    of_pair = np.empty(2 * npairs, dtype=np.intp)
    for q in range(npairs):
        of_pair[fill[ci[q]]] = q
        fill[ci[q]] += 1
        of_pair[fill[cj[q]]] = q
        fill[cj[q]] += 1
    count = np.zeros(n, dtype=np.int64)
    hold = np.empty(n, dtype=np.intp)
    mark = np.zeros(n, dtype=np.bool_)
    # the pairs broken so far (a list, pairs that mended are dropped as it is read; a pair
    # listed twice would count twice, so ``listed`` says which are in it)
    live = np.empty(npairs, dtype=np.intp)
    listed = np.zeros(npairs, dtype=np.bool_)
    nlive = 0
    for q in range(npairs):
        if broken[q]:
            live[nlive] = q
            listed[q] = True
            nlive += 1
    while True:
        nhold = 0
        keep = 0
        for s in range(nlive):
            q = live[s]
            if not broken[q]:
                listed[q] = False
                continue
            live[keep] = q
            keep += 1
            a, b = ci[q], cj[q]
            if held[a] and not held[b] and not mark[b]:
                mark[b] = True
                hold[nhold] = b
                nhold += 1
            elif held[b] and not held[a] and not mark[a]:
                mark[a] = True
                hold[nhold] = a
                nhold += 1
        nlive = keep
        if nlive == 0:
            return
        if nhold == 0:
            for s in range(nlive):
                q = live[s]
                count[ci[q]] += 1
                count[cj[q]] += 1
            best = -1
            arg = 0
            for k in range(n):
                if count[k] >= best:
                    best = count[k]
                    arg = k
            for s in range(nlive):
                q = live[s]
                count[ci[q]] = 0
                count[cj[q]] = 0
            if held[arg]:  # only pairs of two held agents are left: holding cannot mend them
                return
            hold[0] = arg
            nhold = 1
        for h in range(nhold):
            k = hold[h]
            mark[k] = False
            held[k] = True
            for d in range(3):
                p[k, d] = x[k, d]
        for h in range(nhold):
            k = hold[h]
            for s in range(start[k], start[k + 1]):
                q = of_pair[s]
                broken[q] = _swept_pair(x, p, ci[q], cj[q]) < floor[q]
                if broken[q] and not listed[q]:
                    listed[q] = True
                    live[nlive] = q
                    nlive += 1
