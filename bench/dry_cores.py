"""Benchmark: dry runs with the simulated fleet in a process of its own against in the ground
station's event loop, alternating in one run (the same machine load for every arm).

Each repetition flies, the way a user runs it, ``mbc-gcs fly --dry-run MISSION --no-tui`` in
every arm: ``--sim-in-process`` at the speed-up given, and the simulator's own process at each
speed-up of ``--speedups``. Per run: wall time, mission time, ``sim_lost_s`` (and its share of
the mission time), the CPU seconds of the ground station and its simulator together per wall
second (the cores used), J/J_opt, the 5 % convergence iteration, the tracking error one
iteration after each target (mean, p95, from the log) and whether every vehicle landed.

    python bench/dry_cores.py [--mission missions/9agents.yaml | --agents 100] [--iterations N]
                              [--speedups 25,50] [--lags 0.2,0.05] [--in-process-speedup 25] [--reps 3]
                              [--name NAME]

``--agents N`` flies the 9-agent mission with N agents on a grid (x 10-190 m, y 0-60 m).
Writes bench/results/<NAME>.json (default dry_cores).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import tracking_errors, write  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def tracking(run: Path) -> dict[str, float]:
    """The tracking error of a flight (:func:`_common.tracking_errors`): mean and p95 [m]."""
    e = tracking_errors(run)
    if not e.size:
        return {"tracking_mean_m": float("nan"), "tracking_p95_m": float("nan")}
    return {"tracking_mean_m": round(float(np.mean(e)), 3), "tracking_p95_m": round(float(np.percentile(e, 95)), 3)}


def fly(mission: Path, logs: Path, extra: list[str]) -> dict[str, Any]:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, "-m", "mbc_gcs", "fly", "--dry-run", str(mission), "--no-tui", "--logs", str(logs),
                        *extra], capture_output=True, text=True, cwd=ROOT, timeout=3600)
    wall = time.monotonic() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    runs = sorted(d for d in logs.iterdir() if d.is_dir())
    if not runs or not (runs[-1] / "summary.json").exists():
        return {"exit": p.returncode, "error": p.stderr[-1500:]}
    s = json.loads((runs[-1] / "summary.json").read_text())
    if s.get("aborted") or not s.get("j_ratio"):
        return {"exit": p.returncode, "aborted": s.get("aborted"), "wall_s": round(wall, 2), "error": p.stderr[-800:]}
    mission_s = float(s["mission_s"])
    return {"exit": p.returncode, "wall_s": round(wall, 2), "mission_s": round(mission_s, 1),
            "sim_lost_s": round(float(s["sim_lost_s"]), 1), "lost_share": round(float(s["sim_lost_s"]) / mission_s, 3),
            "cores_used": round(cpu / wall, 2), "j_ratio": s["j_ratio"], "converged_5pct": s["converged_iteration_5pct"],
            "path_ratio": s["path_ratio"], "landed_all": s["landed_all"], "min_separation_m": s["min_separation_m"],
            "violations": {k: s[k] for k in ("separation_violations", "geofence_violations", "obstacle_violations")},
            "lost": s["lost"], "failsafe": s["failsafe"], "lagging": len(s.get("lagging") or []), **tracking(runs[-1])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mission", default=str(ROOT / "missions" / "9agents.yaml"))
    ap.add_argument("--agents", type=int, help="the 9-agent mission with this many agents on a grid")
    ap.add_argument("--iterations", type=int)
    ap.add_argument("--speedups", default="25,50", help="speed-ups of the simulator-process arms (comma-separated)")
    ap.add_argument("--lags", default="", help="--sim-lag values: each speed-up's arm once per value (comma-separated; "
                                                "default: fly's own)")
    ap.add_argument("--in-process-speedup", type=float, default=25.0, help="the in-process arm's (0: no such arm)")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--name", default="dry_cores")
    args = ap.parse_args()
    arms: list[tuple[str, list[str]]] = []
    if args.in_process_speedup > 0:
        arms.append((f"in-process {args.in_process_speedup:g}x", ["--sim-in-process", "--speedup", str(args.in_process_speedup)]))
    lags = [g.strip() for g in args.lags.split(",") if g.strip()] or [None]
    for s in args.speedups.split(","):
        for lag in lags:
            if s.strip():
                arms.append((f"process {float(s):g}x" + (f" lag {float(lag):g}" if lag else ""),
                             ["--speedup", s.strip(), *(["--sim-lag", lag] if lag else [])]))
    its = ["--iterations", str(args.iterations)] if args.iterations else []
    with tempfile.TemporaryDirectory() as tmp:
        mission = Path(args.mission).resolve()
        if args.agents:
            raw = yaml.safe_load(mission.read_text())
            raw["name"] = f"{args.agents}agents"
            raw["agents"]["count"] = args.agents
            raw["agents"]["layout"] = {"kind": "grid", "x": [10, 190], "y": [0, 60], "z": 0}
            mission = Path(tmp) / f"{args.agents}agents.yaml"
            mission.write_text(yaml.safe_dump(raw, sort_keys=False))
        rows: dict[str, list[dict[str, Any]]] = {name: [] for name, _ in arms}
        for k in range(args.reps):
            for name, extra in arms:
                logs = Path(tmp) / f"logs-{len(rows[name])}-{name.replace(' ', '-')}"
                logs.mkdir()
                row = fly(mission, logs, [*extra, *its])
                rows[name].append(row)
                print(f"#{k + 1} {name}: {row}", flush=True)
    summary: dict[str, Any] = {}
    for name, rs in rows.items():
        ok = [r for r in rs if "j_ratio" in r]
        summary[name] = {key: {"mean": round(statistics.fmean(vals), 3), "min": min(vals), "max": max(vals)}
                         for key in ("wall_s", "mission_s", "sim_lost_s", "lost_share", "cores_used", "j_ratio", "converged_5pct",
                                     "tracking_mean_m", "tracking_p95_m")
                         if (vals := [r[key] for r in ok if isinstance(r.get(key), (int, float))])}
        summary[name]["failed"] = len(rs) - len(ok)
        print(f"{name}: {summary[name]}")
    print(write(args.name, {"mission": str(args.mission), "agents": args.agents, "iterations": args.iterations,
                            "reps": args.reps, "cpu_count": os.cpu_count(), "runs": rows, "summary": summary}))


if __name__ == "__main__":
    main()
