"""Benchmark: the non-convex missions under the geodesic (obstacle-aware) coverage cost (issue 13).

For each mission and seeds 0..S-1: MBC under the straight-line metric (what mbc-gcs flew before)
and under the geodesic metric (the default where an obstacle reaches the flight altitude), both
measured with the geodesic J against the geodesic J_opt; the capped Lloyd reference beside them;
the cost per iteration of both metrics; violations.

    python bench/geodesic.py [--missions wall-gap u-building l-street row buildings] [--seeds 5]

Writes bench/results/geodesic.json.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write  # noqa: E402

from mbc_gcs.engine import build_grid  # noqa: E402
from mbc_gcs.mission import derive, load_mission  # noqa: E402
from mbc_gcs.planner import run_plan  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--missions", nargs="+", default=["wall-gap", "u-building", "l-street", "row", "wall-volume", "tower", "buildings"])
    ap.add_argument("--seeds", type=int, default=5)
    args = ap.parse_args()
    rows = []
    for name in args.missions:
        base = load_mission(ROOT / "missions" / f"{name}.yaml")
        geo_m = derive(base, {"controller.metric": "geodesic"})
        straight_m = derive(base, {"controller.metric": "euclidean"})
        geo_grid = build_grid(geo_m)
        runs = []
        for seed in range(args.seeds):
            g = run_plan(geo_m, seed=seed)
            s = run_plan(straight_m, seed=seed, reference=False)
            jo = g.jopt.value
            j_straight = geo_grid.full_pass(s.run.history[-1][:, : geo_grid.n]).j / geo_grid.total_mass
            runs.append({
                "seed": seed, "geodesic_j_ratio": g.metrics["j_ratio"], "lloyd_j_ratio": g.metrics.get("lloyd_j_ratio"),
                "geodesic_conv5": g.metrics["converged_iteration_5pct"], "straight_j_ratio_geodesic": j_straight / jo,
                "straight_j_ratio_own": s.metrics["j_ratio"], "geodesic_ms": g.metrics["per_iteration_ms"],
                "straight_ms": s.metrics["per_iteration_ms"], "path_ratio": g.metrics["path_ratio"],
                "relocations": len(g.run.relocations),
                "violations": sum(g.metrics[k] for k in ("separation_violations", "obstacle_violations", "geofence_violations")),
            })

        def med(key: str, runs: list = runs) -> float:
            vals = [r[key] for r in runs if r[key] is not None]
            return float(statistics.median(vals)) if vals else float("nan")

        row = {"mission": name, "agents": base.n_agents, "metric_by_default": base.metric, "runs": runs,
               **{k: med(k) for k in ("geodesic_j_ratio", "lloyd_j_ratio", "straight_j_ratio_geodesic", "straight_j_ratio_own",
                                      "geodesic_ms", "straight_ms", "path_ratio")},
               "violations": sum(r["violations"] for r in runs)}
        rows.append(row)
        print(f"{name:11} N={base.n_agents:<2} geodesic MBC J/J_opt {row['geodesic_j_ratio']:.3f} (Lloyd {row['lloyd_j_ratio']:.3f}); "
              f"straight-line MBC {row['straight_j_ratio_geodesic']:.3f} measured geodesically "
              f"({row['straight_j_ratio_own']:.3f} in its own metric); {row['geodesic_ms']:.2f} vs {row['straight_ms']:.2f} ms per "
              f"iteration; violations {row['violations']}", flush=True)
    print(write("geodesic", {"seeds": args.seeds, "rows": rows}))


if __name__ == "__main__":
    main()
