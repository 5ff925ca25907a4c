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
  of |x - w| + (w's distance to q). :meth:`PlanarGeodesic.anchors` also returns, per point, the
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

__all__ = ("PlanarGeodesic", "coverage_cost", "lloyd_step", "segments_free")

FloatArray = NDArray[np.float64]

_NUDGE_M = 1e-6
"""How far outside its box a corner is placed, so that segments along a face stay free [m]."""


def segments_free(a: FloatArray, b: FloatArray, boxes: Sequence[tuple[FloatArray, FloatArray]]) -> NDArray[np.bool_]:
    """Whether each segment a[k] -> b[k] (shape (M, 2), or a single (2,) start for all) misses
    the open interior of every box (slab test; touching a face or a corner is free)."""
    a = np.broadcast_to(np.asarray(a, dtype=float), np.shape(b))
    b = np.asarray(b, dtype=float)
    free = np.ones(len(b), dtype=bool)
    d = b - a
    for lo, hi in boxes:
        t0 = np.zeros(len(b))
        t1 = np.ones(len(b))
        inside = np.ones(len(b), dtype=bool)
        for k in range(2):
            dk = d[:, k]
            par = np.abs(dk) < 1e-15
            # parallel to the slab: inside it (strictly) or never
            inside &= ~par | ((a[:, k] > lo[k]) & (a[:, k] < hi[k]))
            with np.errstate(divide="ignore", invalid="ignore"):
                ta = (lo[k] - a[:, k]) / dk
                tb = (hi[k] - a[:, k]) / dk
            lo_t = np.where(par, -np.inf, np.minimum(ta, tb))
            hi_t = np.where(par, np.inf, np.maximum(ta, tb))
            t0 = np.maximum(t0, lo_t)
            t1 = np.minimum(t1, hi_t)
        # the segment enters the open box when the overlap interval has positive length
        free &= ~(inside & (t1 - t0 > 1e-12))
    return free


class PlanarGeodesic:
    """Shortest collision-free distances in the plane among boxes (see the module docstring).

    Args:
        boxes: the no-go boxes' footprints, (lo, hi) with lo, hi of length 2 [m], already grown by
            the obstacle margin.
        points: the query points (for coverage: the grid's cell centres), shape (M, 2) [m].
        bounds: the region paths stay in (the field), (lo, hi) [m]; a convex box, so only the
            corners outside it are dropped (a wall that reaches the field's edge has no way round).
    """

    def __init__(self, boxes: Sequence[tuple[Sequence[float], Sequence[float]]], points: FloatArray,
                 bounds: tuple[Sequence[float], Sequence[float]] | None = None) -> None:
        self.boxes = [(np.asarray(lo, dtype=float)[:2], np.asarray(hi, dtype=float)[:2]) for lo, hi in boxes]
        self.points = np.asarray(points, dtype=float)
        self.bounds = None if bounds is None else (np.asarray(bounds[0], dtype=float)[:2], np.asarray(bounds[1], dtype=float)[:2])
        corners = []
        for lo, hi in self.boxes:
            for cx, sx in ((lo[0], -1.0), (hi[0], 1.0)):
                for cy, sy in ((lo[1], -1.0), (hi[1], 1.0)):
                    corners.append((cx + sx * _NUDGE_M, cy + sy * _NUDGE_M))
        c = np.array(corners, dtype=float).reshape(-1, 2)
        keep = self.free(c)
        if self.bounds is not None:
            keep &= np.all((c >= self.bounds[0]) & (c <= self.bounds[1]), axis=1)
        self.corners = c[keep]
        """Corners of the grown boxes that lie in free space, shape (C, 2) [m]."""
        nc = len(self.corners)
        if nc:
            i, j = np.triu_indices(nc, 1)
            ok = segments_free(self.corners[i], self.corners[j], self.boxes)
            length = np.linalg.norm(self.corners[i] - self.corners[j], axis=1)
            w = csr_matrix((length[ok], (i[ok], j[ok])), shape=(nc, nc))
            self.corner_dist: FloatArray = shortest_path(w, method="D", directed=False)
        else:
            self.corner_dist = np.zeros((0, 0))
        # each corner's geodesic distance to every point
        self.sees = np.array([segments_free(w, self.points, self.boxes) for w in self.corners]).reshape(nc, len(self.points))
        euclid = np.linalg.norm(self.points[None, :, :] - self.corners[:, None, :], axis=2) if nc else np.zeros((0, len(self.points)))
        direct = np.where(self.sees, euclid, np.inf)
        if nc:
            # corner w to point q: through the corner v that sees q (v = w included: corner_dist[w, w] = 0)
            self.to_points: FloatArray = np.min(self.corner_dist[:, :, None] + direct[None, :, :], axis=1)
        else:
            self.to_points = np.zeros((0, len(self.points)))

    def free(self, p: FloatArray) -> NDArray[np.bool_]:
        """Whether each point (shape (M, 2)) lies outside the open interior of every box."""
        p = np.asarray(p, dtype=float).reshape(-1, 2)
        out = np.ones(len(p), dtype=bool)
        for lo, hi in self.boxes:
            out &= ~np.all((p > lo) & (p < hi), axis=1)
        return out

    def anchors(self, x: Sequence[float] | FloatArray) -> tuple[FloatArray, FloatArray]:
        """From an agent at ``x`` (length 2) to every point: (anchor, rest).

        The geodesic distance is ``|anchor - x| + rest``; anchor = the point itself and rest = 0
        where x sees it, otherwise the corner the path leaves x towards and the path's length
        from there. A point no path reaches gets rest = inf.
        """
        xa = np.asarray(x, dtype=float)[:2]
        anchor = self.points.copy()
        rest = np.zeros(len(self.points))
        visible = segments_free(xa, self.points, self.boxes)
        hidden = np.flatnonzero(~visible)
        if hidden.size == 0:
            return anchor, rest
        if len(self.corners) == 0:
            rest[hidden] = np.inf
            return anchor, rest
        seen = segments_free(xa, self.corners, self.boxes)
        if not seen.any():
            rest[hidden] = np.inf
            return anchor, rest
        idx = np.flatnonzero(seen)
        legs = np.linalg.norm(self.corners[idx] - xa, axis=1)
        total = legs[:, None] + self.to_points[idx][:, hidden]
        best = np.argmin(total, axis=0)
        w = idx[best]
        anchor[hidden] = self.corners[w]
        rest[hidden] = self.to_points[w, hidden]
        return anchor, rest

    def distance(self, x: Sequence[float] | FloatArray) -> FloatArray:
        """Geodesic distance from ``x`` to every point [m], shape (M,)."""
        a, r = self.anchors(x)
        out: FloatArray = np.linalg.norm(a - np.asarray(x, dtype=float)[:2], axis=1) + r
        return out


def coverage_cost(geo: PlanarGeodesic, weights: FloatArray, x: FloatArray) -> tuple[float, NDArray[np.intp], FloatArray]:
    """The mass-normalised geodesic coverage cost at agent positions ``x`` (shape (N, 2)):
    (J [m^2], owner of each point, geodesic distance to its owner [m]). ``weights`` are the
    points' masses (zero inside obstacles); points no agent reaches count at the largest
    reachable distance (a configuration that leaves a region cut off is never cheap)."""
    dist = np.stack([geo.distance(xi) for xi in np.asarray(x, dtype=float)])
    owner = np.argmin(dist, axis=0)
    d = dist[owner, np.arange(dist.shape[1])]
    use = weights > 0
    reach = np.isfinite(d)
    worst = float(d[use & reach].max()) if np.any(use & reach) else 0.0
    d_used = np.where(reach, d, worst)
    j = float(np.sum(weights[use] * d_used[use] ** 2) / weights[use].sum())
    return j, owner, d


def lloyd_step(geo: PlanarGeodesic, weights: FloatArray, x: FloatArray) -> FloatArray:
    """One Lloyd step under the geodesic metric: each agent moves to x_i - grad_i / (2 m_i), where
    grad_i = 2 sum_q w_q d_q (x_i - a_q) / |x_i - a_q| over its cell (a_q: the anchor the path to q
    leaves x_i towards). With no obstacle in the way this is the cell's centroid."""
    x = np.asarray(x, dtype=float)
    anchors = [geo.anchors(xi) for xi in x]
    dist = np.stack([np.linalg.norm(a - xi, axis=1) + r for (a, r), xi in zip(anchors, x)])
    owner = np.argmin(dist, axis=0)
    out = x.copy()
    for i, (a, _) in enumerate(anchors):
        mine = (owner == i) & (weights > 0) & np.isfinite(dist[i])
        m = float(weights[mine].sum())
        if m <= 0:
            continue
        v = x[i] - a[mine]
        n = np.linalg.norm(v, axis=1)
        u = v / np.maximum(n, 1e-12)[:, None]
        grad = np.sum((weights[mine] * dist[i, mine])[:, None] * u, axis=0)
        out[i] = x[i] - grad / m
    return out
