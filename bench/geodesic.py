"""Benchmark: the non-convex missions under the geodesic (obstacle-aware) coverage cost.

For each mission: the straight-line MBC plan (what mbc-gcs flies today) and its J/J_opt in the
straight-line metric; the same final positions measured with the geodesic cost against a geodesic
J_opt (restarted geodesic Lloyd); and geodesic Lloyd from the mission's starts (no safety filter,
no step cap: what an obstacle-aware reference reaches). Evidence for issue 13's first part.

    python bench/geodesic.py [--missions wall-gap u-building l-street row] [--restarts 8]

Writes bench/results/geodesic.json.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write  # noqa: E402

from mbc_gcs.engine import build_grid  # noqa: E402
from mbc_gcs.geodesic import PlanarGeodesic, coverage_cost, lloyd_step  # noqa: E402
from mbc_gcs.mission import load_mission  # noqa: E402
from mbc_gcs.planner import run_plan  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def geo_lloyd(geo: PlanarGeodesic, w: np.ndarray, x: np.ndarray, lo: np.ndarray, hi: np.ndarray, iters: int = 150) -> np.ndarray:
    for _ in range(iters):
        nxt = np.clip(lloyd_step(geo, w, x), lo, hi)
        bad = ~geo.free(nxt)
        nxt[bad] = x[bad]  # a step into an obstacle (a centroid inside it) is not taken
        if np.max(np.abs(nxt - x)) < 1e-4:
            return nxt
        x = nxt
    return x


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--missions", nargs="+", default=["wall-gap", "u-building", "l-street", "row"])
    ap.add_argument("--restarts", type=int, default=8)
    args = ap.parse_args()
    rows = []
    for name in args.missions:
        m = load_mission(ROOT / "missions" / f"{name}.yaml")
        grid = build_grid(m)
        margin = m.safety.obstacle_margin_m
        top = m.altitude.target_m
        boxes = [(np.array(o.min[:2]) - margin, np.array(o.max[:2]) + margin) for o in m.obstacles if o.max[2] >= top]
        lo, hi = np.array(m.domain.min[:2]), np.array(m.domain.max[:2])
        t0 = time.perf_counter()
        geo = PlanarGeodesic(boxes, grid.points, bounds=(lo, hi))
        build_s = time.perf_counter() - t0
        w = grid.weights
        plan = run_plan(m, reference=False)
        final = plan.run.history[-1][:, :2]
        t0 = time.perf_counter()
        j_final, _, _ = coverage_cost(geo, w, final)
        cost_ms = 1e3 * (time.perf_counter() - t0)
        rng = np.random.default_rng(0)
        free_pts = grid.points[(w > 0) & geo.free(grid.points)]
        best = np.inf
        for _ in range(args.restarts):
            start = free_pts[rng.choice(len(free_pts), m.n_agents, replace=False)]
            best = min(best, coverage_cost(geo, w, geo_lloyd(geo, w, start, lo, hi))[0])
        starts = np.array([a.start[:2] for a in m.agent_list()])
        from_starts = geo_lloyd(geo, w, starts, lo, hi)
        j_starts = coverage_cost(geo, w, from_starts)[0]
        best = min(best, j_final, j_starts)
        row = {"mission": name, "agents": m.n_agents, "cells": grid.cells, "corners": len(geo.corners),
               "euclidean_mbc_j_ratio": plan.metrics["j_ratio"], "euclidean_mbc_geodesic_j_ratio": j_final / best,
               "geodesic_lloyd_from_starts_j_ratio": j_starts / best, "geodesic_j_opt_m2": best,
               "build_ms": 1e3 * build_s, "cost_ms": cost_ms}
        rows.append(row)
        print(f"{name:11} N={m.n_agents} straight-line MBC: J/J_opt {row['euclidean_mbc_j_ratio']:.3f} (straight), "
              f"{row['euclidean_mbc_geodesic_j_ratio']:.3f} (geodesic); geodesic Lloyd from the starts "
              f"{row['geodesic_lloyd_from_starts_j_ratio']:.3f}; build {row['build_ms']:.1f} ms, one cost {cost_ms:.1f} ms",
              flush=True)
    print(write("geodesic", {"rows": rows}))


if __name__ == "__main__":
    main()
