"""Benchmark: `mbc-gcs sweep` plan throughput with one and with two local Dask workers, side by
side in one run (the same study twice, each in a fresh output folder; J_opt cached beforehand
so both measure the runs, not the first J_opt computation). Throughput: runs per minute from the
first run's start to the last run's end (the rows' started_at / finished_at); also the whole
command's wall time, which adds the cluster's start and shutdown (a few seconds).

    python bench/sweep.py [--runs 32] [--iterations 500] [--agents 9]

Writes bench/results/sweep.json.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def study(tmp: Path, runs: int, iterations: int, agents: int) -> Path:
    raw = {"fileversion": 1, "name": "bench", "base": str(ROOT / "missions" / "9agents.yaml"), "runs": "plan",
           "grid": {"controller.seed": {"range": [0, runs]}},
           "set": {"controller.iterations": iterations, "agents.count": agents, "controller.grid_m": 2.0}}
    path = tmp / "study.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


def one(path: Path, out: Path, workers: int) -> dict[str, Any]:
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "mbc_gcs", "sweep", str(path), "--out", str(out), "--workers", str(workers), "--no-plots"],
                       capture_output=True, text=True, cwd=ROOT)
    wall = time.perf_counter() - t0
    assert p.returncode == 0, p.stderr[-2000:]
    rows = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
    busy = sum(r["run_wall_s"] for r in rows)
    span = max(r["finished_at"] for r in rows) - min(r["started_at"] for r in rows)  # the runs, without the cluster's start
    return {"workers": workers, "runs": len(rows), "wall_s": round(wall, 2), "runs_per_min": round(60.0 * len(rows) / wall, 2),
            "runs_span_s": round(span, 2), "runs_per_min_in_span": round(60.0 * len(rows) / span, 2),
            "run_wall_s_sum": round(busy, 2), "workers_seen": len({r["worker"] for r in rows}),
            "j_ratio_median": sorted(r["j_ratio"] for r in rows)[len(rows) // 2]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=32)
    ap.add_argument("--iterations", type=int, default=500)
    ap.add_argument("--agents", type=int, default=9)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = study(Path(tmp), args.runs, args.iterations, args.agents)
        (Path(tmp) / "warm").mkdir()
        warm = study(Path(tmp) / "warm", 1, 5, args.agents)  # the J_opt cache, once
        subprocess.run([sys.executable, "-m", "mbc_gcs", "sweep", str(warm), "--out", str(Path(tmp) / "warm" / "out"), "--workers", "1",
                        "--no-plots"], capture_output=True, cwd=ROOT, check=True)
        cases = [one(path, Path(tmp) / f"w{w}", w) for w in (1, 2)]
    for c in cases:
        print(json.dumps(c))
    ratio = cases[1]["runs_per_min_in_span"] / cases[0]["runs_per_min_in_span"]
    whole = cases[1]["runs_per_min"] / cases[0]["runs_per_min"]
    print(f"two workers: {ratio:.2f} times one worker's throughput ({whole:.2f} with the cluster's start)")
    path_out = write("sweep", {"runs": args.runs, "iterations": args.iterations, "agents": args.agents, "cases": cases,
                               "throughput_ratio_2_to_1": round(ratio, 3), "wall_ratio_2_to_1_with_cluster_start": round(whole, 3)})
    print(f"wrote {path_out}")


if __name__ == "__main__":
    main()
