"""Benchmark: this checkout beside an older revision, alternating, on one machine in one run.

For a change that must not move the figures (a refactor): each repetition runs, for the base
revision and then for this checkout,

- ``bench/simulator.py`` (100 vehicles, both telemetry sets): the simulator's speed-up,
- ``bench/streaming.py --backends mbc`` (100 vehicles at 10 Hz): CPU, jitter, deadlines,
- ``mbc-gcs fly --dry-run missions/9agents.yaml``: wall time and the flight's figures,
- ``engine``: the controller loop of a plan (engine step + safety filter, perfect tracking) on
  the thesis setup (9 agents, 3D, 500 iterations; best of 5) and on 1,024 agents (the
  bench/compute.py scaling case, 500 iterations), with J at the end,
- ``wind``: the 9-agent dry run in calm air, in 5 m/s of wind with 2 m/s gusts and in 10 m/s
  with 3 m/s gusts (``--sim-wind``, ``--sim-gusts``): how far the vehicles are from each target
  one iteration later (mean, p95), J/J_opt and convergence,

each from its own tree (a git worktree of the base revision, imported through PYTHONPATH), so
both arms see the same machine load. The spread over the repetitions is what a difference has
to beat.

    python bench/sidebyside.py --base fdb01c1 [--reps 3] [--only simulator,streaming,dry-run,engine,wind] [--name NAME]
        [--dry-speedup 25,50]

Writes bench/results/sidebyside.json (or NAME.json).
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import tracking_errors, write  # noqa: E402

HERE = Path(__file__).resolve().parent.parent


def _run(tree: Path, args: list[str], timeout: float = 900.0) -> str:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    out = subprocess.run([sys.executable, *args], cwd=tree, env=env, capture_output=True, text=True, timeout=timeout)
    if out.returncode != 0:
        raise RuntimeError(f"{tree}: {' '.join(args)} failed ({out.returncode}):\n{out.stderr[-2000:]}")
    return out.stdout


def simulator(tree: Path) -> dict[str, float]:
    kept = tree / "bench" / "results" / "sim.json"  # simulator.py rewrites it: the committed figures are put back
    before = kept.read_bytes() if kept.exists() else None
    try:
        rows = [ast.literal_eval(line) for line in _run(tree, ["bench/simulator.py"]).splitlines() if line.startswith("{")]
    finally:
        if before is not None:
            kept.write_bytes(before)
    return {f"sim_{r['telemetry']}_x_real_time": float(r["factor"]) for r in rows}


WINDS = ((0.0, 0.0), (5.0, 2.0), (10.0, 3.0))
"""(mean wind from the west [m/s], gust standard deviation [m/s]) of the wind benchmark."""


def wind(tree: Path, logs: Path) -> dict[str, Any]:
    """The 9-agent dry run in each of :data:`WINDS`: how far the vehicles were from their targets
    one iteration after each (mean, p95), J/J_opt and convergence."""
    import numpy as np

    out: dict[str, Any] = {}
    for speed, gusts in WINDS:
        d = logs / f"wind{speed:g}"
        _run(tree, ["-m", "mbc_gcs", "fly", "--dry-run", "missions/9agents.yaml", "--no-tui", "--logs", str(d),
                    "--sim-wind", "0", f"{speed:g}", "0", "--sim-gusts", f"{gusts:g}"])
        run = sorted(d.glob("*"))[-1]
        summary = json.loads((run / "summary.json").read_text())
        e = tracking_errors(run)
        key = f"wind{speed:g}"
        out[f"{key}_tracking_mean_m"] = round(float(e.mean()), 3)
        out[f"{key}_tracking_p95_m"] = round(float(np.percentile(e, 95)), 3)
        out[f"{key}_j_ratio"] = summary["j_ratio"]
        out[f"{key}_converged_5pct"] = summary["converged_iteration_5pct"]
    return out


def streaming(tree: Path, name: str) -> dict[str, float]:
    out = _run(tree, ["bench/streaming.py", "--backends", "mbc", "--name", name])
    row = ast.literal_eval(next(line for line in out.splitlines() if line.startswith("mbc:")).split(":", 1)[1].strip())
    return {"stream_cpu_core_fraction": row["cpu_core_fraction"], "stream_jitter_p99_ms": row["jitter_p99_ms"],
            "stream_deadlines_met_pct": row["deadlines_met_pct"], "stream_rss_per_vehicle_kb": row["rss_per_vehicle_kb"]}


def dry_run(tree: Path, logs: Path, speedups: list[float]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for s in speedups:
        d = logs / f"x{s:g}"
        _run(tree, ["-m", "mbc_gcs", "fly", "--dry-run", "missions/9agents.yaml", "--no-tui", "--logs", str(d), "--speedup", str(s)])
        run = next(d.glob("*/summary.json")).parent
        summary = json.loads((run / "summary.json").read_text())
        tail = "" if s == 25 else f"_x{s:g}"  # the default speedup keeps the names of earlier results
        err = tracking_errors(run)
        out.update({f"dry_wall_s{tail}": summary["wall_s"], f"dry_j_ratio{tail}": summary["j_ratio"],
                    f"dry_converged_5pct{tail}": summary["converged_iteration_5pct"], f"dry_path_ratio{tail}": summary["path_ratio"],
                    f"dry_sim_lost_s{tail}": summary["sim_lost_s"], f"dry_landed_all{tail}": summary["landed_all"],
                    f"dry_tracking_mean_m{tail}": round(float(err.mean()), 4) if err.size else None})
    return out


ENGINE = """
import json, sys, numpy as np, yaml
from mbc_gcs.mission import MissionError, parse_mission
from mbc_gcs.planner import run_trace
def plain(raw, source):  # the controller alone: without the lookahead where the tree has one
    try:
        return parse_mission({**raw, "controller": {**raw["controller"], "lookahead": None}}, source=source)
    except MissionError:
        return parse_mission(raw, source=source)
m = plain(yaml.safe_load(open("missions/9agents.yaml").read()), "missions/9agents.yaml")
walls = [run_trace(m, seed=0) for _ in range(5)]
out = {"engine_9x500_s": min(t.wall_s for t in walls), "engine_9x500_j_end": float(walls[0].j[-1])}
raw = yaml.safe_load(open("missions/9agents.yaml").read())
raw["agents"] = {"count": 1024, "layout": {"kind": "grid", "x": [5, 195], "y": [5, 195], "z": 0}}
raw["controller"]["iterations"] = 500
raw["safety"]["min_separation_m"] = min(5.0, 0.5 * 190 / 31)
tr = run_trace(plain(raw, "<1024>"), seed=0)
out.update({"engine_1024x500_s": tr.wall_s, "engine_1024x500_j_end": float(tr.j[-1]), "engine_1024x500_holds": tr.held})
print(json.dumps(out))
"""


def engine(tree: Path) -> dict[str, Any]:
    out: dict[str, Any] = json.loads(_run(tree, ["-c", ENGINE]).splitlines()[-1])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--base", required=True, help="the revision to compare with (a commit, tag or branch)")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--only", default="simulator,streaming,dry-run", help="which benchmarks (comma-separated)")
    ap.add_argument("--name", default="sidebyside", help="results file name (bench/results/NAME.json)")
    ap.add_argument("--dry-speedup", default="25", help="the dry run's speedups (comma-separated; default 25, the CLI's)")
    args = ap.parse_args()
    only = set(args.only.split(","))
    known = {"simulator", "streaming", "dry-run", "engine", "wind"}
    if not only <= known:
        ap.error(f"--only: unknown benchmark(s) {sorted(only - known)}")
    base_rev = subprocess.run(["git", "rev-parse", "--short", args.base], cwd=HERE, capture_output=True, text=True,
                              check=True).stdout.strip()
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "base"
        subprocess.run(["git", "worktree", "add", "--detach", "-q", str(base), base_rev], cwd=HERE, check=True)
        try:
            arms: dict[str, list[dict[str, Any]]] = {"base": [], "this": []}
            for k in range(args.reps):
                for arm, tree in (("base", base), ("this", HERE)):
                    row: dict[str, Any] = {}
                    if "simulator" in only:
                        row.update(simulator(tree))
                    if "streaming" in only:
                        row.update(streaming(tree, str(Path(tmp) / f"streaming-{arm}-{k}")))
                    if "dry-run" in only:
                        row.update(dry_run(tree, Path(tmp) / f"logs-{arm}-{k}", [float(v) for v in args.dry_speedup.split(",")]))
                    if "engine" in only:
                        row.update(engine(tree))
                    if "wind" in only:
                        row.update(wind(tree, Path(tmp) / f"wind-{arm}-{k}"))
                    arms[arm].append(row)
                    print(f"{arm} #{k + 1}: {row}", flush=True)
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(base)], cwd=HERE, check=False)
    keys = list(arms["base"][0])
    table = {}
    for key in keys:
        vals = {arm: [r[key] for r in rows] for arm, rows in arms.items()}
        if all(isinstance(v, (int, float)) and not isinstance(v, bool) for vs in vals.values() for v in vs if v is not None):
            table[key] = {arm: {"mean": round(statistics.fmean(v for v in vs if v is not None), 4),
                                "min": min(v for v in vs if v is not None), "max": max(v for v in vs if v is not None)}
                          for arm, vs in vals.items()}
        else:
            table[key] = vals
    for key, v in table.items():
        print(f"{key}: {v}")
    print(write(args.name, {"base": base_rev, "reps": args.reps, "benchmarks": sorted(only), "runs": arms, "summary": table}))


if __name__ == "__main__":
    main()
