"""Run metrics: J against the optimum, convergence, path length, separation, violations.

Pure functions over a run's history (positions at every iteration, shape (T + 1, N, 3), mission
ENU metres) plus the cached optimum J_opt from restarted Lloyd runs (:func:`j_opt`).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment

from .coverage import CoverageGrid
from .safety import segment_box_hits, swept_min_distance

__all__ = (
    "JOpt",
    "converged_iteration",
    "j_opt",
    "lattice_start",
    "lloyd_polish",
    "path_lengths",
    "path_lower_bound",
    "separation_stats",
    "violations",
)

FloatArray = NDArray[np.float64]


def converged_iteration(j: Sequence[float] | FloatArray, j_ref: float, tol: float) -> int | None:
    """The first iteration after which J stays within ``tol`` (relative) of ``j_ref``.

    Args:
        j: J at iterations 0..T (J[t] is J before step t; J[T] after the last step).
        j_ref: the optimum.
        tol: 0.05 for 5 %.

    Returns:
        The iteration t such that J[t'] <= (1 + tol) j_ref for every t' >= t, or None when the
        final J is not within tolerance.
    """
    arr = np.asarray(j, dtype=float)
    over = np.flatnonzero(arr > (1.0 + tol) * j_ref)
    if over.size == 0:
        return 0
    last = int(over[-1])
    return None if last == arr.size - 1 else last + 1


def path_lengths(history: FloatArray) -> FloatArray:
    """Distance flown by each agent along its commanded positions [m], shape (N,)."""
    steps = np.diff(history, axis=0)
    lengths: FloatArray = np.sqrt(np.sum(steps * steps, axis=2)).sum(axis=0)
    return lengths


def path_lower_bound(starts: FloatArray, goals: FloatArray) -> float:
    """Mean straight-line distance under the optimal start-to-goal assignment (Hungarian) [m]."""
    cost = np.sqrt(np.sum((starts[:, None, :] - goals[None, :, :]) ** 2, axis=2))
    rows, cols = linear_sum_assignment(cost)
    return float(cost[rows, cols].mean())


def separation_stats(history: FloatArray, d_s: float) -> tuple[float, int]:
    """(minimum distance between any two agents over the run, including along every straight
    step [m]; the number of (step, pair) events below ``d_s`` that were not already below it)."""
    from scipy.spatial import cKDTree

    n = history.shape[1]
    if n < 2:
        return math.inf, 0
    best = math.inf
    events = 0
    for t in range(history.shape[0]):
        x = history[t]
        nn = cKDTree(x).query(x, k=2)[0][:, 1]
        best = min(best, float(nn.min()))
        if t == history.shape[0] - 1:
            break
        p = history[t + 1]
        step = float(np.sqrt(np.sum((p - x) ** 2, axis=1)).max())
        if step == 0:
            continue
        reach = max(d_s, best) + 2.0 * step + 1e-6
        pairs = cKDTree(x).query_pairs(reach, output_type="ndarray")
        if pairs.size == 0:
            continue
        now = np.sqrt(np.sum((x[pairs[:, 0]] - x[pairs[:, 1]]) ** 2, axis=1))
        sw = swept_min_distance(x, p, pairs)
        best = min(best, float(sw.min()))
        events += int(np.count_nonzero((sw < d_s - 1e-6) & (now >= d_s - 1e-6)))
    return best, events


def violations(
    history: FloatArray,
    obstacles: Sequence[tuple[FloatArray, FloatArray]],
    fence_lo: FloatArray,
    fence_hi: FloatArray,
) -> tuple[int, int]:
    """(obstacle entries, geofence exits): (step, agent) events of a segment entering an obstacle
    box or a position outside the geofence box (no margins)."""
    obst = 0
    for t in range(history.shape[0] - 1):
        x, p = history[t], history[t + 1]
        for lo, hi in obstacles:
            # strictly inside: touching a face is not an entry
            hit, t_in, _, inside = segment_box_hits(x, p, lo + 1e-9, hi - 1e-9)
            obst += int(np.count_nonzero(hit | inside))
    outside = np.any((history < fence_lo - 1e-9) | (history > fence_hi + 1e-9), axis=2)
    return obst, int(np.count_nonzero(outside))


# -- the optimum -------------------------------------------------------------------------------
def lloyd_polish(grid: CoverageGrid, x: FloatArray, max_iter: int = 400, tol_m: float = 1e-4) -> tuple[FloatArray, float]:
    """Uncapped Lloyd iterations from ``x`` until no agent moves more than ``tol_m``.

    Returns the final positions and their normalised J [m^2].
    """
    x = np.array(x, dtype=float)
    # Under the geodesic metric the targets can circle a corner without settling: stop too when
    # J has not improved by 1e-7 (relative) over 20 iterations.
    stall = 20 if getattr(grid, "cache_tag", "") else 0
    js: list[float] = []
    for _ in range(max_iter):
        res = grid.full_pass(x)
        move = np.max(np.sqrt(np.sum((res.centroid - x) ** 2, axis=1)))
        x = res.centroid
        if move < tol_m:
            break
        if stall:
            js.append(res.j)
            if len(js) > stall and js[-1 - stall] - min(js[-stall:]) < 1e-7 * js[-1 - stall]:
                break
    return x, grid.value(x) / grid.total_mass


def lattice_start(grid: CoverageGrid, n: int) -> FloatArray | None:
    """A square (2D) or cubic (3D) lattice of n points over the grid's box, if n fits one."""
    side = round(n ** (1.0 / grid.n))
    if side**grid.n != n:
        return None
    axes = [grid.lo[d] + (np.arange(side) + 0.5) * (grid.hi[d] - grid.lo[d]) / side for d in range(grid.n)]
    mesh = np.meshgrid(*axes, indexing="ij")
    return np.stack([m.ravel() for m in mesh], axis=1)


@dataclass
class JOpt:
    """The best normalised J found by restarted Lloyd runs."""

    value: float
    """J_opt [m^2]."""
    restarts: int
    """Random restarts run (plus the lattice start, where there is one)."""
    source: str
    """'cache' or 'computed'."""


def _cache_dir() -> Path:
    env = os.environ.get("MBC_GCS_CACHE")
    if env:
        return Path(env)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "mbc-gcs"


def _grid_key(grid: CoverageGrid, n: int, restarts: int, seed: int) -> str:
    h = hashlib.sha256()
    for arr in (grid.lo, grid.hi, grid.cell, np.asarray(grid.shape, float)):
        h.update(np.ascontiguousarray(arr, dtype=float).tobytes())
    h.update(hashlib.sha256(np.ascontiguousarray(grid.weights).tobytes()).digest())
    h.update(f"{n}:{restarts}:{seed}:v1:{getattr(grid, 'cache_tag', '')}".encode())
    return h.hexdigest()[:24]


def j_opt(
    grid: CoverageGrid,
    n: int,
    restarts: int | None = None,
    seed: int = 0,
    extra_starts: Sequence[FloatArray] = (),
    use_cache: bool = True,
    progress: Callable[[int, int], None] | None = None,
) -> JOpt:
    """J_opt: the best of restarted Lloyd runs on the grid (cached on disk per grid and N).

    Random starts are drawn from the density (cells sampled by mass, jittered inside the cell);
    a lattice start is added where N fits one. ``extra_starts`` (for example a run's final
    positions) are polished too but never cached, so the cache only holds the restarts' result.

    Args:
        grid: the coverage grid.
        n: number of agents.
        restarts: random restarts (default: 24 up to 16 agents, fewer beyond but never under 8;
            8 in 3D, never under 4). The restarts of a large team differ by under 2 % (100
            agents: 1.8 % between the best and the worst of 12), and docs/scaling.md checks
            the result against the hexagonal bound.
        seed: seed of the restarts.
        extra_starts: more starts to polish, shape (n, grid.n) each.
        use_cache: read and write the cache (``$MBC_GCS_CACHE`` or ``~/.cache/mbc-gcs``).
        progress: called with (done, total) after each restart.
    """
    if restarts is None:
        base = 24 if grid.n == 2 else 8
        floor = 8 if grid.n == 2 else 4
        restarts = base if n <= 16 else max(floor, int(base * 16 / n) + 2)
    key = _grid_key(grid, n, restarts, seed)
    path = _cache_dir() / "jopt" / f"{key}.json"
    cached: float | None = None
    if use_cache:
        try:
            cached = float(json.loads(path.read_text())["j_opt"])
        except (OSError, ValueError, KeyError, TypeError):
            cached = None
    best = math.inf
    source = "cache"
    if cached is None:
        source = "computed"
        rng = np.random.default_rng(seed)
        starts: list[FloatArray] = []
        lat = lattice_start(grid, n)
        if lat is not None:
            starts.append(lat)
        p = grid.weights / grid.total_mass
        for _ in range(restarts):
            cells = rng.choice(grid.cells, size=n, replace=False, p=p) if np.count_nonzero(p) >= n else rng.choice(grid.cells, size=n, p=p)
            jitter = (rng.random((n, grid.n)) - 0.5) * grid.cell
            starts.append(grid.points[cells] + jitter)
        for i, s in enumerate(starts):
            _, v = lloyd_polish(grid, s)
            best = min(best, v)
            if progress:
                progress(i + 1, len(starts))
        if use_cache:
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_suffix(f".{os.getpid()}.tmp")  # workers of a sweep may write the same key at once
                tmp.write_text(json.dumps({"j_opt": best, "n": n, "restarts": restarts, "seed": seed}))
                tmp.replace(path)
            except OSError:
                pass
    else:
        best = cached
    for s in extra_starts:
        _, v = lloyd_polish(grid, s)
        best = min(best, v)
    return JOpt(value=best, restarts=restarts, source=source)
