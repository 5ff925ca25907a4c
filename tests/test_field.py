"""Field behaviour as an operator meets it: `fly` against `sim --mission` of the same file at their
defaults, land-all from another terminal as an operator stop, a watcher on --forward that lands one
vehicle, two missions in a row on the same PX4 vehicles, and vehicles that take 45 s to get a
position estimate."""

from __future__ import annotations

import asyncio
import json
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from conftest import MISSIONS, ROOT
from pymavlink.dialects.v20 import common as mavlink

from mbc_gcs.flight import FlightOptions, fly
from mbc_gcs.mission import load_mission
from sim.autopilots import VehicleConfig
from sim.fleet import FleetConfig, enu_home
from sim.server import FleetServer

pytestmark = pytest.mark.slow

ORIGIN = (47.397742, 8.545594, 488.0)


def low_mission(tmp_path: Path, n: int = 3, iterations: int = 15, **agents: Any) -> Path:
    """n PX4 agents covering 40 m x 40 m from 10 m (quick to climb and to land)."""
    raw = {
        "fileversion": 1, "name": "low",
        "origin": {"lat_deg": ORIGIN[0], "lon_deg": ORIGIN[1], "alt_m": ORIGIN[2]},
        "domain": {"min": [0, 0, 0], "max": [40, 40, 15]},
        "agents": {"count": n, "layout": {"kind": "grid", "x": [10, 30], "y": [2, 8], "z": 0}, **agents},
        "controller": {"iterations": iterations, "grid_m": 1.0},
        "altitude": {"policy": "target", "target_m": 10},
        "safety": {"min_separation_m": 4, "geofence": {"min": [-5, -5, 0], "max": [45, 45, 20]}, "geofence_margin_m": 2},
    }
    p = tmp_path / "low.yaml"
    p.write_text(yaml.safe_dump(raw))
    return p


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "mbc_gcs", *args]


@pytest.mark.xdist_group("fixed-ports")  # the mission's own ports (14540-14543, 14550): one test at a time holds them
def test_a_mission_file_flies_unchanged_against_sim_mission_and_land_all_is_an_operator_stop(tmp_path: Path) -> None:
    """missions/4agents.yaml (url_template udp://127.0.0.1:{port}, ports 14540-14543), `sim --mission`
    and `fly` both at their defaults; land-all from a third terminal during the flight.
    (Every file in missions/ flown to completion this way: bench/missions_live.py.)"""
    mission = str(MISSIONS / "4agents.yaml")
    logs = tmp_path / "logs"
    with subprocess.Popen(_cli("sim", "--mission", mission), stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, text=True, cwd=ROOT) as sim:
        try:
            assert sim.stdout is not None
            head = [sim.stdout.readline() for _ in range(5)]
            if not any(head):  # the simulator exited: say why (its stderr), not an empty assertion
                sim.wait(10)
                pytest.fail(f"sim --mission exited with {sim.returncode}: {sim.stderr.read() if sim.stderr else ''}")
            assert all(f"udp 127.0.0.1:{14540 + i}" in head[1 + i] for i in range(4)), "".join(head)
            assert all("-> 127.0.0.1:14550" in line for line in head[1:])  # the second, ground-station port
            with subprocess.Popen(_cli("fly", mission, "--no-tui", "--iterations", "40", "--logs", str(logs)), stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True, cwd=ROOT) as flight:
                try:
                    assert flight.stderr is not None
                    err: list[str] = []
                    for line in flight.stderr:
                        err.append(line)
                        if line.startswith("iteration"):
                            break
                    la = subprocess.run(_cli("land-all", mission), capture_output=True, text=True, cwd=ROOT, timeout=60)
                    out, rest = flight.communicate(timeout=180)
                finally:
                    if flight.poll() is None:
                        flight.kill()
                        flight.wait()
        finally:
            sim.terminate()
            sim.communicate(timeout=20)
    assert la.returncode == 0 and la.stdout.count(": landing") == 4, la.stdout + la.stderr
    text = "".join(err) + rest
    for i in range(4):
        assert f"link udp://127.0.0.1:{14540 + i}: sends to UDP 127.0.0.1:{14540 + i} from local port" in text
    assert flight.returncode == 3, text[-3000:]  # the documented operator-stop code
    assert "Traceback" not in text and "stopped by: operator" in out
    (run,) = list(logs.iterdir())
    s = json.loads((run / "summary.json").read_text())
    assert s["stopped_by"] == "operator" and "land-all" in s["stop_detail"]
    assert s["taken_by_operator"] == [1, 2, 3, 4] and s["failsafe"] == [] and s["lost"] == []
    assert s["landed_all"] and s["end_action_done"] and 1 <= s["iterations"] < 100
    assert s["final_states"] == {"1": "landed", "2": "landed", "3": "landed", "4": "landed"}


async def test_a_watcher_on_forward_sees_every_vehicle_and_its_land_takes_one_out(tmp_path: Path) -> None:
    m = load_mission(low_mission(tmp_path, n=4, iterations=90))
    loop = asyncio.get_running_loop()
    watcher = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    watcher.bind(("127.0.0.1", 0))
    watcher.setblocking(False)
    port = watcher.getsockname()[1]
    seen: dict[int, list[tuple[float, float, float]]] = {}
    gcs_addr: list[Any] = []
    landed_sent = asyncio.Event()
    enc = mavlink.MAVLink(None, srcSystem=254, srcComponent=190)  # QGC set to id 254
    dec = mavlink.MAVLink(None)
    dec.robust_parsing = True

    def readable() -> None:
        while True:
            try:
                data, addr = watcher.recvfrom(65535)
            except BlockingIOError:
                return
            if not gcs_addr:
                gcs_addr.append(addr)
            for msg in dec.parse_buffer(data) or ():
                if msg.get_type() == "LOCAL_POSITION_NED":
                    seen.setdefault(msg.get_srcSystem(), []).append((msg.x, msg.y, msg.z))

    loop.add_reader(watcher.fileno(), readable)

    def progress(it: int, total: int, info: dict[str, Any]) -> None:
        if it == 30 and gcs_addr:  # the pilot lands vehicle 2 from the watcher
            for _ in range(3):
                watcher.sendto(enc.command_long_encode(2, 1, 21, 0, 0, 0, 0, 0, 0, 0, 0).pack(enc), gcs_addr[0])
            landed_sent.set()

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as gone:
        gone.bind(("127.0.0.1", 0))
        dead = gone.getsockname()[1]  # a watcher that is not there: it costs the flight nothing
    try:
        summary, run = await fly(m, FlightOptions(dry_run=True, speedup=10, logs=tmp_path / "logs", progress=progress,
                                                  forward=[f"udpout://127.0.0.1:{port}", f"udpout://127.0.0.1:{dead}"]))
    finally:
        loop.remove_reader(watcher.fileno())
        watcher.close()
    assert landed_sent.is_set()
    assert sorted(seen) == [1, 2, 3, 4]
    for track in seen.values():
        assert len(track) > 200 and np.ptp(np.array(track)[:, 2]) > 5.0  # positions updating: the climb
    ev = next(e for e in summary["events"] if e["event"] == "vehicle_taken_by_operator")
    assert ev["vehicle"] == 2 and ev["by"].startswith("watcher udpout://127.0.0.1:")
    assert summary["taken_by_operator"] == [2] and summary["failsafe"] == [] and summary["stopped_by"] is None
    assert summary["lost"] == [] and summary["lagging"] == []
    recs = [r for line in (run / "iterations.jsonl").read_text().splitlines() if "iteration" in (r := json.loads(line))]
    assert recs[-1]["active"] == [1, 3, 4]
    assert summary["final_states"]["2"] == "landed" and summary["landed_all"]
    # the three others re-cover the area: J against J_opt of three
    assert summary["j_ratio"] < 1.05, summary["j_ratio"]


async def test_two_missions_in_a_row_on_the_same_px4_vehicles(tmp_path: Path) -> None:
    # 30 iterations of 0.5 s: steps of at most 6 m horizontally, 1.5 m up (PX4's 12 and 3 m/s), so
    # both flights settle and their J/J_opt can be compared
    raw = yaml.safe_load(low_mission(tmp_path, n=3, iterations=30).read_text())
    raw["timing"] = {"iteration_period_s": 0.5, "setpoint_rate_hz": 10}  # the vehicles run 3x: 1.5 of their s
    starts = [(10, 2), (20, 2), (30, 2)]
    cfgs = []
    for i, (e, n) in enumerate(starts):
        lat, lon, alt = enu_home(*ORIGIN, e, n, 0.0)
        cfgs.append(VehicleConfig(sysid=i + 1, home_lat_deg=lat, home_lon_deg=lon, home_alt_m=alt, ekf_delay_s=0.5))
    srv = FleetServer(FleetConfig(cfgs), layout="udp-server", speedup=3.0)
    await srv.start()
    try:
        raw["agents"] = [{"id": i + 1, "start": [e, n, 0], "url": f"udpout://127.0.0.1:{port}"}
                         for i, ((e, n), port) in enumerate(zip(starts, srv.ports))]
        path = tmp_path / "m.yaml"
        path.write_text(yaml.safe_dump(raw))
        runs = []
        for k in range(2):
            summary, run = await fly(load_mission(path), FlightOptions(logs=tmp_path / f"logs{k}"))
            runs.append((summary, run))
    finally:
        await srv.stop()
    (s1, r1), (s2, r2) = runs
    assert s1["landed_all"] and s2["landed_all"]
    landed_at = s1["final_positions_enu"]
    ready = {e["vehicle"]: e["pos_enu"] for e in s2["events"] if e["event"] == "ready"}
    for aid in ("1", "2", "3"):
        start = np.array(starts[int(aid) - 1] + (0,), dtype=float)
        assert np.linalg.norm(np.array(landed_at[aid]) - start) > 5.0  # it landed away from home
        assert np.linalg.norm(np.array(ready[int(aid)]) - np.array(landed_at[aid])) < 1.0
    assert abs(s2["j_ratio"] - s1["j_ratio"]) < 0.05 * s1["j_ratio"], (s1["j_ratio"], s2["j_ratio"])
    assert s2["separation_violations"] == s2["geofence_violations"] == 0


async def test_fly_waits_for_ardupilot_vehicles_that_need_45_s_for_a_position_estimate(tmp_path: Path) -> None:
    cfgs = []
    for i, e in enumerate((15, 25)):
        lat, lon, alt = enu_home(*ORIGIN, e, 5, 0.0)
        # 45 wall seconds at 3x: the estimator is ready 135 simulated seconds after boot
        cfgs.append(VehicleConfig(sysid=i + 1, autopilot="ardupilot", home_lat_deg=lat, home_lon_deg=lon, home_alt_m=alt,
                                  ekf_delay_s=135.0))
    srv = FleetServer(FleetConfig(cfgs), layout="udp-server", speedup=3.0)
    await srv.start()
    said: list[tuple[float, str]] = []
    try:
        raw = yaml.safe_load(low_mission(tmp_path, n=2, iterations=6).read_text())
        raw["agents"] = [{"id": i + 1, "start": [e, 5, 0], "url": f"udpout://127.0.0.1:{port}", "autopilot": "ardupilot"}
                         for i, (e, port) in enumerate(zip((15, 25), srv.ports))]
        path = tmp_path / "m.yaml"
        path.write_text(yaml.safe_dump(raw))
        await asyncio.sleep(2.0)
        t0 = time.monotonic()
        summary, _ = await fly(load_mission(path), FlightOptions(logs=tmp_path / "logs",
                                                                  say=lambda line: said.append((time.monotonic() - t0, line))))
    finally:
        await srv.stop()
    assert summary["landed_all"] and summary["iterations"] == 6
    lines = [line for _, line in said]
    for aid in (1, 2):
        assert f"vehicle {aid}: waiting for heartbeat (0 s)" in lines
        assert any(line.startswith(f"vehicle {aid}: waiting for position estimate") for line in lines)
        ready = next(t for t, line in said if line == f"vehicle {aid}: ready")
        assert 40.0 < ready < 50.0  # it waited the 43 s the estimator needed, and no longer
    assert any(line.startswith("waiting for 2 of 2 vehicles") for line in lines)  # progress while waiting


async def test_kill_from_another_terminal_is_an_operator_stop(tmp_path: Path) -> None:
    import re

    from mbc_gcs.operator import command_all

    path = low_mission(tmp_path, n=2, iterations=200)
    ports: list[int] = []
    result: dict[str, Any] = {}

    def say(line: str) -> None:
        if m := re.match(r"link udpout://127\.0\.0\.1:(\d+):", line):
            ports.append(int(m.group(1)))  # where the dry run's vehicles are, as the flight says

    def progress(it: int, total: int, info: dict[str, Any]) -> None:
        if it == 10 and "task" not in result:
            raw = yaml.safe_load(path.read_text())
            raw["agents"] = [{"id": i + 1, "start": [10 + 20 * i, 2, 0], "url": f"udpout://127.0.0.1:{p}"} for i, p in enumerate(ports)]
            other = tmp_path / "other-terminal.yaml"
            other.write_text(yaml.safe_dump(raw))
            result["task"] = asyncio.get_running_loop().create_task(command_all(load_mission(other), "kill", timeout_s=5.0))

    summary, _ = await fly(load_mission(path), FlightOptions(dry_run=True, speedup=10, logs=tmp_path / "logs",
                                                             progress=progress, say=say))
    assert await result["task"] == {1: "killed", 2: "killed"}
    assert summary["stopped_by"] == "operator" and "kill" in summary["stop_detail"], summary["stop_detail"]
    assert summary["taken_by_operator"] == [1, 2] and summary["failsafe"] == [] and summary["aborted"] is None
    assert summary["landed_all"] and summary["iterations"] < 30
