"""Benchmark: the thesis setup (N = 4, 9, 16; 3D target altitude; 500 iterations), 5 seeds.

For each N: j_ratio, convergence (5 % and 1 %) against the capped Lloyd reference, path ratio,
wall time, safety; medians over seeds and how many seeds end in a local minimum (> 1.01 J_opt).

    python bench/thesis.py [--seeds 5] [--agents 4 9 16] [--mission missions/9agents.yaml]
                           [--set controller.K=32 ...] [--name thesis]

Writes bench/results/<name>.json.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import apply_overrides, write  # noqa: E402

from mbc_gcs.mission import parse_mission  # noqa: E402
from mbc_gcs.planner import run_plan  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--agents", type=int, nargs="+", default=[4, 9, 16])
    ap.add_argument("--mission", default=str(ROOT / "missions" / "9agents.yaml"))
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    ap.add_argument("--name", default="thesis")
    args = ap.parse_args()
    out = {"settings": args.set, "mission": args.mission, "cases": []}
    for n in args.agents:
        raw = yaml.safe_load(Path(args.mission).read_text())
        raw["agents"]["count"] = n
        raw["name"] = f"thesis-{n}"
        apply_overrides(raw, args.set)
        mission = parse_mission(raw, source=args.mission)
        runs = []
        for seed in range(args.seeds):
            r = run_plan(mission, seed=seed).metrics
            runs.append(r)
            print(
                f"N={n} seed={seed} j_ratio={r['j_ratio']:.4f} conv5={r['converged_iteration_5pct']} "
                f"lloyd5={r['lloyd_converged_iteration_5pct']} conv1={r['converged_iteration_1pct']} "
                f"path_ratio={r['path_ratio']:.3f} wall={r['wall_s']:.3f}s holds={r['safety_holds']} "
                f"viol={r['separation_violations'] + r['obstacle_violations'] + r['geofence_violations']}",
                flush=True,
            )
        big = mission.controller.iterations + 1

        def med(key: str, runs: list = runs, big: int = big) -> float:
            return float(statistics.median([big if r[key] is None else r[key] for r in runs]))

        case = {
            "agents": n,
            "median": {k: med(k) for k in ("j_ratio", "converged_iteration_5pct", "converged_iteration_1pct",
                                            "lloyd_converged_iteration_5pct", "path_ratio", "lloyd_path_ratio",
                                            "wall_s", "per_iteration_ms", "mean_path_m", "path_lower_bound_m")},
            "conv_ratio_to_lloyd": med("converged_iteration_5pct") / med("lloyd_converged_iteration_5pct"),
            "local_minima": sum(1 for r in runs if r["j_ratio"] > 1.01),
            "violations": sum(r["separation_violations"] + r["obstacle_violations"] + r["geofence_violations"] for r in runs),
            "runs": runs,
        }
        out["cases"].append(case)
        print(f"N={n} MEDIAN j_ratio={case['median']['j_ratio']:.4f} conv5={case['median']['converged_iteration_5pct']} "
              f"lloyd5={case['median']['lloyd_converged_iteration_5pct']} ratio={case['conv_ratio_to_lloyd']:.2f} "
              f"path={case['median']['path_ratio']:.3f} minima={case['local_minima']}/{args.seeds} "
              f"wall={case['median']['wall_s']:.3f}s", flush=True)
    print(write(args.name, out))


if __name__ == "__main__":
    main()
