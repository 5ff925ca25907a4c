"""Broadcast mode against real PX4 SITL (issue 14): three SIH quadrotors (a PX4 build, see
../shared/reference/mavlink.md section 8) with homes at the mission's starts, an agent beside
each (`udpin://0.0.0.0:14540+i`, the instance's offboard port), the agents' radio sides and the
ground station on a shared radio channel on 127.0.0.1 (optionally lossy), then `fly` in real time
and `replay --verify` on the log.

    python bench/sitl_broadcast.py --px4 PX4-Autopilot/build/px4_sitl_default [--loss 0.1] [--name NAME]

Writes bench/results/<NAME>.json (default sitl_broadcast). The PX4 instances are stopped at the end.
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

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from _common import write  # noqa: E402

MISSION = """\
fileversion: 1
name: sitl-broadcast
origin: {{lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}}
domain: {{min: [0, 0, 0], max: [40, 40, 20]}}
agents:
{agents}
controller: {{variant: mbc, dimension: 3, iterations: 40, seed: 1, step_cap_m: 3.0, grid_m: 1.0, mode: broadcast}}
altitude: {{policy: target, target_m: 10}}
safety: {{min_separation_m: 4, geofence: {{min: [-10, -10, 0], max: [50, 50, 25]}}, geofence_margin_m: 3}}
timing: {{iteration_period_s: 1.0, setpoint_rate_hz: 10}}
end_action: land
"""
STARTS = [(10.0, 0.0, 0.0), (20.0, 0.0, 0.0), (30.0, 0.0, 0.0)]


def start_px4(build: Path, work: Path) -> list[subprocess.Popen[bytes]]:
    from mbc_gcs.frames import Geodetic, enu_to_geodetic

    origin = Geodetic(47.397742, 8.545594, 488.0)
    procs = []
    for i, start in enumerate(STARTS):
        lat, lon, alt = enu_to_geodetic(origin, np.array(start))
        d = work / f"px4-{i}"
        d.mkdir()
        env = dict(os.environ, PX4_SYS_AUTOSTART="10040", PX4_SIMULATOR="sihsim", PX4_SIM_MODEL="sihsim_quadx",
                   PX4_HOME_LAT=f"{lat:.8f}", PX4_HOME_LON=f"{lon:.8f}", PX4_HOME_ALT=f"{alt:.2f}")
        with open(d / "px4.log", "wb") as log:
            procs.append(subprocess.Popen([str(build / "bin" / "px4"), "-d", "-i", str(i), "-w", str(d), "-s",
                                           "etc/init.d-posix/rcS", str(build / "etc")], env=env, stdout=log,
                                          stderr=subprocess.STDOUT, cwd=d, start_new_session=True))
    return procs


async def flight(work: Path, loss: float) -> tuple[dict[str, object], Path, list[dict[str, object]]]:
    from mbc_gcs.agent import Agent
    from mbc_gcs.flight import FlightOptions, fly
    from mbc_gcs.mission import load_mission
    from sim.radio import RadioChannel

    radio = RadioChannel(loss=loss)
    radio.open()
    agents_yaml = "\n".join(f"  - {{id: {i + 1}, start: {list(s)}, url: \"udpout://127.0.0.1:{radio.ground_port}\", "
                            "autopilot: px4}" for i, s in enumerate(STARTS))
    (work / "mission.yaml").write_text(MISSION.format(agents=agents_yaml))
    m = load_mission(work / "mission.yaml")
    agents = [Agent(m, i + 1, f"udpin://0.0.0.0:{14540 + i}", f"udpout://127.0.0.1:{radio.air_port}") for i in range(len(STARTS))]
    for a in agents:
        await a.start()
    try:
        summary, run = await fly(m, FlightOptions(logs=work / "logs", preflight_timeout_s=120))
    finally:
        for a in agents:
            await a.stop()
        radio.close()
    return summary, run, [a.stats() for a in agents]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--px4", required=True, type=Path, help="a PX4 SITL build directory (build/px4_sitl_default)")
    ap.add_argument("--loss", type=float, default=0.0)
    ap.add_argument("--name", default="sitl_broadcast")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        procs = start_px4(args.px4.resolve(), work)
        try:
            summary, run, agents = asyncio.run(flight(work, args.loss))
        finally:
            for p in procs:
                os.killpg(p.pid, signal.SIGTERM)
                p.wait(timeout=10)
        v = subprocess.run([sys.executable, "-m", "mbc_gcs", "replay", "--verify", "--no-plots", str(run)], capture_output=True,
                           text=True, cwd=Path(__file__).resolve().parent.parent)
    keys = ("j_ratio", "separation_violations", "obstacle_violations", "geofence_violations", "landed_all", "mode",
            "downlink_bytes_per_iteration", "broadcast_overrides", "agent_step_mismatch_max_m", "broadcast")
    out = {"loss": args.loss, **{k: summary.get(k) for k in keys}, "agents": agents, "replay_identical": v.returncode == 0,
           "replay": v.stdout.strip().splitlines()[-1:]}
    print(json.dumps(out, indent=1)[:4000])
    print(write(args.name, out))


if __name__ == "__main__":
    main()
