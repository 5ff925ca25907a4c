"""Benchmark: computational load of the engine (the thesis's 2046 s case and beyond).

1. The thesis setup: 9 agents, 3D, target altitude, 500 iterations (repeats, median wall time of
   the controller loop: engine step + safety filter, perfect tracking).
2. Free volumetric coverage (missions/volume.yaml, 9 agents, 500 iterations): wall time, and J on
   the mission's grid against a fine reference (2 m grid, boundary cells split 3 x 3 x 3).
3. Scaling with N = 4 ... 1024 (2 m grid, starts spread over the ground, 500 iterations).
4. Scaling with grid size (N = 9: 2D 4 / 2 / 1 / 0.5 m; 3D 8 / 5 / 4 m), with J accuracy.
5. The thesis setup with MBC's lookahead (controller.lookahead, on by default: a copy of the
   controller run ahead every 5 iterations), the cost of the straight paths.

Cases 1-4 time the controller itself (``controller.lookahead: null``), as the thesis's figure
does; ``--lookahead`` times them with the lookahead instead.

    python bench/compute.py [--quick] [--lookahead]

Writes bench/results/compute.json.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import spread_team, write  # noqa: E402

from mbc_gcs.coverage import CoverageGrid  # noqa: E402
from mbc_gcs.engine import build_grid  # noqa: E402
from mbc_gcs.mission import Mission, derive, load_mission, parse_mission  # noqa: E402
from mbc_gcs.planner import run_trace  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
LOOKAHEAD = False
"""Whether cases 1-4 keep the missions' lookahead (``--lookahead``)."""


def timed(m: Mission, lookahead: bool | None = None) -> Mission:
    """The mission as timed: the controller alone unless the lookahead is asked for."""
    keep = LOOKAHEAD if lookahead is None else lookahead
    return m if keep else derive(m, {"controller.lookahead": None})


def reference_j(mission, x: np.ndarray) -> float:  # type: ignore[no-untyped-def]
    """J of positions on a fine reference grid (2 m, boundary cells subdivided), normalised."""
    grid = build_grid(mission, cell_m=2.0)
    xc = x[:, : grid.n]
    return grid.refined_value(xc, sub=3) / grid.total_mass


def thesis(repeats: int, lookahead: bool | None = None) -> dict:
    m = timed(load_mission(ROOT / "missions" / "9agents.yaml"), lookahead)
    walls = []
    for seed in range(repeats):
        walls.append(run_trace(m, seed=seed).wall_s)
    return {
        "case": "thesis 9 agents 3D, 500 iterations" + (", lookahead" if m.controller.lookahead else ""),
        "wall_s_median": statistics.median(walls),
        "wall_s_min": min(walls),
        "wall_s_all": walls,
        "thesis_s": 2046.0367,
        "speedup_median": 2046.0367 / statistics.median(walls),
    }


def volume() -> dict:
    m = timed(load_mission(ROOT / "missions" / "volume.yaml"))
    tr = run_trace(m, seed=1)
    grid = build_grid(m)
    errs = []
    for t in (0, 25, 50, 100, len(tr.history) - 1):
        x = tr.history[t]
        j_mission = grid.value(x[:, :3]) / grid.total_mass
        j_ref = reference_j(m, x)
        errs.append({"iteration": t, "j_mission_grid": j_mission, "j_reference": j_ref,
                     "rel_error": abs(j_mission / j_ref - 1)})
    return {
        "case": "volume.yaml 9 agents, 500 iterations, 4 m grid",
        "wall_s": tr.wall_s,
        "per_iteration_ms": 1e3 * tr.wall_s / 500,
        "k_effective": tr.k_effective,
        "accuracy": errs,
        "max_rel_error": max(e["rel_error"] for e in errs),
    }


def scaling_n(ns: list[int], iterations: int) -> list[dict]:
    rows = []
    for n in ns:
        raw = yaml.safe_load((ROOT / "missions" / "9agents.yaml").read_text())
        spread_team(raw, n)
        raw["controller"]["iterations"] = iterations
        m = timed(parse_mission(raw, source=f"<scaling {n}>"))
        t0 = time.perf_counter()
        tr = run_trace(m, seed=0)
        rows.append({
            "agents": n,
            "iterations": iterations,
            "wall_s": tr.wall_s,
            "per_iteration_ms": 1e3 * tr.wall_s / iterations,
            "k_effective": tr.k_effective,
            "signs": tr.signs,
            "j_drop": float(tr.j[-1] / tr.j[0]),
            "total_s": time.perf_counter() - t0,
        })
        print(rows[-1], flush=True)
    return rows


def scaling_grid(iterations: int) -> list[dict]:
    rows = []
    for policy, cells in (("target", [4.0, 2.0, 1.0, 0.5]), ("free", [8.0, 5.0, 4.0])):
        base = ROOT / "missions" / ("9agents.yaml" if policy == "target" else "volume.yaml")
        for cell in cells:
            raw = yaml.safe_load(base.read_text())
            raw["controller"]["grid_m"] = cell
            raw["controller"]["iterations"] = iterations
            m = timed(parse_mission(raw, source=str(base)))
            tr = run_trace(m, seed=0)
            grid = build_grid(m)
            x = tr.history[-1]
            j_grid = grid.value(x[:, : grid.n]) / grid.total_mass
            j_ref = reference_j(m, x) if policy == "free" else CoverageGrid(grid.lo, grid.hi, 0.25).value(x[:, :2]) / (200 * 200)
            rows.append({
                "policy": policy,
                "grid_m": cell,
                "cells": grid.cells,
                "iterations": iterations,
                "per_iteration_ms": 1e3 * tr.wall_s / iterations,
                "rel_error_vs_reference": abs(j_grid / j_ref - 1),
            })
            print(rows[-1], flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer repeats and a smaller N range")
    ap.add_argument("--lookahead", action="store_true", help="time cases 1-4 with the missions' lookahead")
    args = ap.parse_args()
    global LOOKAHEAD
    LOOKAHEAD = args.lookahead
    out: dict = {"lookahead": LOOKAHEAD}
    out["thesis"] = thesis(3 if args.quick else 7)
    print(out["thesis"], flush=True)
    out["thesis_lookahead"] = thesis(3 if args.quick else 7, lookahead=True)
    print(out["thesis_lookahead"], flush=True)
    out["volume"] = volume()
    print({k: v for k, v in out["volume"].items() if k != "accuracy"}, flush=True)
    ns = [4, 9, 16, 64, 256] if args.quick else [4, 9, 16, 36, 64, 144, 256, 576, 1024]
    out["scaling_n"] = scaling_n(ns, 500)
    out["scaling_grid"] = scaling_grid(100)
    print(write("compute", out))


if __name__ == "__main__":
    main()
