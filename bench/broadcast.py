"""Broadcast mode flown the way a user runs it (issue 14): `mbc-gcs fly --dry-run
missions/9agents.yaml --mode broadcast`, then with 10 % of the radio's downlink lost, then with
the downlink cut for 5 s a minute into the coverage, each followed by `mbc-gcs replay --verify`.
Records J/J_opt from telemetry, violations, landing, the radio bytes, overrides, the reports and
their largest step mismatch, the holds, and whether the replay re-ran everything identically.

    python bench/broadcast.py [--mission 9agents] [--name NAME]

Writes bench/results/<NAME>.json (default broadcast).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent

RUNS = {"plain": [], "loss-10pct": ["--broadcast-loss", "0.1"], "cut-5s-at-60s": ["--broadcast-cut", "60:5"]}


def fly(mission: str, name: str, extra: list[str]) -> dict[str, object]:
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.monotonic()
        p = subprocess.run([sys.executable, "-m", "mbc_gcs", "fly", "--dry-run", str(ROOT / "missions" / f"{mission}.yaml"),
                            "--mode", "broadcast", *extra, "--no-tui", "--logs", tmp],
                           capture_output=True, text=True, cwd=ROOT, timeout=1800)
        wall = time.monotonic() - t0
        logs = sorted(Path(tmp).glob("*"))
        if not logs or not (logs[-1] / "summary.json").exists():
            return {"run": name, "exit": p.returncode, "error": (p.stderr or p.stdout)[-2000:]}
        s = json.loads((logs[-1] / "summary.json").read_text())
        v = subprocess.run([sys.executable, "-m", "mbc_gcs", "replay", "--verify", "--no-plots", str(logs[-1])],
                           capture_output=True, text=True, cwd=ROOT, timeout=1800)
        b = s.get("broadcast") or {}
        events = s.get("events", [])
        held = sorted({e["vehicle"] for e in events if e["event"] == "agent_holding" and e.get("iteration", 0) < s["iterations"]})
        return {
            "run": name, "exit": p.returncode, "wall_s": round(wall, 1), "j_ratio": s.get("j_ratio"),
            "converged_iteration_5pct": s.get("converged_iteration_5pct"), "path_ratio": s.get("path_ratio"),
            "violations": sum(int(s.get(k) or 0) for k in ("separation_violations", "obstacle_violations", "geofence_violations")),
            "min_separation_m": s.get("min_separation_m"), "landed_all": s.get("landed_all"),
            "downlink_bytes_per_iteration": s.get("downlink_bytes_per_iteration"),
            "broadcast_overrides": s.get("broadcast_overrides"), "agent_step_mismatch_max_m": s.get("agent_step_mismatch_max_m"),
            "agent_target_offset_max_m": b.get("agent_target_offset_max_m"), "reports": b.get("reports"),
            "applied_per_vehicle": b.get("applied_per_vehicle"), "radio": b.get("radio"),
            "held_during_the_mission": held,
            "resumed": sorted({e["vehicle"] for e in events if e["event"] == "agent_resumed"}),
            "replay_identical": v.returncode == 0, "replay": v.stdout.strip().splitlines()[-1:] if v.stdout else [],
        }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mission", default="9agents")
    ap.add_argument("--runs", nargs="+", default=list(RUNS), choices=list(RUNS))
    ap.add_argument("--name", default="broadcast")
    args = ap.parse_args()
    runs = []
    for name in args.runs:
        r = fly(args.mission, name, RUNS[name])
        print(json.dumps(r), flush=True)
        runs.append(r)
    print(write(args.name, {"mission": args.mission, "runs": runs}))


if __name__ == "__main__":
    main()
