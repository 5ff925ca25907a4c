"""Benchmark: safety over every shipped mission and several seeds.

Runs `plan` (perfect tracking) for each mission in missions/ and seeds 0..S-1, and counts
separation, obstacle and geofence violations (all must be zero), safety holds and the minimum
separation reached.

    python bench/safety.py [--seeds 5]

Writes bench/results/safety.json.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write  # noqa: E402

from mbc_gcs.mission import load_mission  # noqa: E402
from mbc_gcs.planner import run_plan  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=5)
    args = ap.parse_args()
    rows = []
    for path in sorted((ROOT / "missions").glob("*.yaml")):
        m = load_mission(path)
        for seed in range(args.seeds):
            r = run_plan(m, seed=seed, reference=False).metrics
            row = {
                "mission": path.name,
                "seed": seed,
                "separation_violations": r["separation_violations"],
                "obstacle_violations": r["obstacle_violations"],
                "geofence_violations": r["geofence_violations"],
                "safety_holds": r["safety_holds"],
                "min_separation_m": r["min_separation_m"],
                "required_separation_m": m.safety.min_separation_m,
                "j_ratio": r["j_ratio"],
            }
            rows.append(row)
            print(row, flush=True)
    total = sum(r["separation_violations"] + r["obstacle_violations"] + r["geofence_violations"] for r in rows)
    print(f"violations in {len(rows)} runs: {total}")
    print(write("safety", {"seeds": args.seeds, "runs": rows, "total_violations": total}))


if __name__ == "__main__":
    main()
