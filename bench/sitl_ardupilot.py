"""The ground station against real ArduCopter SITL (issue 17): three instances (an ArduPilot
build, see ../shared/reference/mavlink.md section 7) with homes at the mission's starts, flown
in real time in central mode through bench/sitl_broadcast.py's 40-iteration mission, once with
the ramped set-points (a velocity feed-forward, the default) and once with `--no-feedforward`;
then `replay --verify`.
Records where the speed limits came from (WP_SPD* or WPNAV_SPEED*), convergence, tracking and
separation.

    python bench/sitl_ardupilot.py --ardupilot ardupilot [--name NAME]

Writes bench/results/<NAME>.json (default sitl_ardupilot). The SITL processes are stopped at the end.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from _common import write  # noqa: E402
from sitl_broadcast import central, homes, tracking  # noqa: E402


def start_sitl(root: Path, work: Path) -> list[subprocess.Popen[bytes]]:
    procs = []
    for i, (lat, lon, alt) in enumerate(homes()):
        d = work / f"sitl-{i}"
        d.mkdir()
        (d / "id.parm").write_text(f"MAV_SYSID {i + 1}\nSYSID_THISMAV {i + 1}\n")
        defaults = f"{root / 'Tools/autotest/default_params/copter.parm'},{d / 'id.parm'}"
        with open(d / "sitl.log", "wb") as log:
            procs.append(subprocess.Popen(
                [str(root / "build/sitl/bin/arducopter"), "--model", "+", "-I", str(i), "--serial0", "tcp:0",
                 "--home", f"{lat:.8f},{lon:.8f},{alt:.2f},0", "--defaults", defaults],
                cwd=d, stdout=log, stderr=subprocess.STDOUT, start_new_session=True))
    return procs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ardupilot", required=True, type=Path, help="an ArduPilot tree with build/sitl/bin/arducopter")
    ap.add_argument("--name", default="sitl_ardupilot")
    args = ap.parse_args()
    keys = ("j_ratio", "converged_iteration_5pct", "min_separation_m", "separation_violations", "obstacle_violations",
            "geofence_violations", "landed_all", "speed_limits", "step_caps_m")
    runs = []
    for feedforward in (True, False):
        with tempfile.TemporaryDirectory() as tmp:
            work = Path(tmp)
            procs = start_sitl(args.ardupilot.resolve(), work)
            try:
                summary, run, _ = asyncio.run(central(work, feedforward, url="tcp://127.0.0.1:{port}", base_port=5760,
                                                      port_step=10, autopilot="ardupilot", preflight_timeout_s=180))
            finally:
                for p in procs:
                    os.killpg(p.pid, signal.SIGTERM)
                    p.wait(timeout=10)
            v = subprocess.run([sys.executable, "-m", "mbc_gcs", "replay", "--verify", "--no-plots", str(run)],
                               capture_output=True, text=True, cwd=Path(__file__).resolve().parent.parent)
            row = {"feedforward": feedforward, **{k: summary.get(k) for k in keys}, "tracking_m": tracking(run),
                   "replay_identical": v.returncode == 0, "replay": v.stdout.strip().splitlines()[-1:]}
        print(json.dumps(row), flush=True)
        runs.append(row)
    print(write(args.name, {"runs": runs}))


if __name__ == "__main__":
    main()
