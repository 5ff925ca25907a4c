"""Geodesic (obstacle-aware) distances in the plane among box obstacles: the first part of the
obstacle-aware coverage cost (issue 13).

Among polygonal obstacles a shortest path is a chain of straight segments that bends only at
obstacle corners. With axis-aligned boxes (the mission's obstacles, grown by the margin) that
gives an exact method on any set of query points:

- the **corners** of every grown box, nudged a hair outward, that lie in free space;
- the **corner graph**: two corners are joined when the segment between them is free; its
  all-pairs shortest paths come from ``scipy.sparse.csgraph.shortest_path``;
- per corner, the geodesic distance to every query point q: the least, over the corners v that see
  q, of (corner-to-v distance) + |v - q|;
- from an agent at x: |x - q| when x sees q, otherwise the least, over the corners w that x sees,
  of |x - w| + (w's distance to q). :meth:`BoxGeodesic.anchors` also returns, per point, the
  *anchor* the path leaves x towards (q itself, or that corner w) and the rest of the path: the
  distance from x' near x is then |anchor - x'| + rest, exact while the anchor stays the same.

Pure numpy / scipy, no I/O, no clock.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path

from .coverage import Box, CoverageGrid, PassResult

__all__ = ("BoxGeodesic", "GeodesicGrid", "box_nodes", "segments_free")

FloatArray = NDArray[np.float64]

_NUDGE_M = 1e-6
"""How far outside its box a corner is placed, so that segments along a face stay free [m]."""


def segments_free(a: FloatArray, b: FloatArray, boxes: Sequence[tuple[FloatArray, FloatArray]]) -> NDArray[np.bool_]:
    """Whether each segment a[k] -> b[k] (shape (M, d), d = 2 or 3, or a single (d,) start for
    all) misses the open interior of every box (touching a face, an edge or a corner is free):
    a separating-axis test in the plane, the slab test in space."""
    b = np.asarray(b, dtype=float)
    d = b.shape[-1] if b.ndim > 1 else (len(boxes[0][0]) if boxes else b.size)
    b = b.reshape(-1, d)
    a = np.broadcast_to(np.asarray(a, dtype=float), b.shape)
    free = np.ones(len(b), dtype=bool)
    if not len(b):
        return free
    seg_lo = np.minimum(a, b)
    seg_hi = np.maximum(a, b)
    for lo, hi in boxes:
        # only segments whose bounding box overlaps the box's interior can enter it
        over = np.all((seg_lo < hi) & (seg_hi > lo), axis=1)
        cand = np.flatnonzero(over)
        if cand.size == 0:
            continue
        ac = a[cand]
        if d == 2:
            # separating axes: with the bounding boxes overlapping, the segment enters the open
            # box exactly when the box's corners lie strictly on both sides of its line
            dx, dy = b[cand, 0] - ac[:, 0], b[cand, 1] - ac[:, 1]
            ux0, ux1 = dy * (lo[0] - ac[:, 0]), dy * (hi[0] - ac[:, 0])
            vy0, vy1 = dx * (lo[1] - ac[:, 1]), dx * (hi[1] - ac[:, 1])
            s_min = np.minimum(vy0, vy1) - np.maximum(ux0, ux1)
            s_max = np.maximum(vy0, vy1) - np.minimum(ux0, ux1)
            eps = 1e-9 * np.sqrt(dx * dx + dy * dy)  # 1 nm from the line counts as touching
            free[cand[(s_min < -eps) & (s_max > eps)]] = False
            continue
        dv = b[cand] - ac
        t0 = np.zeros(cand.size)
        t1 = np.ones(cand.size)
        inside = np.ones(cand.size, dtype=bool)
        for k in range(d):
            dk = dv[:, k]
            par = np.abs(dk) < 1e-15
            # parallel to the slab: inside it (strictly) or never
            inside &= ~par | ((ac[:, k] > lo[k]) & (ac[:, k] < hi[k]))
            inv = 1.0 / np.where(par, 1.0, dk)
            ta = (lo[k] - ac[:, k]) * inv
            tb = (hi[k] - ac[:, k]) * inv
            t0 = np.maximum(t0, np.where(par, -np.inf, np.minimum(ta, tb)))
            t1 = np.minimum(t1, np.where(par, np.inf, np.maximum(ta, tb)))
        # the segment enters the open box when the overlap interval has positive length
        free[cand[inside & (t1 - t0 > 1e-12)]] = False
    return free


def box_nodes(lo: FloatArray, hi: FloatArray, spacing: float | None = None, per_edge: int = 8) -> FloatArray:
    """The nodes a shortest path round the box (lo, hi) can bend at, nudged a hair outward.

    In the plane: its 4 corners (exact: paths among polygons bend only at corners). In space:
    its 8 corners and points along its 12 edges (paths bend on edges, anywhere along them), at most
    ``spacing`` apart and at most ``per_edge`` per edge, so the way over or round a box is found
    to within a fraction of that spacing.
    """
    d = len(lo)
    ends = np.array(np.meshgrid(*[[0.0, 1.0]] * d, indexing="ij")).reshape(d, -1).T  # (2^d, d) in {0, 1}
    pts = [lo + ends * (hi - lo)]
    if d == 3:
        for k in range(3):  # edges along axis k
            length = float(hi[k] - lo[k])
            m = 0 if not spacing else min(per_edge, int(np.ceil(length / spacing)) - 1)
            if m <= 0:
                continue
            ts = (np.arange(1, m + 1) / (m + 1))[:, None]
            for c in ends[ends[:, k] == 0]:
                base = lo + c * (hi - lo)
                seg = np.repeat(base[None, :], m, axis=0)
                seg[:, k] = lo[k] + ts[:, 0] * length
                pts.append(seg)
    p = np.vstack(pts)
    # outward: on every axis where the node sits on the box's boundary
    side = np.where(np.isclose(p, lo), -1.0, np.where(np.isclose(p, hi), 1.0, 0.0))
    out: FloatArray = p + side * _NUDGE_M
    return out


class BoxGeodesic:
    """Shortest collision-free distances among boxes, in the plane (exact) or in space (bending
    on sampled box edges); see the module docstring.

    Args:
        boxes: the no-go boxes, (lo, hi) of length d [m] (longer ones are cut to d), already grown
            by the obstacle margin.
        points: the query points (for coverage: the grid's cell centres), shape (M, d) [m].
        bounds: the region paths stay in (the field), (lo, hi) [m]; a convex box, so only the
            nodes outside it are dropped (a wall that reaches the field's edge has no way round).
        spacing: in space, the largest gap between the nodes along a box edge [m].
    """

    def __init__(self, boxes: Sequence[tuple[Sequence[float], Sequence[float]]], points: FloatArray,
                 bounds: tuple[Sequence[float], Sequence[float]] | None = None, spacing: float | None = None) -> None:
        self.points = np.asarray(points, dtype=float)
        d = self.points.shape[1] if self.points.ndim == 2 else 2
        self.dim = d
        self.boxes = [(np.asarray(lo, dtype=float)[:d], np.asarray(hi, dtype=float)[:d]) for lo, hi in boxes]
        self.bounds = None if bounds is None else (np.asarray(bounds[0], dtype=float)[:d], np.asarray(bounds[1], dtype=float)[:d])
        nodes = [box_nodes(lo, hi, spacing) for lo, hi in self.boxes]
        c = np.vstack(nodes) if nodes else np.zeros((0, d))
        keep = self.free(c)
        if self.bounds is not None:
            keep &= np.all((c >= self.bounds[0] - 2 * _NUDGE_M) & (c <= self.bounds[1] + 2 * _NUDGE_M), axis=1)
        self.corners = c[keep]
        """The nodes paths bend at (corners, and in space points along the edges) that lie in free
        space, shape (C, d) [m]."""
        nc = len(self.corners)
        if nc:
            i, j = np.triu_indices(nc, 1)
            ok = segments_free(self.corners[i], self.corners[j], self.boxes)
            length = np.linalg.norm(self.corners[i] - self.corners[j], axis=1)
            w = csr_matrix((length[ok], (i[ok], j[ok])), shape=(nc, nc))
            self.corner_dist, self._pred = shortest_path(w, method="D", directed=False, return_predecessors=True)
        else:
            self.corner_dist = np.zeros((0, 0))
            self._pred = np.zeros((0, 0), dtype=np.int32)
        # each node's geodesic distance to every point: through the node v that sees the point
        # (v = w included: corner_dist[w, w] = 0), accumulated node by node (memory C x M)
        m = len(self.points)
        self.to_points: FloatArray = np.full((nc, m), np.inf)
        for v in range(nc):
            sees = segments_free(self.corners[v], self.points, self.boxes)
            if not sees.any():
                continue
            q = np.flatnonzero(sees)
            leg = np.linalg.norm(self.points[q] - self.corners[v], axis=1)
            self.to_points[:, q] = np.minimum(self.to_points[:, q], self.corner_dist[:, v][:, None] + leg[None, :])

    def free(self, p: FloatArray) -> NDArray[np.bool_]:
        """Whether each point (shape (M, d)) lies outside the open interior of every box."""
        p = np.asarray(p, dtype=float).reshape(-1, self.dim)
        out = np.ones(len(p), dtype=bool)
        for lo, hi in self.boxes:
            out &= ~np.all((p > lo) & (p < hi), axis=1)
        return out

    def anchors(self, x: Sequence[float] | FloatArray) -> tuple[FloatArray, FloatArray]:
        """From an agent at ``x`` (length d) to every point: (anchor, rest).

        The geodesic distance is ``|anchor - x| + rest``; anchor = the point itself and rest = 0
        where x sees it, otherwise the corner the path leaves x towards and the path's length
        from there. A point no path reaches gets rest = inf.
        """
        a, r = self.anchors_many(np.asarray(x, dtype=float)[None, : self.dim])
        return a[0], r[0]

    def anchors_many(self, x: FloatArray) -> tuple[FloatArray, FloatArray]:
        """:meth:`anchors` of several agents at once (``x`` shape (N, d)): anchors (N, M, d) and
        rests (N, M), in one visibility test for all of them."""
        xa = np.asarray(x, dtype=float)[:, : self.dim]
        n, m = len(xa), len(self.points)
        anchor = np.broadcast_to(self.points, (n, m, self.dim)).copy()
        rest = np.zeros((n, m))
        starts = np.repeat(xa, m, axis=0)
        visible = segments_free(starts, np.tile(self.points, (n, 1)), self.boxes).reshape(n, m)
        if visible.all():
            return anchor, rest
        nc = len(self.corners)
        if nc == 0:
            rest[~visible] = np.inf
            return anchor, rest
        seen = segments_free(np.repeat(xa, nc, axis=0), np.tile(self.corners, (n, 1)), self.boxes).reshape(n, nc)
        legs = np.where(seen, np.linalg.norm(self.corners[None, :, :] - xa[:, None, :], axis=2), np.inf)  # (N, C)
        for i in np.flatnonzero(~visible.all(axis=1)):
            hidden = np.flatnonzero(~visible[i])
            if not seen[i].any():
                rest[i, hidden] = np.inf
                continue
            total = legs[i][:, None] + self.to_points[:, hidden]
            best = np.argmin(total, axis=0)
            anchor[i, hidden] = self.corners[best]
            rest[i, hidden] = np.where(np.isfinite(total[best, np.arange(hidden.size)]), self.to_points[best, hidden], np.inf)
        return anchor, rest

    def route(self, a: Sequence[float] | FloatArray, b: Sequence[float] | FloatArray) -> FloatArray | None:
        """The shortest free path from ``a`` to ``b`` (points outside the boxes) as its waypoints
        after ``a``: the nodes it bends at, then ``b``, shape (W, d); None when no path leads
        there."""
        pa = np.asarray(a, dtype=float)[: self.dim]
        pb = np.asarray(b, dtype=float)[: self.dim]
        if segments_free(pa, pb[None, :], self.boxes)[0]:
            return pb[None, :].copy()
        nc = len(self.corners)
        if nc == 0:
            return None
        from_a = np.flatnonzero(segments_free(pa, self.corners, self.boxes))
        to_b = np.flatnonzero(segments_free(pb, self.corners, self.boxes))
        if from_a.size == 0 or to_b.size == 0:
            return None
        leg_a = np.linalg.norm(self.corners[from_a] - pa, axis=1)
        leg_b = np.linalg.norm(self.corners[to_b] - pb, axis=1)
        total = leg_a[:, None] + self.corner_dist[np.ix_(from_a, to_b)] + leg_b[None, :]
        k = int(np.argmin(total))
        if not np.isfinite(total.flat[k]):
            return None
        w, v = int(from_a[k // to_b.size]), int(to_b[k % to_b.size])
        chain = [v]
        while chain[-1] != w:
            chain.append(int(self._pred[w, chain[-1]]))
        return np.vstack([self.corners[chain[::-1]], pb[None, :]])

    def distance(self, x: Sequence[float] | FloatArray) -> FloatArray:
        """Geodesic distance from ``x`` to every point [m], shape (M,)."""
        a, r = self.anchors(x)
        out: FloatArray = np.linalg.norm(a - np.asarray(x, dtype=float)[: self.dim], axis=1) + r
        return out


class GeodesicGrid(CoverageGrid):
    """A coverage grid (planar or volumetric) whose J measures geodesic distance (paths around the blocked boxes):
    the same interface as :class:`~mbc_gcs.coverage.CoverageGrid`, so the engine, the metrics and
    J_opt use it unchanged. ``full_pass`` gives, per agent, its cell (nearest by geodesic
    distance), its mass and, as ``centroid``, the geodesic Lloyd target x_i - (1 / m_i) sum_q w_q d_q u_q;
    ``chain_values`` evaluates the virtual chain with the anchors of the base positions.

    Args:
        blocked: the boxes paths go round, (lo, hi) footprints already grown by the margin [m].
        bounds: the region paths stay in (default: the grid's box).
        (the rest as for CoverageGrid)
    """

    def __init__(self, lo: Sequence[float], hi: Sequence[float], cell_m: float,
                 density_boxes: Sequence[tuple[Box, float]] = (), holes: Sequence[Box] = (),
                 blocked: Sequence[tuple[Sequence[float], Sequence[float]]] = (),
                 bounds: tuple[Sequence[float], Sequence[float]] | None = None) -> None:
        super().__init__(lo, hi, cell_m, density_boxes=density_boxes, holes=holes)
        box = bounds if bounds is not None else (list(self.lo), list(self.hi))
        n = self.n
        self._blocked = [(np.asarray(lo_, dtype=float)[:n], np.asarray(hi_, dtype=float)[:n]) for lo_, hi_ in blocked]
        # cells inside a blocked box (the margin ring round an obstacle keeps its density) count
        # as seen from the box's nearest face: every cell has a finite distance
        self.geo = BoxGeodesic(blocked, self._outside(self.points), bounds=box, spacing=float(np.max(self.cell)))
        self.cache_tag = "geodesic:" + ";".join(f"{float(a):.6g}" for lo_, hi_ in self.geo.boxes for a in (*lo_, *hi_))
        self._use = self.weights > 0

    def _outside(self, x: FloatArray) -> FloatArray:
        """Positions inside a blocked box moved to its nearest face (J_opt's uncapped Lloyd can
        put an agent there; real agents are kept out by the safety filter)."""
        x = np.array(x, dtype=float)
        for lo, hi in self._blocked:
            inside = np.all((x > lo) & (x < hi), axis=1)
            if not inside.any():
                continue
            p = x[inside]
            dist = np.concatenate([p - lo, hi - p], axis=1)
            k = np.argmin(dist, axis=1)
            rows = np.arange(len(p))
            ax = k % self.n
            p[rows, ax] = np.where(k < self.n, lo[ax], hi[ax])
            x[inside] = p
        return x

    def distance_from(self, p: FloatArray) -> FloatArray:
        """Geodesic distance from ``p`` (length n) to every cell [m], shape (M,); inf where no
        path leads."""
        if not self.geo.boxes:
            return super().distance_from(p)
        return self.geo.distance(self._outside(np.asarray(p, dtype=float)[None, : self.n])[0])

    def route(self, a: FloatArray, b: FloatArray) -> FloatArray | None:
        """Waypoints of the shortest free way from ``a`` to ``b`` after ``a``: the corners of the
        grown boxes it bends at, then ``b`` (moved out of a blocked box), shape (W, n); None when
        no way leads there."""
        pa, pb = self._outside(np.array([a[: self.n], b[: self.n]], dtype=float))
        if not self.geo.boxes:
            out: FloatArray = pb[None, :]
            return out
        return self.geo.route(pa, pb)

    def _anchors(self, x: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Anchors (N, M, n) and rests (N, M) of every agent."""
        return self.geo.anchors_many(x)

    def full_pass(self, x: FloatArray) -> PassResult:
        if not self.geo.boxes:  # nothing in the way: the geodesic is the straight line
            return super().full_pass(x)
        x = self._outside(np.asarray(x, dtype=float))
        anchor, rest = self._anchors(x)
        if not rest.any():  # every agent sees every cell: straight lines, exactly
            return super().full_pass(x)
        return self._pass(x, anchor, rest)

    def _pass(self, x: FloatArray, anchor: FloatArray, rest: FloatArray) -> PassResult:
        n_ag = len(x)
        vec = x[:, None, :] - anchor  # (N, M, n)
        leg = np.sqrt(np.sum(vec * vec, axis=2))
        dist = leg + rest
        owner = np.argmin(dist, axis=0)
        cols = np.arange(dist.shape[1])
        best = dist[owner, cols]
        second = np.partition(dist, 1, axis=0)[1] if n_ag > 1 else np.full(dist.shape[1], np.inf)
        reach = np.isfinite(best)
        worst = float(best[self._use & reach].max()) if np.any(self._use & reach) else 0.0
        d = np.where(reach, best, worst)
        w = self.weights
        mass: FloatArray = np.bincount(owner, weights=w, minlength=n_ag).astype(float)
        spread: FloatArray = np.bincount(owner, weights=w * d * d, minlength=n_ag).astype(float)
        moment = np.empty((n_ag, self.n))
        for k in range(self.n):
            moment[:, k] = np.bincount(owner, weights=self._wpoints[:, k], minlength=n_ag)
        # the geodesic Lloyd target: x_i - (1 / m_i) sum_q w_q d_q u_q (u_q: unit, anchor -> x_i)
        u = vec[owner, cols] / np.maximum(leg[owner, cols], 1e-12)[:, None]
        pull = (w * np.where(reach, d, 0.0))[:, None] * u
        grad = np.stack([np.bincount(owner, weights=pull[:, k], minlength=n_ag) for k in range(self.n)], axis=1)
        centroid = x.copy()
        ok = mass > 0
        centroid[ok] = x[ok] - grad[ok] / mass[ok, None]
        j = float(spread.sum()) + self.total_mass * self.cell_second_moment
        gap = np.full(len(best), np.inf)
        both = np.isfinite(second) & np.isfinite(best)
        gap[both] = second[both] - best[both]
        return PassResult(j=j, mass=mass, centroid=centroid, owner=owner, best_d2=(d * d).astype(np.float32),
                          gap_d=gap, moment=moment, spread=spread)

    def chain_values(self, x: FloatArray, disp: FloatArray, base: PassResult | None = None) -> tuple[FloatArray, PassResult]:
        """J at ``x + disp[k]`` for every k, with the anchors of ``x`` (exact while no path
        changes the corner it leaves by; the chain's steps are centimetres)."""
        if not self.geo.boxes:
            return super().chain_values(x, disp, base)
        x = self._outside(np.asarray(x, dtype=float))
        disp = np.asarray(disp, dtype=float)
        anchor, rest = self._anchors(x)
        if not rest.any():  # every agent sees every cell (visibility is kept along the chain, as the anchors are)
            return super().chain_values(x, disp, None)
        if base is None:
            base = self._pass(x, anchor, rest)
        w = self.weights
        reach = np.isfinite(rest)
        rest0 = np.where(reach, rest, 0.0)
        worst = float(np.sqrt(base.best_d2[self._use].max())) if np.any(self._use) else 0.0
        d_max = float(np.sqrt(np.max(np.sum(disp**2, axis=2)))) if disp.size else 0.0
        use = np.flatnonzero(self._use)
        near = base.gap_d[use] <= 2.0 * d_max + 1e-9
        unsafe, safe = use[near], use[~near]
        own_all = base.owner[safe]
        # cells their owner sees: straight lines, summed in closed form from per-agent moments
        seen = reach[own_all, safe] & (rest0[own_all, safe] == 0.0)
        vis, own_v = safe[seen], own_all[seen]
        n_ag = len(x)
        wv = w[vis]
        mass_v = np.bincount(own_v, weights=wv, minlength=n_ag)
        q = self.geo.points[vis]  # the cells as the paths see them (margin-ring cells on the box's face)
        mom_v = np.stack([np.bincount(own_v, weights=wv * q[:, k], minlength=n_ag) for k in range(self.n)], axis=1)
        sq_v = np.bincount(own_v, weights=wv * np.sum(q**2, axis=1), minlength=n_ag)
        # the rest of the safe cells: behind an obstacle from their owner, |anchor - x'| + rest
        hid = safe[~seen]
        own = own_all[~seen]
        a_own, r_own, ok_own, w_own = anchor[own, hid], rest0[own, hid], reach[own, hid], w[hid]
        const = self.total_mass * self.cell_second_moment
        # the distinct configurations (a foldover chain is back at x every second step)
        moved = np.flatnonzero(np.any(disp.reshape(len(disp), -1) != 0, axis=1))
        out = np.full(len(disp), base.j)
        chunk = max(1, int(2_000_000 // max(1, len(hid) + len(unsafe) * len(x))))
        for start in range(0, len(moved), chunk):
            ks = moved[start:start + chunk]
            p = x[None, :, :] + disp[ks]  # (C, N, 2)
            total = sq_v.sum() - 2.0 * np.einsum("cnd,nd->c", p, mom_v) + np.einsum("cn,n->c", np.sum(p * p, axis=2), mass_v)
            if hid.size:
                leg = np.sqrt(np.sum((a_own[None] - p[:, own, :]) ** 2, axis=2))  # (C, M_hidden)
                d = np.where(ok_own[None], leg + r_own[None], worst)
                total = total + (d * d) @ w_own
            if unsafe.size:
                legs = np.sqrt(np.sum((anchor[None, :, unsafe, :] - p[:, :, None, :]) ** 2, axis=3))  # (C, N, M_u)
                du = np.where(reach[None, :, unsafe], legs + rest0[None, :, unsafe], np.inf).min(axis=1)
                du = np.where(np.isfinite(du), du, worst)
                total = total + (du * du) @ w[unsafe]
            out[ks] = total + const
        return out, base
