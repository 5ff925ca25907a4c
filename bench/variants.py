"""Benchmark: tuning each variant (BC, PBC, MBC, Lloyd) on the thesis setup.

Runs every combination of the ``--grid`` values for each variant over seeds and team sizes, in
parallel processes, and reports per configuration the median J/J_opt, convergence (5 %), path
ratio and safety holds, and how many seeds end above 1.05 J_opt. This is the evidence behind the
per-variant defaults in docs/algorithm.md.

    python bench/variants.py --variants bc pbc --seeds 5 --agents 9 \\
        --grid controller.gains.step_gain=0.5,1,2 controller.smoothing=0.8,0.9 [--set KEY=VALUE ...]
        [--mission missions/9agents.yaml] [--jobs 2] [--name variants]

A grid or set value ``default`` leaves the field to the variant's default. Writes
bench/results/<name>.json.
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import apply_overrides, write  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def _run(job: tuple[str, str, int, int, list[str]]) -> dict[str, Any]:
    from mbc_gcs.mission import parse_mission
    from mbc_gcs.planner import run_plan

    mission_file, variant, n, seed, sets = job
    raw = yaml.safe_load(Path(mission_file).read_text())
    raw["agents"]["count"] = n
    raw["name"] = f"thesis-{n}"
    raw["controller"]["variant"] = variant
    apply_overrides(raw, [s for s in sets if not s.endswith("=default")])
    for s in sets:
        if s.endswith("=default"):
            key = s.split("=", 1)[0].split(".")
            obj = raw
            for k in key[:-1]:
                obj = obj.get(k, {})
            obj.pop(key[-1], None)
    mission = parse_mission(raw, source=mission_file)
    r = run_plan(mission, seed=seed, reference=False).metrics
    return {"variant": variant, "agents": n, "seed": seed, "settings": sets, "iterations": mission.controller.iterations,
            **{k: r[k] for k in (
        "j_ratio", "converged_iteration_5pct", "converged_iteration_1pct", "path_ratio", "safety_holds", "wall_s")}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--variants", nargs="+", default=["bc", "pbc", "mbc", "lloyd"])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--agents", type=int, nargs="+", default=[9])
    ap.add_argument("--mission", default=str(ROOT / "missions" / "9agents.yaml"))
    ap.add_argument("--grid", nargs="*", default=[], metavar="KEY=V1,V2")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--name", default="variants")
    args = ap.parse_args()
    axes = [[f"{k}={v}" for v in vals.split(",")] for k, _, vals in (g.partition("=") for g in args.grid)]
    configs = [list(args.set) + list(c) for c in itertools.product(*axes)] if axes else [list(args.set)]
    jobs = [(args.mission, v, n, s, c) for v in args.variants for n in args.agents for c in configs for s in range(args.seeds)]
    with ProcessPoolExecutor(args.jobs) as pool:
        runs = list(pool.map(_run, jobs))
    rows = []
    for v in args.variants:
        for n in args.agents:
            for c in configs:
                rs = [r for r in runs if r["variant"] == v and r["agents"] == n and r["settings"] == c]
                def med(key: str, rs: list[dict[str, Any]] = rs) -> float:
                    return float(statistics.median([r["iterations"] + 1 if r[key] is None else r[key] for r in rs]))

                row = {"variant": v, "agents": n, "settings": c, "seeds": len(rs), "j_ratio": med("j_ratio"),
                       "j_ratio_max": max(r["j_ratio"] for r in rs), "above_5pct": sum(r["j_ratio"] > 1.05 for r in rs),
                       "conv5": med("converged_iteration_5pct"), "conv1": med("converged_iteration_1pct"),
                       "path_ratio": med("path_ratio"), "holds": med("safety_holds")}
                rows.append(row)
                print(f"{v:5} N={n:<3} {' '.join(c):70} J/Jo {row['j_ratio']:.4f} (max {row['j_ratio_max']:.3f}, "
                      f"{row['above_5pct']}/{len(rs)} > 1.05) conv5 {row['conv5']:.0f} conv1 {row['conv1']:.0f} "
                      f"path {row['path_ratio']:.2f} holds {row['holds']:.0f}", flush=True)
    path = write(args.name, {"mission": args.mission, "grid": args.grid, "set": args.set, "rows": rows, "runs": runs})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
