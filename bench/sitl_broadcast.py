"""Broadcast mode against real PX4 SITL (issue 14): three SIH quadrotors (a PX4 build, see
../shared/reference/mavlink.md section 8) with homes at the mission's starts, an agent beside
each (`udpin://0.0.0.0:14540+i`, the instance's offboard port), the agents' radio sides and the
ground station on a shared radio channel on 127.0.0.1 (optionally lossy), then `fly` in real time
and `replay --verify` on the log. With `--mode central` the ground station flies the three
itself on their offboard ports (issue 17: the speed limits read from PX4, each step streamed as a
ramp with a velocity feed-forward; `--no-feedforward` streams the targets alone).

    python bench/sitl_broadcast.py --px4 PX4-Autopilot/build/px4_sitl_default [--loss 0.1] [--mode central]
        [--no-feedforward] [--name NAME]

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
from _common import tracking_errors, write  # noqa: E402

MISSION = """\
fileversion: 1
name: sitl-broadcast
origin: {{lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}}
domain: {{min: [0, 0, 0], max: [40, 40, 20]}}
agents:
{agents}
controller: {{variant: mbc, dimension: 3, iterations: 40, seed: 1, step_cap_m: 3.0, grid_m: 1.0, mode: {mode}}}
altitude: {{policy: target, target_m: 10}}
safety: {{min_separation_m: 4, geofence: {{min: [-10, -10, 0], max: [50, 50, 25]}}, geofence_margin_m: 3}}
timing: {{iteration_period_s: 1.0, setpoint_rate_hz: 10}}
end_action: land
"""
STARTS = [(10.0, 0.0, 0.0), (20.0, 0.0, 0.0), (30.0, 0.0, 0.0)]


def homes() -> list[tuple[float, float, float]]:
    """Each start of :data:`STARTS` on Earth (the mission's origin): the SITL instances' homes
    as latitude, longitude [deg] and altitude [m]."""
    from mbc_gcs.frames import Geodetic, enu_to_geodetic

    origin = Geodetic(47.397742, 8.545594, 488.0)
    out = []
    for start in STARTS:
        lat, lon, alt = enu_to_geodetic(origin, np.array(start))
        out.append((float(lat), float(lon), float(alt)))
    return out


def start_px4(build: Path, work: Path) -> list[subprocess.Popen[bytes]]:
    procs = []
    for i, (lat, lon, alt) in enumerate(homes()):
        d = work / f"px4-{i}"
        d.mkdir()
        env = dict(os.environ, PX4_SYS_AUTOSTART="10040", PX4_SIMULATOR="sihsim", PX4_SIM_MODEL="sihsim_quadx",
                   PX4_HOME_LAT=f"{lat:.8f}", PX4_HOME_LON=f"{lon:.8f}", PX4_HOME_ALT=f"{alt:.2f}")
        with open(d / "px4.log", "wb") as log:
            procs.append(subprocess.Popen([str(build / "bin" / "px4"), "-d", "-i", str(i), "-w", str(d), "-s",
                                           "etc/init.d-posix/rcS", str(build / "etc")], env=env, stdout=log,
                                          stderr=subprocess.STDOUT, cwd=d, start_new_session=True))
    return procs


async def central(work: Path, feedforward: bool, url: str = "udpin://0.0.0.0:{port}", base_port: int = 14540,
                  port_step: int = 1, autopilot: str = "px4",
                  preflight_timeout_s: float = 120) -> tuple[dict[str, object], Path, list[dict[str, object]]]:
    """The mission flown in central mode: vehicle i at ``url`` with port base_port + port_step i."""
    from mbc_gcs.flight import FlightOptions, fly
    from mbc_gcs.mission import load_mission

    agents_yaml = "\n".join(f"  - {{id: {i + 1}, start: {list(s)}, url: \"{url.format(port=base_port + port_step * i)}\", "
                            f"autopilot: {autopilot}}}" for i, s in enumerate(STARTS))
    (work / "mission.yaml").write_text(MISSION.format(agents=agents_yaml, mode="central"))
    m = load_mission(work / "mission.yaml")
    summary, run = await fly(m, FlightOptions(logs=work / "logs", preflight_timeout_s=preflight_timeout_s,
                                              feedforward=feedforward))
    return summary, run, []


async def flight(work: Path, loss: float) -> tuple[dict[str, object], Path, list[dict[str, object]]]:
    from mbc_gcs.agent import Agent
    from mbc_gcs.flight import FlightOptions, fly
    from mbc_gcs.mission import load_mission
    from sim.radio import RadioChannel

    radio = RadioChannel(loss=loss)
    radio.open()
    agents_yaml = "\n".join(f"  - {{id: {i + 1}, start: {list(s)}, url: \"udpout://127.0.0.1:{radio.ground_port}\", "
                            "autopilot: px4}" for i, s in enumerate(STARTS))
    (work / "mission.yaml").write_text(MISSION.format(agents=agents_yaml, mode="broadcast"))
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


def tracking(run: Path) -> dict[str, float]:
    """How far each vehicle was from its target one iteration after it was sent (mean, p95) [m]."""
    e = tracking_errors(run)
    if not e.size:
        e = np.zeros(1)
    return {"mean": round(float(e.mean()), 3), "p95": round(float(np.percentile(e, 95)), 3)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--px4", required=True, type=Path, help="a PX4 SITL build directory (build/px4_sitl_default)")
    ap.add_argument("--loss", type=float, default=0.0)
    ap.add_argument("--mode", choices=("broadcast", "central"), default="broadcast")
    ap.add_argument("--no-feedforward", action="store_true", help="central mode: stream the targets alone")
    ap.add_argument("--name", default="sitl_broadcast")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        procs = start_px4(args.px4.resolve(), work)
        try:
            if args.mode == "central":
                summary, run, agents = asyncio.run(central(work, not args.no_feedforward))
            else:
                summary, run, agents = asyncio.run(flight(work, args.loss))
        finally:
            for p in procs:
                os.killpg(p.pid, signal.SIGTERM)
                p.wait(timeout=10)
        v = subprocess.run([sys.executable, "-m", "mbc_gcs", "replay", "--verify", "--no-plots", str(run)], capture_output=True,
                           text=True, cwd=Path(__file__).resolve().parent.parent)
        track = tracking(run)
    keys = ("j_ratio", "converged_iteration_5pct", "min_separation_m", "separation_violations", "obstacle_violations",
            "geofence_violations", "landed_all", "mode", "speed_limits", "step_caps_m", "downlink_bytes_per_iteration",
            "broadcast_overrides", "agent_step_mismatch_max_m", "broadcast")
    out = {"loss": args.loss, "feedforward": not args.no_feedforward, **{k: summary.get(k) for k in keys}, "agents": agents,
           "tracking_m": track, "replay_identical": v.returncode == 0, "replay": v.stdout.strip().splitlines()[-1:]}
    print(json.dumps(out, indent=1)[:4000])
    print(write(args.name, out))


if __name__ == "__main__":
    main()
