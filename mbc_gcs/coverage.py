"""The coverage objective J on a tensor grid, evaluated exactly and fast.

J(x) = sum over grid cells q of w(q) * min_i |q - x_i|^2, where w(q) is the density integrated
over the cell (density x cell volume, with partial-cell overlap of density and obstacle boxes
counted exactly). The midpoint rule under-counts the integral of |q - x|^2 over a cell owned by one
agent by exactly the cell's second moment, sum_d h_d^2 / 12 per unit mass; that constant is added,
so J is exact for every cell away from a Voronoi boundary.

The broadcast controller needs J at K + 1 configurations that differ from a base configuration
by small displacements (the virtual chain). :meth:`CoverageGrid.chain_values` evaluates them all
from one full pass at the base: a cell whose nearest agent is more than 2 * D_max closer than its
second nearest (D_max = the largest displacement of any agent in any configuration) keeps its
owner in every configuration, so its contribution follows in closed form from per-agent moments;
only the cells near a Voronoi boundary are recomputed per configuration. The result equals the
brute-force evaluation up to floating-point rounding (tested), at a fraction of the cost.

Pure numpy (the sweep over agents of a full pass compiled with numba), no I/O. Positions are in
metres in the mission's ENU frame (x east, y north, z up),
shape (N, n) with n the grid's dimension (2: the ground plane, 3: the volume).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ("Box", "CoverageGrid", "PassResult")

FloatArray = NDArray[np.float64]

TREE_ABOVE = 48
"""Above this many agents the passes look up each cell's nearest agents in buckets (:func:`_knn`)
instead of sweeping over every agent."""

BUCKET_AGENTS = 2.0
"""About this many agents per bucket in the many-agent passes' search (:func:`_knn`: the fastest
or about so of 1, 2, 4 and 8, timed at 60 to 1,024 agents)."""

CANDIDATES = 8
"""How many nearest agents a cell near a boundary is evaluated against (many agents)."""

CANDIDATES_ABOVE = 24
"""Above this many agents, cells near a boundary are evaluated against their nearest few only."""


@dataclass(frozen=True)
class Box:
    """An axis-aligned box [lo, hi] in metres (ENU), 2 or 3 axes."""

    lo: tuple[float, ...]
    """Lower corner [m]."""
    hi: tuple[float, ...]
    """Upper corner [m]."""

    def contains(self, points: FloatArray, margin: float = 0.0) -> NDArray[np.bool_]:
        """Which points (shape (M, n), n <= len(lo)) lie inside the box grown by ``margin``."""
        n = points.shape[-1]
        lo = np.asarray(self.lo[:n]) - margin
        hi = np.asarray(self.hi[:n]) + margin
        inside: NDArray[np.bool_] = np.all((points >= lo) & (points <= hi), axis=-1)
        return inside


@dataclass
class PassResult:
    """What one full pass over the grid at a configuration gives."""

    j: float
    """J at the configuration [m^2 x mass]."""
    mass: FloatArray
    """Mass of each agent's Voronoi cell, shape (N,)."""
    centroid: FloatArray
    """Centroid of each agent's cell [m], shape (N, n); an agent with an empty cell keeps its position."""
    owner: NDArray[np.intp]
    """Index of the nearest agent for each cell, shape (M,)."""
    best_d2: NDArray[np.float32]
    """Squared distance to the nearest agent for each cell [m^2] (float32), shape (M,)."""
    gap_d: FloatArray
    """Distance to the second nearest agent minus distance to the nearest [m], shape (M,)."""
    moment: FloatArray
    """First moment sum w q of each agent's cell [m x mass], shape (N, n)."""
    spread: FloatArray
    """sum w |q - x_i|^2 over each agent's cell (midpoint rule) [m^2 x mass], shape (N,)."""
    near: tuple[FloatArray, NDArray[np.intp]] | None = None
    """With many agents: each cell's distances to its three nearest agents and their indices, shape
    (M, 3) each (the chain's candidates for most cells near a boundary)."""


def _sq_dist(pc: FloatArray, q: FloatArray) -> FloatArray:
    """Squared distances from the points ``pc`` (shape (M, C, n)) to ``q`` (shape (M, n)), shape (M, C)."""
    d2: FloatArray = pc[..., 0] - q[:, 0:1]
    d2 *= d2
    for dim in range(1, q.shape[1]):
        e = pc[..., dim] - q[:, dim : dim + 1]
        e *= e
        d2 += e
    return d2


def _axis_overlap(edges: FloatArray, lo: float, hi: float) -> FloatArray:
    """Fraction of each cell [edges[k], edges[k+1]] that lies inside [lo, hi]."""
    left = np.maximum(edges[:-1], lo)
    right = np.minimum(edges[1:], hi)
    width = edges[1:] - edges[:-1]
    frac: FloatArray = np.clip(right - left, 0.0, None) / width
    return frac


def _compiled(fn: Any) -> Any:
    """``fn`` compiled by numba (cached on disk), or as it is where numba is missing."""
    try:
        import numba
    except ImportError:  # pragma: no cover - numba is a dependency
        return fn
    return numba.njit(cache=True, nogil=True)(fn)


def _inlined(fn: Any) -> Any:
    """``fn`` compiled by numba to be inlined into the compiled functions that call it (so a
    vectorised loop stays vectorised), or as it is where numba is missing."""
    try:
        import numba
    except ImportError:  # pragma: no cover - numba is a dependency
        return fn
    return numba.njit(inline="always", cache=True)(fn)


@_inlined
def _column_to_agent2(px: Any, u: int, a0: float, a1: float, a2: float, n: int) -> Any:  # pragma: no cover - compiled
    """The squared distance from the point in column ``u`` of ``px`` (shape (n, M)) to the agent
    at (a0, a1, a2) over its first n axes, summed axis by axis in order."""
    e = px[0, u] - a0
    s2 = 0.0 + e * e
    if n > 1:
        e = px[1, u] - a1
        s2 += e * e
    if n > 2:
        e = px[2, u] - a2
        s2 += e * e
    return s2


@_compiled
def _sweep(f0: Any, f1: Any, f2: Any, weights: Any, wpoints: Any, wq2: Any) -> Any:  # pragma: no cover - compiled
    """The full pass's sweep over agents for every cell: nearest agent, the squared distances to
    the nearest and second nearest (float32, as the vectorised sweep computed them: the per-axis
    squared distances ``f0``, ``f1``, ``f2`` (shape (N, n_d), float32; ``f2`` of width 1 and
    zeros on a plane) summed in float32), the gap between them, and the owners' mass, weighted
    moment and weighted |q|^2 summed cell by cell in cell order (np.bincount's order); 2 or 3
    axes. The same numbers to the bit as the vectorised sweep.

    One line of cells (fixed first index) at a time: the agents in the outer loop and the
    line's cells in the inner one, which the compiler vectorises (no dependence from cell to
    cell); then the owners' sums in cell order, a run of cells with one owner summed in
    registers (the same additions in the same order as into memory)."""
    nagents, n0, n1, n2 = f0.shape[0], f0.shape[1], f1.shape[1], f2.shape[1]
    dims = wpoints.shape[1]
    m = n0 * n1 * n2
    owner = np.empty(m, dtype=np.intp)
    best_out = np.empty(m, dtype=np.float32)
    gap = np.empty(m)
    mass = np.zeros(nagents)
    moment = np.zeros((nagents, dims))
    q2sum = np.zeros(nagents)
    inf32 = np.float32(np.inf)
    nl = n1 * n2  # one line of cells: b major, c minor
    best = np.empty(nl, dtype=np.float32)
    second = np.empty(nl, dtype=np.float32)
    own = np.empty(nl, dtype=np.int64)
    d2 = np.empty(nl, dtype=np.float32)
    for a in range(n0):
        for i in range(nagents):
            fa = f0[i, a]
            if dims == 2:
                for b in range(n1):
                    d2[b] = fa + f1[i, b]
            else:
                for b in range(n1):
                    t = fa + f1[i, b]
                    for c in range(n2):
                        d2[b * n2 + c] = t + f2[i, c]
            if i == 0:
                for u in range(nl):
                    best[u] = d2[u]
                    second[u] = inf32
                    own[u] = 0
            else:
                for u in range(nl):
                    v = d2[u]
                    bo = best[u]
                    hi = bo if bo > v else v
                    so = second[u]
                    second[u] = hi if hi < so else so
                    lt = v < bo
                    own[u] = i if lt else own[u]
                    best[u] = v if lt else bo
        k0 = a * nl
        for u in range(nl):
            k = k0 + u
            owner[k] = own[u]
            best_out[k] = best[u]
            gap[k] = np.sqrt(np.float64(second[u])) - np.sqrt(np.float64(best[u])) if nagents > 1 else np.inf
        cur = own[0]
        sm, s0, s1, sq = mass[cur], moment[cur, 0], moment[cur, 1], q2sum[cur]
        s2 = moment[cur, 2] if dims == 3 else 0.0
        for u in range(nl):
            k = k0 + u
            o = own[u]
            if o != cur:
                mass[cur], moment[cur, 0], moment[cur, 1], q2sum[cur] = sm, s0, s1, sq
                if dims == 3:
                    moment[cur, 2] = s2
                cur = o
                sm, s0, s1, sq = mass[cur], moment[cur, 0], moment[cur, 1], q2sum[cur]
                s2 = moment[cur, 2] if dims == 3 else 0.0
            sm += weights[k]
            s0 += wpoints[k, 0]
            s1 += wpoints[k, 1]
            if dims == 3:
                s2 += wpoints[k, 2]
            sq += wq2[k]
        mass[cur], moment[cur, 0], moment[cur, 1], q2sum[cur] = sm, s0, s1, sq
        if dims == 3:
            moment[cur, 2] = s2
    return owner, best_out, gap, mass, moment, q2sum


@_compiled
def _agent_buckets(agents: Any, lo: Any, ext: Any, n: int) -> Any:  # pragma: no cover - compiled
    """The agents (N, n) sorted into a uniform grid of buckets over the box from ``lo`` with
    extents ``ext`` (length 3, the first n used): the bucket size h (about
    :data:`BUCKET_AGENTS` agents per bucket over the axes longer than a bucket), the buckets per
    axis (3; 1 past n; at most 4,096), and a counting sort, ``order[start[b]:start[b + 1]]``
    the agents of bucket b in index order (b = (i0 nb1 + i1) nb2 + i2)."""
    na = agents.shape[0]
    h = 0.0
    for _ in range(n):
        vol = 1.0
        cnt = 0
        for d in range(n):
            if ext[d] > h:
                vol *= ext[d]
                cnt += 1
        if cnt == 0:
            break
        h_new = (vol * BUCKET_AGENTS / max(na, 1)) ** (1.0 / cnt)
        if h_new == h:
            break
        h = h_new
    if not h > 0.0:
        h = 1.0
    nb = np.ones(3, dtype=np.int64)
    for d in range(n):
        nb[d] = min(int(ext[d] / h) + 1, 4096)
    start, order = _counting_sort(_bucket_ids(agents, lo, h, nb, n), nb[0] * nb[1] * nb[2])
    return h, nb, start, order


@_compiled
def _bucket_ids(x: Any, lo: Any, h: float, nb: Any, n: int) -> Any:  # pragma: no cover - compiled
    """Each point's bucket in a grid of cubes of side ``h`` from ``lo`` with ``nb`` buckets per
    axis (the first n axes of ``x``; outside points in the edge buckets): (i0 nb1 + i1) nb2 + i2."""
    ids = np.empty(x.shape[0], dtype=np.int64)
    for i in range(x.shape[0]):
        lin = 0
        for d in range(3):
            c = 0
            if d < n:
                c = min(max(int((x[i, d] - lo[d]) / h), 0), nb[d] - 1)
            lin = lin * nb[d] + c
        ids[i] = lin
    return ids


@_compiled
def _counting_sort(keys: Any, nbins: int) -> Any:  # pragma: no cover - compiled
    """The indices sorted by ``keys`` (each in 0..nbins-1), in index order within a key:
    ``order[start[b]:start[b + 1]]`` are those with key b."""
    start = np.zeros(nbins + 1, dtype=np.int64)
    for i in range(keys.shape[0]):
        start[keys[i] + 1] += 1
    for b in range(nbins):
        start[b + 1] += start[b]
    fill = start[:-1].copy()
    order = np.empty(keys.shape[0], dtype=np.int64)
    for i in range(keys.shape[0]):
        order[fill[keys[i]]] = i
        fill[keys[i]] += 1
    return start, order


@_compiled
def _knn(points: Any, agents: Any, k: int) -> Any:  # pragma: no cover - compiled
    """The ``k`` nearest agents of every point (shapes (M, n) and (N, n), n = 2 or 3): their
    distances, ascending, and indices, shape (M, k) each; ties go to the lower index, and past
    the N-th the distance is inf and the index N (as cKDTree.query pads). A squared distance
    is summed axis by axis from 0 as cKDTree sums it, so the distances are the same to the bit.

    The agents are sorted into buckets of a uniform grid (about two per bucket); a point looks
    at the buckets in rings round its own until the ring's distance passes its k-th nearest.
    """
    m, n = points.shape
    na = agents.shape[0]
    lo = np.empty(3)
    ext = np.zeros(3)
    for d in range(n):
        a = min(points[:, d].min(), agents[:, d].min()) if na else points[:, d].min()
        b = max(points[:, d].max(), agents[:, d].max()) if na else points[:, d].max()
        lo[d] = a
        ext[d] = b - a
    h, nb, start, order = _agent_buckets(agents, lo, ext, n)
    nbuck = nb[0] * nb[1] * nb[2]
    dist = np.empty((m, k))
    idx = np.empty((m, k), dtype=np.intp)
    bd = np.empty(k)
    bi = np.empty(k, dtype=np.intp)
    cc = np.zeros(3, dtype=np.int64)
    # the agents of the block of buckets round the last point's bucket, gathered once for the
    # run of points (cells in grid order) that share it
    cand_i = np.empty(na, dtype=np.intp)
    cand_x = np.empty((na, 3))
    # the points taken bucket by bucket (a counting sort), so each block is gathered once
    pbucket = _bucket_ids(points, lo, h, nb, n)
    pbeg, porder = _counting_sort(pbucket, nbuck)
    if k == 3:
        _knn3_buckets(points, agents, lo, h, nb, start, order, pbeg, porder, dist, idx)
        return dist, idx
    ncand = 0
    last = -1
    for tp in range(m):
        p = porder[tp]
        for s in range(k):
            bd[s] = np.inf
            bi[s] = na
        lin = pbucket[p]
        for d in range(3):
            cc[d] = 0
            if d < n:
                cc[d] = min(max(int((points[p, d] - lo[d]) / h), 0), nb[d] - 1)
        if lin != last:
            last = lin
            ncand = 0
            for i0 in range(max(cc[0] - 1, 0), min(cc[0] + 1, nb[0] - 1) + 1):
                for i1 in range(max(cc[1] - 1, 0), min(cc[1] + 1, nb[1] - 1) + 1):
                    for i2 in range(max(cc[2] - 1, 0), min(cc[2] + 1, nb[2] - 1) + 1):
                        b = (i0 * nb[1] + i1) * nb[2] + i2
                        for t in range(start[b], start[b + 1]):
                            cand_i[ncand] = order[t]
                            ncand += 1
            cand_i[:ncand].sort()  # in index order: a strict < then keeps ties in index order
            for t in range(ncand):
                for d in range(n):
                    cand_x[t, d] = agents[cand_i[t], d]
        for t in range(ncand):
            s2 = 0.0
            for d in range(n):
                e = points[p, d] - cand_x[t, d]
                s2 += e * e
            _insert(bd, bi, s2, cand_i[t])
        bound = np.inf
        for d in range(n):
            if cc[d] - 1 > 0:
                bound = min(bound, points[p, d] - (lo[d] + (cc[d] - 1) * h))
            if cc[d] + 1 < nb[d] - 1:
                bound = min(bound, (lo[d] + (cc[d] + 2) * h) - points[p, d])
        if not (bound == np.inf or bd[k - 1] < bound * bound):
            # the k-th nearest may lie beyond the block: on ring by ring
            _knn_rings(points, p, agents, lo, h, nb, cc, start, order, bd, bi)
        for s in range(k):
            dist[p, s] = np.sqrt(bd[s])
            idx[p, s] = bi[s]
    return dist, idx


@_compiled
def _knn3_buckets(points: Any, agents: Any, lo: Any, h: float, nb: Any, start: Any, order: Any, pbeg: Any, porder: Any,
                  dist: Any, idx: Any) -> None:  # pragma: no cover - compiled
    """:func:`_knn` for k = 3 (the full pass), into ``dist`` and ``idx``: a bucket's points
    (``porder[pbeg[b]:pbeg[b + 1]]``) at once against the agents of the block round it, the
    agents in index order in the outer loop and the points in the inner one, which the
    compiler vectorises: a pass for the three smallest distances, a pass for whose they are
    (ties in index order); then, point by point, the rings beyond the block where the third
    nearest may lie outside it. The same distances and indices as one point at a time."""
    m, n = points.shape
    na = agents.shape[0]
    nbuck = nb[0] * nb[1] * nb[2]
    cand_i = np.empty(na, dtype=np.intp)
    width = 1
    for b in range(nbuck):
        width = max(width, pbeg[b + 1] - pbeg[b])
    px = np.zeros((3, width))
    b0 = np.empty(width)
    b1 = np.empty(width)
    b2 = np.empty(width)
    j0 = np.empty(width, dtype=np.intp)
    j1 = np.empty(width, dtype=np.intp)
    j2 = np.empty(width, dtype=np.intp)
    bd = np.empty(3)
    bi = np.empty(3, dtype=np.intp)
    cc = np.zeros(3, dtype=np.int64)
    for b in range(nbuck):
        npt = pbeg[b + 1] - pbeg[b]
        if npt == 0:
            continue
        cc[2] = b % nb[2]
        cc[1] = (b // nb[2]) % nb[1]
        cc[0] = b // (nb[1] * nb[2])
        ncand = 0
        for i0 in range(max(cc[0] - 1, 0), min(cc[0] + 1, nb[0] - 1) + 1):
            for i1 in range(max(cc[1] - 1, 0), min(cc[1] + 1, nb[1] - 1) + 1):
                for i2 in range(max(cc[2] - 1, 0), min(cc[2] + 1, nb[2] - 1) + 1):
                    bb = (i0 * nb[1] + i1) * nb[2] + i2
                    for t in range(start[bb], start[bb + 1]):
                        cand_i[ncand] = order[t]
                        ncand += 1
        cand_i[:ncand].sort()  # in index order: a strict < then keeps ties in index order
        for u in range(npt):
            p = porder[pbeg[b] + u]
            for d in range(n):
                px[d, u] = points[p, d]
            b0[u] = np.inf
            b1[u] = np.inf
            b2[u] = np.inf
            j0[u] = na
            j1[u] = na
            j2[u] = na
        # first the three smallest squared distances (a min/max network), then whose they
        # are: the first candidate (in index order) at the nearest's distance, the next one
        # at the second's (not the first), the next at the third's (neither)
        for t in range(ncand):
            j = cand_i[t]
            a0 = agents[j, 0]
            a1 = agents[j, 1] if n > 1 else 0.0
            a2 = agents[j, 2] if n > 2 else 0.0
            for u in range(npt):
                s2 = _column_to_agent2(px, u, a0, a1, a2, n)
                x0 = b0[u]
                x1 = b1[u]
                b2[u] = min(b2[u], max(x1, s2))
                b1[u] = min(x1, max(x0, s2))
                b0[u] = min(x0, s2)
        for t in range(ncand):
            j = cand_i[t]
            a0 = agents[j, 0]
            a1 = agents[j, 1] if n > 1 else 0.0
            a2 = agents[j, 2] if n > 2 else 0.0
            for u in range(npt):
                s2 = _column_to_agent2(px, u, a0, a1, a2, n)
                n0 = j if (s2 == b0[u] and j0[u] == na) else j0[u]
                n1 = j if (s2 == b1[u] and j1[u] == na and n0 != j) else j1[u]
                j2[u] = j if (s2 == b2[u] and j2[u] == na and n0 != j and n1 != j) else j2[u]
                j0[u] = n0
                j1[u] = n1
        for u in range(npt):
            p = porder[pbeg[b] + u]
            bd[0], bd[1], bd[2] = b0[u], b1[u], b2[u]
            bi[0], bi[1], bi[2] = j0[u], j1[u], j2[u]
            bound = np.inf
            for d in range(n):
                if cc[d] - 1 > 0:
                    bound = min(bound, points[p, d] - (lo[d] + (cc[d] - 1) * h))
                if cc[d] + 1 < nb[d] - 1:
                    bound = min(bound, (lo[d] + (cc[d] + 2) * h) - points[p, d])
            if not (bound == np.inf or bd[2] < bound * bound):
                _knn_rings(points, p, agents, lo, h, nb, cc, start, order, bd, bi)
            for s in range(3):
                dist[p, s] = np.sqrt(bd[s])
                idx[p, s] = bi[s]


@_compiled
def _insert(bd: Any, bi: Any, s2: float, j: int) -> None:  # pragma: no cover - compiled
    """Put agent ``j`` at squared distance ``s2`` into the k nearest so far (``bd`` ascending,
    ``bi`` their indices; ties in index order), if it is one of them."""
    k = bd.shape[0]
    if s2 < bd[k - 1] or (s2 == bd[k - 1] and j < bi[k - 1]):
        u = k - 1
        while u > 0 and (s2 < bd[u - 1] or (s2 == bd[u - 1] and j < bi[u - 1])):
            bd[u] = bd[u - 1]
            bi[u] = bi[u - 1]
            u -= 1
        bd[u] = s2
        bi[u] = j


@_compiled
def _knn_rings(points: Any, p: int, agents: Any, lo: Any, h: float, nb: Any, cc: Any, start: Any, order: Any,
               bd: Any, bi: Any) -> None:  # pragma: no cover - compiled
    """:func:`_knn`'s search for one point ``p`` whose k nearest the block round its bucket
    may not hold: the rings of buckets round its own (``cc``) from the second on, into ``bd``
    and ``bi`` (which hold the block's nearest)."""
    n = points.shape[1]
    k = bd.shape[0]
    r = 2
    while True:
        for i0 in range(max(cc[0] - r, 0), min(cc[0] + r, nb[0] - 1) + 1):
            for i1 in range(max(cc[1] - r, 0), min(cc[1] + r, nb[1] - 1) + 1):
                for i2 in range(max(cc[2] - r, 0), min(cc[2] + r, nb[2] - 1) + 1):
                    if max(abs(i0 - cc[0]), max(abs(i1 - cc[1]), abs(i2 - cc[2]))) != r:
                        continue
                    b = (i0 * nb[1] + i1) * nb[2] + i2
                    for t in range(start[b], start[b + 1]):
                        j = order[t]
                        s2 = 0.0
                        for d in range(n):
                            e = points[p, d] - agents[j, d]
                            s2 += e * e
                        _insert(bd, bi, s2, j)
        # an agent outside the rings so far lies beyond a face of their box that has
        # buckets beyond it: at least the distance to the nearest such face away
        bound = np.inf
        for d in range(n):
            if cc[d] - r > 0:
                bound = min(bound, points[p, d] - (lo[d] + (cc[d] - r) * h))
            if cc[d] + r < nb[d] - 1:
                bound = min(bound, (lo[d] + (cc[d] + r + 1) * h) - points[p, d])
        if bound == np.inf or bd[k - 1] < bound * bound:
            break
        r += 1


@_compiled
def _candidate_sums(post: Any, q: Any, w: Any, cand: Any, need: Any) -> Any:  # pragma: no cover - compiled
    """sum_u w[u] min_s |post[cand[u, s], c] - q[u]|^2 over the first ``need[u]`` candidates of
    each cell u, for every configuration c: shape (C,). ``post`` (N, C, n): each agent's
    positions in the configurations; ``q`` (U, n). The squared distances are summed axis by
    axis, the cells in order. The configurations in the inner loop (one agent's are side by
    side in memory), which the compiler vectorises; 2 or 3 axes."""
    nconf = post.shape[1]
    n = q.shape[1]
    out = np.zeros(nconf)
    best = np.empty(nconf)
    for u in range(q.shape[0]):
        best[:] = np.inf
        q0 = q[u, 0]
        q1 = q[u, 1]
        q2 = q[u, 2] if n == 3 else 0.0
        for s in range(need[u]):
            pj = post[cand[u, s]]
            if n == 2:
                for c in range(nconf):
                    e0 = pj[c, 0] - q0
                    e1 = pj[c, 1] - q1
                    d2 = e0 * e0 + e1 * e1
                    best[c] = d2 if d2 < best[c] else best[c]
            else:
                for c in range(nconf):
                    e0 = pj[c, 0] - q0
                    e1 = pj[c, 1] - q1
                    e2 = pj[c, 2] - q2
                    d2 = (e0 * e0 + e1 * e1) + e2 * e2
                    best[c] = d2 if d2 < best[c] else best[c]
        wu = w[u]
        for c in range(nconf):
            out[c] += best[c] * wu
    return out


@_compiled
def _positions_by_agent(x: Any, disp: Any) -> Any:  # pragma: no cover - compiled
    """x + disp with each agent's configurations side by side: shape (N, C, n) from ``x``
    (N, n) and ``disp`` (C, N, n)."""
    nconf, nagents, n = disp.shape
    out = np.empty((nagents, nconf, n))
    for c in range(nconf):
        for i in range(nagents):
            for d in range(n):
                out[i, c, d] = x[i, d] + disp[c, i, d]
    return out


@_compiled
def _reach_candidates(q: Any, agents: Any, d0: Any, reach: float, kc: int) -> Any:  # pragma: no cover - compiled
    """For each point of ``q`` (U, n) whose nearest agent is ``d0[u]`` away: the agents whose
    distance is within ``reach`` of that, ``d - d0[u] <= reach`` (d the square root of the
    squared distance summed axis by axis, as :func:`_knn` gives it), up to ``kc`` of them,
    shape (U, kc); and how many there are, shape (U,), counted up to kc + 1 (more than kc:
    the list is not complete). The agents are sorted into buckets (about two per bucket) and
    a point looks at the buckets its reach can touch."""
    m, n = q.shape
    lo = np.zeros(3)
    ext = np.zeros(3)
    for d in range(n):
        lo[d] = agents[:, d].min()
        ext[d] = agents[:, d].max() - lo[d]
    h, nb, start, order = _agent_buckets(agents, lo, ext, n)
    cand = np.zeros((m, kc), dtype=np.intp)
    count = np.zeros(m, dtype=np.int64)
    blo = np.zeros(3, dtype=np.int64)
    bhi = np.zeros(3, dtype=np.int64)
    for u in range(m):
        r = (d0[u] + reach) * (1.0 + 1e-9) + 1e-9  # the box of buckets a little wider than the reach
        for d in range(3):
            if d < n:
                blo[d] = min(max(int(np.floor((q[u, d] - r - lo[d]) / h)), 0), nb[d] - 1)
                bhi[d] = min(max(int(np.floor((q[u, d] + r - lo[d]) / h)), 0), nb[d] - 1)
            else:
                blo[d] = 0
                bhi[d] = 0
        k = 0
        for i0 in range(blo[0], bhi[0] + 1):
            for i1 in range(blo[1], bhi[1] + 1):
                for i2 in range(blo[2], bhi[2] + 1):
                    b = (i0 * nb[1] + i1) * nb[2] + i2
                    for t in range(start[b], start[b + 1]):
                        j = order[t]
                        e = q[u, 0] - agents[j, 0]
                        s2 = e * e
                        for d in range(1, n):
                            e = q[u, d] - agents[j, d]
                            s2 += e * e
                        if np.sqrt(s2) - d0[u] <= reach:
                            if k < kc:
                                cand[u, k] = j
                            k += 1
                    if k > kc:
                        break
                if k > kc:
                    break
            if k > kc:
                break
        count[u] = min(k, kc + 1)
    return cand, count


@_compiled
def _unsafe_cells(gap: Any, best_d2: Any, reach: float) -> Any:  # pragma: no cover - compiled
    """The cells whose owner may change when every agent moves by at most (``reach`` - 1e-3) / 2:
    ``gap <= reach + 1e-6 sqrt(best_d2)``, the threshold in float32 as numpy computes it from
    the float32 ``best_d2`` (the Python float ``reach`` taken to float32), shape (U,), ascending."""
    m = gap.shape[0]
    out = np.empty(m, dtype=np.intp)
    r32 = np.float32(reach)
    tiny = np.float32(1e-6)
    u = 0
    for k in range(m):
        if gap[k] <= np.float64(r32 + tiny * np.sqrt(best_d2[k])):
            out[u] = k
            u += 1
    return out[:u].copy()


@_compiled
def _brute_sums(pos: Any, q: Any, w: Any) -> Any:  # pragma: no cover - compiled
    """sum_u w[u] min_i |pos[c, i] - q[u]|^2 for every configuration c, shape (C,): the unsafe
    cells of a few agents against every agent. ``pos`` (C, N, n), ``q`` (U, n); the squared
    distances summed axis by axis, the cells in order."""
    nconf, nagents, n = pos.shape
    out = np.zeros(nconf)
    for c in range(nconf):
        acc = 0.0
        for u in range(q.shape[0]):
            best = np.inf
            for i in range(nagents):
                e = pos[c, i, 0] - q[u, 0]
                d2 = e * e
                for dd in range(1, n):
                    e = pos[c, i, dd] - q[u, dd]
                    d2 += e * e
                if d2 < best:
                    best = d2
            acc += best * w[u]
        out[c] = acc
    return out


@_compiled
def _spread_centroids(x: Any, mass: Any, moment: Any, q2sum: Any) -> Any:  # pragma: no cover - compiled
    """Each agent's part of J, sum w |q - x_i|^2 = sum w |q|^2 - 2 x_i . sum w q + m_i |x_i|^2
    (float64), shape (N,); the centroids (an agent that owns nothing keeps its position),
    shape (N, n); and the parts' sum, in index order."""
    nagents, n = x.shape
    spread = np.empty(nagents)
    centroid = np.empty((nagents, n))
    total = 0.0
    for i in range(nagents):
        xm = x[i, 0] * moment[i, 0]
        xx = x[i, 0] * x[i, 0]
        for d in range(1, n):
            xm += x[i, d] * moment[i, d]
            xx += x[i, d] * x[i, d]
        spread[i] = (q2sum[i] - 2.0 * xm) + mass[i] * xx
        total += spread[i]
        for d in range(n):
            centroid[i, d] = moment[i, d] / mass[i] if mass[i] > 0 else x[i, d]
    return spread, centroid, total


class CoverageGrid:
    """A tensor grid over a box with a density, and the J evaluations on it.

    Args:
        lo: lower corner of the covered box [m], length n (2 or 3).
        hi: upper corner [m], length n.
        cell_m: target cell size [m]; each axis gets round(L / cell_m) cells (at least 1).
        density_boxes: (box, weight) pairs; inside a box the density is ``weight`` (later boxes
            override earlier ones, partial cells blended by overlap); elsewhere it is 1.
        holes: boxes with no density (the inside of obstacles); partial cells by overlap.
    """

    def __init__(
        self,
        lo: Sequence[float],
        hi: Sequence[float],
        cell_m: float,
        density_boxes: Sequence[tuple[Box, float]] = (),
        holes: Sequence[Box] = (),
    ) -> None:
        self.lo = np.asarray(lo, dtype=float)
        self.hi = np.asarray(hi, dtype=float)
        self.n = len(self.lo)
        if self.n not in (2, 3) or len(self.hi) != self.n:
            raise ValueError("a coverage grid has 2 or 3 axes")
        counts = [max(1, int(round((h - lo) / cell_m))) for lo, h in zip(self.lo, self.hi)]
        self.edges = [np.linspace(lo, h, c + 1) for lo, h, c in zip(self.lo, self.hi, counts)]
        self.axes = [0.5 * (e[:-1] + e[1:]) for e in self.edges]
        """Cell centres per axis [m]."""
        self.cell = np.array([e[1] - e[0] for e in self.edges])
        """Cell size per axis [m]."""
        self.shape = tuple(counts)

        density = np.ones(self.shape)
        for box, weight in density_boxes:
            frac = self._box_fraction(box)
            density = density * (1.0 - frac) + weight * frac
        for box in holes:
            density = density * (1.0 - self._box_fraction(box))
        if np.any(density < 0):
            raise ValueError("density must not be negative")
        self.weights = (density * float(np.prod(self.cell))).ravel()
        """Mass of each cell (density x volume), flattened in C order, shape (M,)."""
        self.total_mass = float(self.weights.sum())
        if self.total_mass <= 0:
            raise ValueError("the density has no mass: nothing to cover")
        self.cell_second_moment = float(np.sum(self.cell**2) / 12.0)
        """Mean squared distance from a cell's centre over the cell [m^2]."""
        mesh = np.meshgrid(*self.axes, indexing="ij")
        self.points = np.stack([m.ravel() for m in mesh], axis=1)
        """Cell centres, shape (M, n) [m]."""
        self._wpoints = self.points * self.weights[:, None]
        self._wq2 = self.weights * np.sum(self.points**2, axis=1)
        keep = self.weights > 0
        self._active = np.flatnonzero(keep)
        self._all_active = bool(keep.all())

    @property
    def cells(self) -> int:
        """Number of cells M."""
        return int(self.weights.size)

    def _box_fraction(self, box: Box) -> FloatArray:
        fracs = []
        for d in range(self.n):
            if d < len(box.lo):
                fracs.append(_axis_overlap(self.edges[d], box.lo[d], box.hi[d]))
            else:
                fracs.append(np.ones(self.shape[d]))
        out = fracs[0]
        for f in fracs[1:]:
            out = np.multiply.outer(out, f)
        return np.asarray(out)

    def warm(self) -> None:
        """Compile the full pass's kernel now (a few seconds on a fresh numba cache, a tenth of
        a second to load it from the cache), with the argument types a real pass gives it, so
        the first pass of a flight does not stop the event loop it runs beside: a stall of
        more than COM_OF_LOSS_T (1 s on PX4) trips every vehicle's offboard-loss failsafe."""
        x = np.stack([self.lo, self.hi])
        self.full_pass(x)
        _knn(self.points[:2], np.ascontiguousarray(x), 2)  # the many-agent passes' search
        # and the many-agent chain's sums over its candidates (shapes as _unsafe_tree gives them)
        _candidate_sums(np.ascontiguousarray(x[:, None, :]), self.points[:1].copy(), self.weights[:1].copy(),
                        np.zeros((1, 1), dtype=np.intp), np.ones(1, dtype=np.int64))
        # the chain's choice of the cells near a boundary, and their sums for a few agents
        _unsafe_cells(np.zeros(1), np.zeros(1, dtype=np.float32), 1.0)
        _reach_candidates(self.points[:1].copy(), np.ascontiguousarray(x), np.zeros(1), 1.0, CANDIDATES)
        _positions_by_agent(np.ascontiguousarray(x), np.ascontiguousarray(x[None, :, :]))
        _brute_sums(np.ascontiguousarray(x[None, :, :]), self.points[:1].copy(), self.weights[:1].copy())

    # -- full passes -------------------------------------------------------------------------
    def _sq_dist_fields(self, x: FloatArray) -> list[FloatArray]:
        """Per-axis squared distances: list over axes of shape (N, n_d)."""
        return [
            ((self.axes[d][None, :] - x[:, d : d + 1]) ** 2).astype(np.float32)
            for d in range(self.n)
        ]

    def full_pass(self, x: FloatArray) -> PassResult:
        """Nearest and second-nearest agent of every cell, J, masses and centroids at ``x``.

        Args:
            x: agent positions [m], shape (N, n).
        """
        x = np.asarray(x, dtype=float)
        nagents = x.shape[0]
        if nagents > TREE_ABOVE:
            return self._bucket_pass(x)
        fields = self._sq_dist_fields(x)
        # float32 for the sweep over agents; only the owner and the gap come out of it. Cells
        # near a boundary, where float32 rounding could matter, are unsafe in chain_values and
        # recomputed in float64; the squared distances are recomputed in float64.
        f2 = fields[2] if self.n == 3 else np.zeros((nagents, 1), dtype=np.float32)
        owner, best32, gap, mass, moment, q2sum = _sweep(fields[0], fields[1], f2, self.weights, self._wpoints, self._wq2)
        return self._finish_pass(x, owner, best32, gap, sums=(mass, moment, q2sum))

    def _bucket_pass(self, x: FloatArray) -> PassResult:
        """The full pass for many agents: the three nearest agents of each cell, from buckets."""
        d, idx = _knn(self.points, np.ascontiguousarray(x), 3 if len(x) >= 3 else 2)
        res = self._finish_pass(x, idx[:, 0], (d[:, 0] ** 2).astype(np.float32), d[:, 1] - d[:, 0])
        if d.shape[1] == 3:
            res.near = (d, idx)
        return res

    def _finish_pass(
        self, x: FloatArray, owner: NDArray[np.intp], best32: NDArray[np.floating[Any]], gap: FloatArray,
        sums: tuple[FloatArray, FloatArray, FloatArray] | None = None,
    ) -> PassResult:
        """The pass's masses, moments, centroids and J from its owners (``sums``: the owners'
        mass, weighted moment and weighted |q|^2, if the sweep summed them already)."""
        nagents = x.shape[0]
        w = self.weights
        if sums is not None:
            mass, moment, q2sum = sums
        else:
            mass = np.bincount(owner, weights=w, minlength=nagents).astype(np.float64, copy=False)
            moment = np.empty((nagents, self.n))
            for d in range(self.n):
                moment[:, d] = np.bincount(owner, weights=self._wpoints[:, d], minlength=nagents)
            q2sum = np.bincount(owner, weights=self._wq2, minlength=nagents).astype(np.float64, copy=False)
        spread, centroid, total = _spread_centroids(np.ascontiguousarray(x), mass, moment, q2sum)
        j = total + self.total_mass * self.cell_second_moment
        return PassResult(
            j=j,
            mass=mass,
            centroid=centroid,
            owner=owner,
            best_d2=best32,
            gap_d=gap,
            moment=moment,
            spread=spread,
        )

    def _unsafe_tree(
        self, x: FloatArray, post: FloatArray, q: FloatArray, wu: FloatArray, base: PassResult, d_max: float,
        cells: NDArray[np.intp] | None = None,
    ) -> FloatArray:
        """Unsafe cells' part of J for many agents: only the agents that can be nearest count.

        A cell's candidates are the agents at the base within 2 d_max of its nearest (distances
        move by at most d_max, so no other can be nearest in any configuration), when there are
        at most k of them; cells with more are done against every agent. ``cells``: the
        indices of the cells ``q``, to take the three nearest from the base pass where it has
        them (a cell whose third nearest is out of reach needs no more).
        """
        nagents = x.shape[0]
        kc = min(nagents, CANDIDATES)
        reach = 2.0 * d_max + 1e-3
        out = np.zeros(post.shape[1])
        if base.near is not None and cells is not None and kc >= 3:
            # most cells near a boundary have only two candidates, which the base pass's three
            # nearest show; the others look for the agents within reach
            d3, i3 = base.near[0][cells], base.near[1][cells]
            cand = np.zeros((len(q), kc), dtype=np.intp)
            cand[:, :3] = i3
            need = 1 + (d3[:, 1] - d3[:, 0] <= reach) + (d3[:, 2] - d3[:, 0] <= reach)
            more = np.flatnonzero(need == 3)
            if more.size:
                cm, need[more] = _reach_candidates(q[more], np.ascontiguousarray(x), d3[more, 0], reach, kc)
                cand[more] = cm
            complete = need <= kc
        else:
            d, cand = _knn(np.ascontiguousarray(q), np.ascontiguousarray(x), min(nagents, kc + 1))
            complete = np.ones(len(q), dtype=bool) if d.shape[1] <= kc else d[:, kc] - d[:, 0] > reach
            cand = cand[:, :kc]
            # A cell needs only its candidates within the nearest's distance + 2 d_max: the
            # others cannot be nearest in any configuration.
            need = np.maximum(np.sum(d[:, :kc] - d[:, :1] <= reach, axis=1), 1)
        ok = np.flatnonzero(complete)
        if ok.size:
            out += _candidate_sums(post, q[ok], wu[ok], np.ascontiguousarray(cand[ok]),
                                   np.ascontiguousarray(need[ok]))
        rest = np.flatnonzero(~complete)
        if rest.size:
            qr, wr = q[rest], wu[rest]
            for c in range(post.shape[1]):
                dd, _ = _knn(qr, np.ascontiguousarray(post[:, c]), 1)
                out[c] += (dd[:, 0] ** 2) @ wr
        return out

    def refined_value(self, x: FloatArray, base: PassResult | None = None, sub: int | None = None) -> float:
        """J at ``x`` with the cells that straddle a Voronoi boundary integrated on a finer grid.

        A cell whose second-nearest agent is farther than its nearest by more than the cell's
        diagonal is owned by one agent throughout, and its midpoint term (with the second-moment
        correction) is exact; only the other cells are split into ``sub`` parts per axis (default
        4 in 2D, 3 in 3D). This is the J that metrics report; the controller uses the midpoint J,
        whose differences are what the broadcast needs.

        Args:
            x: positions [m], shape (N, n).
            base: the full pass at ``x`` if already computed.
            sub: subdivisions per axis of a boundary cell.
        """
        x = np.asarray(x, dtype=float)
        if base is None:
            base = self.full_pass(x)
        s = sub or (4 if self.n == 2 else 3)
        diag = float(np.sqrt(np.sum(self.cell**2)))
        idx = np.flatnonzero((base.gap_d < diag + 1e-6) & (self.weights > 0))
        if idx.size == 0:
            return base.j
        q = self.points[idx]
        w = self.weights[idx]
        own = base.owner[idx]
        mid = np.sum((q - x[own]) ** 2, axis=1) + self.cell_second_moment
        offs = (np.arange(s) + 0.5) / s - 0.5
        grids = np.meshgrid(*[offs * self.cell[d] for d in range(self.n)], indexing="ij")
        sub_off = np.stack([g.ravel() for g in grids], axis=1)  # (s^n, n)
        sub_moment = float(np.sum((self.cell / s) ** 2) / 12.0)
        fine = np.zeros(idx.size)
        chunk = max(1, int(2_000_000 // max(1, sub_off.shape[0] * x.shape[0])))
        for start in range(0, idx.size, chunk):
            qq = q[start : start + chunk, None, :] + sub_off[None, :, :]  # (c, S, n)
            d2 = np.full(qq.shape[:2], np.inf)
            for i in range(x.shape[0]):
                np.minimum(d2, np.sum((qq - x[i]) ** 2, axis=2), out=d2)
            fine[start : start + chunk] = d2.mean(axis=1) + sub_moment
        return float(base.j + np.dot(w, fine - mid))

    def distance_from(self, p: FloatArray) -> FloatArray:
        """Distance from the point ``p`` (length n) to every cell centre [m], shape (M,)."""
        d: FloatArray = np.sqrt(np.sum((self.points - np.asarray(p, dtype=float)) ** 2, axis=1))
        return d

    def route(self, a: FloatArray, b: FloatArray) -> FloatArray | None:
        """Waypoints of the way from ``a`` to ``b`` (length n) after ``a``: here the straight
        line, so just ``b``, shape (1, n). The geodesic grid bends it round the obstacles."""
        return np.asarray(b, dtype=float)[None, :].copy()

    def value(self, x: FloatArray) -> float:
        """J at ``x`` (shape (N, n)) [m^2 x mass]."""
        return self.full_pass(x).j

    def brute_values(self, configs: FloatArray) -> FloatArray:
        """J at each of several configurations, shape (C, N, n), by brute force (reference)."""
        configs = np.asarray(configs, dtype=float)
        return np.array([self.value(c) for c in configs])

    # -- the virtual chain ---------------------------------------------------------------------
    def chain_values(
        self, x: FloatArray, disp: FloatArray, base: PassResult | None = None
    ) -> tuple[FloatArray, PassResult]:
        """J at the configurations ``x + disp[k]`` for every k, exactly.

        Args:
            x: base positions [m], shape (N, n).
            disp: displacements [m], shape (C, N, n).
            base: the full pass at ``x`` if already computed.

        Returns:
            J for each configuration, shape (C,), and the full pass at ``x``.
        """
        x = np.asarray(x, dtype=float)
        disp = np.asarray(disp, dtype=float)
        if base is None:
            base = self.full_pass(x)
        nagents = x.shape[0]
        # |disp|^2 axis by axis, once for both uses (its memory order steers einsum's sums)
        disp2 = disp[:, :, 0] ** 2 + disp[:, :, 1] ** 2
        if disp.shape[2] == 3:
            disp2 += disp[:, :, 2] ** 2
        d_max = float(np.sqrt(np.max(disp2))) if disp.size else 0.0
        w = self.weights
        # Rigorous: every distance moves by at most d_max, so the owner cannot change while the
        # second nearest is more than 2 d_max farther. The margin covers the float32 sweep's rounding (relative 1e-7 of d^2 <= 1e-3 m here).
        unsafe_idx = _unsafe_cells(base.gap_d, base.best_d2, 2.0 * d_max + 1e-3)
        if not self._all_active and unsafe_idx.size:
            unsafe_idx = unsafe_idx[w[unsafe_idx] > 0]
        # Moments of the cells that keep their owner: the whole grid minus the unsafe cells.
        mass = base.mass.copy()
        spread = base.spread.copy()
        moment = base.moment.copy()
        if unsafe_idx.size:
            own = base.owner[unsafe_idx]
            wu = w[unsafe_idx]
            mu = np.bincount(own, weights=wu, minlength=nagents)
            su = np.empty((nagents, self.n))
            for d in range(self.n):
                su[:, d] = np.bincount(own, weights=self._wpoints[unsafe_idx, d], minlength=nagents)
            mass -= mu
            moment -= su
            spread -= (
                np.bincount(own, weights=self._wq2[unsafe_idx], minlength=nagents)
                - 2.0 * np.sum(x * su, axis=1)
                + mu * np.sum(x * x, axis=1)
            )
        b_vec = moment - mass[:, None] * x
        # sum_i [A_i - 2 D_i . B_i + W_i |D_i|^2] for each configuration
        j_safe = (
            spread.sum()
            - 2.0 * np.einsum("cnd,nd->c", disp, b_vec)
            + np.einsum("cn,n->c", disp2, mass)
        )
        j_unsafe = np.zeros(disp.shape[0])
        if unsafe_idx.size:
            q = self.points[unsafe_idx]
            wu = w[unsafe_idx]
            if nagents > CANDIDATES_ABOVE:
                # each agent's positions in the configurations side by side, (N, C, n)
                post = _positions_by_agent(np.ascontiguousarray(x), np.ascontiguousarray(disp))
                j_unsafe = self._unsafe_tree(x, post, q, wu, base, d_max, unsafe_idx)
                j = j_safe + j_unsafe + self.total_mass * self.cell_second_moment
                return j, base
            pos = x[None, :, :] + disp  # (C, N, n)
            j_unsafe = _brute_sums(np.ascontiguousarray(pos), np.ascontiguousarray(q), wu)
        j = j_safe + j_unsafe + self.total_mass * self.cell_second_moment
        return j, base
