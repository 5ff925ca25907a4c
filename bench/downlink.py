"""What the ground station sends over the radio per iteration, central against broadcast mode
(issue 14): `mbc-gcs fly --dry-run` of the thesis setup (missions/9agents.yaml) with N agents,
every byte the ground station put on its links counted (heartbeats, set-points, broadcasts,
commands), the median over the iterations. Broadcast mode flies with the mission's foldover codes
(K = 2 x the code length, which grows with N) and with random signs at a fixed K = 20 (the
thesis's), the two ways to trade the downlink against the estimate's noise.

    python bench/downlink.py [--agents 4 9 16 36] [--iterations 100] [--name NAME]

Writes bench/results/<NAME>.json (default downlink).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent

SETUPS = {
    "central": {"controller.mode": "central"},
    "broadcast-foldover": {"controller.mode": "broadcast"},
    "broadcast-rademacher-K20": {"controller.mode": "broadcast", "controller.perturbation": "rademacher", "controller.K": 20},
}


def mission(n: int, changes: dict[str, object], iterations: int, tmp: Path) -> Path:
    raw = yaml.safe_load((ROOT / "missions" / "9agents.yaml").read_text())
    raw["agents"]["count"] = n
    side = 1
    while side * side < n:
        side += 1
    # the starts: a square grid 20 m apart on the ground (10 m apart, random signs at K = 20 broke the
    # separation in both modes: the noisy steps meet the vehicles' inertia while they are crowded)
    raw["agents"]["layout"] = {"kind": "grid", "x": [60, 60 + 20 * (side - 1)], "y": [0, 20 * (side - 1)], "z": 0}
    raw["controller"]["iterations"] = iterations
    for key, value in changes.items():
        obj = raw
        *head, last = key.split(".")
        for h in head:
            obj = obj.setdefault(h, {})
        obj[last] = value
    p = tmp / f"n{n}.yaml"
    p.write_text(yaml.safe_dump(raw))
    return p


def fly(n: int, setup: str, iterations: int) -> dict[str, object]:
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        path = mission(n, SETUPS[setup], iterations, tmp)
        t0 = time.monotonic()
        p = subprocess.run([sys.executable, "-m", "mbc_gcs", "fly", "--dry-run", str(path), "--no-tui", "--logs", str(tmp / "logs")],
                           capture_output=True, text=True, cwd=ROOT, timeout=3600)
        wall = time.monotonic() - t0
        logs = sorted((tmp / "logs").glob("*"))
        if not logs or not (logs[-1] / "summary.json").exists():
            return {"agents": n, "setup": setup, "exit": p.returncode, "error": (p.stderr or p.stdout)[-2000:]}
        s = json.loads((logs[-1] / "summary.json").read_text())
        b = s.get("broadcast") or {}
        return {
            "agents": n, "setup": setup, "exit": p.returncode, "wall_s": round(wall, 1),
            "downlink_bytes_per_iteration": s.get("downlink_bytes_per_iteration"),
            "by_message": s.get("downlink_bytes_by_message"), "frames_per_broadcast": b.get("frames_per_broadcast"),
            "broadcast_overrides": s.get("broadcast_overrides"), "agent_step_mismatch_max_m": s.get("agent_step_mismatch_max_m"),
            "j_ratio": s.get("j_ratio"), "landed_all": s.get("landed_all"),
            "violations": sum(int(s.get(k) or 0) for k in ("separation_violations", "obstacle_violations", "geofence_violations")),
            "min_separation_m": s.get("min_separation_m"), "agents_in_control": len(b.get("agents_in_control", [])),
            "reports": b.get("reports"), "lost": s.get("lost"), "failsafe": s.get("failsafe"),
        }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agents", nargs="+", type=int, default=[4, 9, 16, 36])
    ap.add_argument("--setups", nargs="+", default=list(SETUPS), choices=list(SETUPS))
    ap.add_argument("--iterations", type=int, default=100)
    ap.add_argument("--name", default="downlink")
    args = ap.parse_args()
    runs = []
    for n in args.agents:
        for setup in args.setups:
            r = fly(n, setup, args.iterations)
            print(json.dumps(r), flush=True)
            runs.append(r)
    out = write(args.name, {"iterations": args.iterations, "runs": runs})
    print(out)


if __name__ == "__main__":
    main()
