"""land-all and kill from another process's point of view: real UDP to flying simulated vehicles."""

from __future__ import annotations

import asyncio
import subprocess
import sys
from pathlib import Path

import yaml
from conftest import ROOT, start_sim_process

from mbc_gcs.mission import load_mission
from mbc_gcs.operator import command_all
from sim.autopilots import VehicleConfig
from sim.fleet import FleetConfig
from sim.server import FleetServer


def mission_for(tmp_path: Path, ports: list[int]) -> Path:
    raw = {
        "fileversion": 1,
        "name": "op",
        "domain": {"min": [0, 0, 0], "max": [200, 200, 200]},
        "agents": [{"id": i + 1, "start": [10.0 * i, 0, 0], "url": f"udpout://127.0.0.1:{p}"} for i, p in enumerate(ports)],
        "altitude": {"target_m": 100},
    }
    p = tmp_path / "op.yaml"
    p.write_text(yaml.safe_dump(raw))
    return p


async def flying_fleet(n: int) -> FleetServer:
    srv = FleetServer(FleetConfig([VehicleConfig(sysid=i + 1, ekf_delay_s=0.0) for i in range(n)]), speedup=4.0)
    for ap in srv.fleet.autopilots:
        assert ap._arm_disarm([1.0] + [0.0] * 6, 0.0) == 0
        ap.params["MIS_TAKEOFF_ALT"] = 10.0
        assert ap._takeoff([float("nan")] * 7, 0.0) == 0
    await srv.start()
    await asyncio.sleep(2.5)  # 10 s simulated: up at 10 m
    assert all(not ap.on_ground for ap in srv.fleet.autopilots)
    return srv


async def test_land_all_lands_every_vehicle(tmp_path: Path) -> None:
    srv = await flying_fleet(3)
    try:
        m = load_mission(mission_for(tmp_path, srv.ports))
        result = await command_all(m, "land", timeout_s=5)
        assert result == {1: "landing", 2: "landing", 3: "landing"}
        for _ in range(100):
            if all(ap.on_ground and not ap.armed for ap in srv.fleet.autopilots):
                break
            await asyncio.sleep(0.1)
        assert all(ap.on_ground and not ap.armed for ap in srv.fleet.autopilots)
    finally:
        await srv.stop()


async def test_kill_force_disarms_and_they_fall(tmp_path: Path) -> None:
    srv = await flying_fleet(2)
    try:
        m = load_mission(mission_for(tmp_path, srv.ports + [9]))  # a third agent that is not there
        result = await command_all(m, "kill", timeout_s=1.5)
        assert result[1] == result[2] == "killed" and result[3] == "no heartbeat"
        assert not any(srv.fleet.motors)
        await asyncio.sleep(1.0)
        assert all(ap.on_ground for ap in srv.fleet.autopilots)
    finally:
        await srv.stop()


def test_kill_without_a_terminal_needs_yes(tmp_path: Path) -> None:
    p = mission_for(tmp_path, [9, 10])
    proc = subprocess.run([sys.executable, "-m", "mbc_gcs", "kill", str(p)], capture_output=True, text=True, cwd=ROOT,
                          stdin=subprocess.DEVNULL, timeout=60)
    assert proc.returncode == 2 and "--yes" in proc.stderr and "Traceback" not in proc.stderr


def test_setup_signing_provisions_the_vehicles_then_only_signed_commands_count(tmp_path: Path) -> None:
    """`mbc-gcs setup-signing` over real UDP to a simulator in its own process; then land-all
    without the key is ignored (never acknowledged) and with it answered (the vehicles stand on
    the ground, so the answer is DENIED: what counts is that they heard it)."""
    import os

    sim, ports = start_sim_process(2)
    try:
        mission = mission_for(tmp_path, ports)
        keyfile = tmp_path / "k.key"
        keyfile.write_text(os.urandom(32).hex())
        wrong = tmp_path / "wrong.key"
        wrong.write_text(os.urandom(32).hex())

        def cli(*args: str) -> subprocess.CompletedProcess[str]:
            return subprocess.run([sys.executable, "-m", "mbc_gcs", *args], capture_output=True, text=True, cwd=ROOT, timeout=60)

        proc = cli("setup-signing", str(mission), "--signing-key", str(keyfile), "--timeout", "5")
        assert proc.returncode == 0, proc.stdout + proc.stderr
        assert proc.stdout.splitlines() == ["vehicle 1: signing on", "vehicle 2: signing on"]
        # unsigned, or signed with another key: the vehicles ignore the command
        # unsigned: heard, but the vehicles ignore the command; another key: not even heard
        for extra, what in (([], "not acknowledged"), (["--signing-key", str(wrong)], "no heartbeat")):
            proc = cli("land-all", str(mission), "--timeout", "3", *extra)
            assert proc.returncode == 1 and "Traceback" not in proc.stderr
            assert proc.stdout.count(what) == 2, proc.stdout
        proc = cli("land-all", str(mission), "--timeout", "5", "--signing-key", str(keyfile))
        assert proc.stdout.count("command 21 DENIED") == 2, proc.stdout + proc.stderr
        assert "pymavlink" not in proc.stderr
    finally:
        sim.terminate()
        sim.communicate(timeout=10)
