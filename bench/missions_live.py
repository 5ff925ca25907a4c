"""Every mission in missions/ flown as a user would: `mbc-gcs sim --mission FILE` in one process and
`mbc-gcs fly FILE` in another, both at their defaults (real time, the mission's own URLs), with
fewer iterations. Records per mission: exit code, wall time, whether it connected (every vehicle
ready), completed (every iteration flown) and landed.

    python bench/missions_live.py [--iterations 3] [--only 4agents,volume] [--name NAME]

Writes bench/results/missions-live.json. About 30 s per mission (the take-off and the landing).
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


def fly_one(mission: Path, iterations: int) -> dict[str, object]:
    with tempfile.TemporaryDirectory() as tmp, subprocess.Popen(
            [sys.executable, "-m", "mbc_gcs", "sim", "--mission", str(mission)], stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, text=True, cwd=ROOT) as sim:
        try:
            assert sim.stdout is not None
            first = sim.stdout.readline()
            if not first.startswith("simulating"):
                return {"mission": mission.name, "error": first + (sim.stderr.read() if sim.stderr else "")}
            t0 = time.monotonic()
            p = subprocess.run([sys.executable, "-m", "mbc_gcs", "fly", str(mission), "--no-tui", "--iterations",
                                str(iterations), "--logs", tmp], capture_output=True, text=True, cwd=ROOT, timeout=600)
            wall = time.monotonic() - t0
        finally:
            sim.terminate()
            sim.communicate(timeout=30)
        runs = list(Path(tmp).iterdir())
        s = json.loads((runs[0] / "summary.json").read_text()) if runs else {}
    ready = p.stderr.count(": ready\n")
    return {"mission": mission.name, "agents": s.get("agents"), "exit_code": p.returncode, "wall_s": round(wall, 1),
            "connected": ready == s.get("agents"), "iterations": s.get("iterations"),
            "completed": s.get("iterations") == iterations, "landed_all": s.get("landed_all"),
            "traceback": "Traceback" in p.stderr, "error_tail": p.stderr[-400:] if p.returncode else ""}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--iterations", type=int, default=3)
    ap.add_argument("--only", help="comma-separated mission names (default: all in missions/)")
    ap.add_argument("--name", default="missions-live", help="results file name (bench/results/NAME.json)")
    args = ap.parse_args()
    files = sorted((ROOT / "missions").glob("*.yaml"))
    if args.only:
        keep = set(args.only.split(","))
        files = [f for f in files if f.stem in keep]
    rows = []
    for f in files:
        row = fly_one(f, args.iterations)
        print(row, flush=True)
        rows.append(row)
    print(write(args.name, {"iterations": args.iterations, "runs": rows,
                                  "all_ok": all(r.get("exit_code") == 0 and r.get("completed") and r.get("landed_all")
                                                for r in rows)}))


if __name__ == "__main__":
    main()
