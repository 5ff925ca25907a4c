"""Missions flown as dry runs the way a user runs them: `mbc-gcs fly --dry-run FILE` (simulated
vehicles in-process, real MAVLink over UDP on 127.0.0.1, the default speed-up), then
`mbc-gcs replay --verify` on the log. Records J/J_opt from telemetry, the relocations the flight
made, violations, landing, wall time and whether the replay re-ran every set-point identically.

    python bench/dryruns.py [--missions wall-gap u-building l-street row tower buildings] [--name NAME]

Writes bench/results/<NAME>.json (default dryruns).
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


def fly(name: str) -> dict[str, object]:
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.monotonic()
        p = subprocess.run([sys.executable, "-m", "mbc_gcs", "fly", "--dry-run", str(ROOT / "missions" / f"{name}.yaml"),
                            "--no-tui", "--logs", tmp], capture_output=True, text=True, cwd=ROOT, timeout=1800)
        wall = time.monotonic() - t0
        logs = sorted(Path(tmp).glob("*"))
        if p.returncode != 0 or not logs:
            return {"mission": name, "exit": p.returncode, "error": (p.stderr or p.stdout)[-2000:]}
        s = json.loads((logs[-1] / "summary.json").read_text())
        v = subprocess.run([sys.executable, "-m", "mbc_gcs", "replay", "--verify", "--no-plots", str(logs[-1])],
                           capture_output=True, text=True, cwd=ROOT, timeout=1800)
        return {
            "mission": name, "exit": p.returncode, "wall_s": round(wall, 1), "j_ratio": s.get("j_ratio"),
            "converged_iteration_5pct": s.get("converged_iteration_5pct"), "path_ratio": s.get("path_ratio"),
            "violations": sum(int(s.get(k) or 0) for k in ("separation_violations", "obstacle_violations", "geofence_violations")),
            "min_separation_m": s.get("min_separation_m"), "landed_all": s.get("landed_all"),
            "relocations": s.get("relocations", []), "replay_identical": v.returncode == 0,
        }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--missions", nargs="+", default=["wall-gap", "u-building", "l-street", "row", "wall-volume", "tower", "buildings"])
    ap.add_argument("--name", default="dryruns")
    args = ap.parse_args()
    rows = []
    for name in args.missions:
        r = fly(name)
        rows.append(r)
        if "error" in r:
            print(f"{name:11} FAILED (exit {r['exit']}): {r['error'][-300:]}", flush=True)
            continue
        print(f"{name:11} J/J_opt {r['j_ratio']:.4f} from telemetry, {len(r['relocations'])} relocation(s), "
              f"violations {r['violations']}, landed {r['landed_all']}, replay identical {r['replay_identical']}, "
              f"{r['wall_s']:.0f} s", flush=True)
    print(write(args.name, {"rows": rows}))


if __name__ == "__main__":
    main()
