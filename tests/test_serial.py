"""Serial links over real tty devices (pseudo-terminal pairs, bytes through pyserial at both ends):
several vehicles behind one line told apart by system id, the device going away and coming back,
and a whole flight of two vehicles on one serial link."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml
from conftest import ROOT
from ptyline import PtyLine

from mbc_gcs.ingest import Bindings
from mbc_gcs.link import MavCodec, create_link
from sim.autopilots import VehicleConfig
from sim.fleet import FleetConfig
from sim.server import EndpointSpec, FleetServer


@pytest.fixture
def line(tmp_path: Path) -> Any:
    ln = PtyLine(tmp_path)
    yield ln
    ln.close()


async def _until(pred: Any, timeout: float) -> None:
    end = asyncio.get_running_loop().time() + timeout
    while not pred():
        assert asyncio.get_running_loop().time() < end, "timed out"
        await asyncio.sleep(0.05)


async def test_two_vehicles_behind_one_serial_line_and_the_device_coming_back(line: PtyLine) -> None:
    spec = EndpointSpec("serial", str(line.a), 57600)
    srv = FleetServer(FleetConfig([VehicleConfig(sysid=1, ekf_delay_s=0.0), VehicleConfig(sysid=2, ekf_delay_s=0.0)]),
                      layout="endpoints", endpoints=[[spec], [spec]], speedup=2.0)
    heard: list[tuple[float, int, str]] = []
    loop = asyncio.get_running_loop()

    def on_message(msg: Any, now: float) -> None:
        heard.append((loop.time(), msg.get_srcSystem(), msg.get_type()))

    await srv.start()
    link = create_link(f"serial://{line.b}:57600", MavCodec(), on_message, bindings=Bindings(accept=frozenset({1, 2})))
    try:
        await link.open()
        assert link.describe() == f"serial {line.b} at 57600 baud"
        await _until(lambda: {s for _, s, k in heard if k == "HEARTBEAT"} == {1, 2}, 10)
        # a command to vehicle 2 only: its answer comes back, vehicle 1 does not answer
        link.send(("command_long", {"target_system": 2, "target_component": 1, "command": 512, "confirmation": 0,
                                    "param1": 148.0, "param2": 0, "param3": 0, "param4": 0, "param5": 0, "param6": 0,
                                    "param7": 0}), sysid=2)
        await _until(lambda: any(s == 2 and k == "AUTOPILOT_VERSION" for _, s, k in heard), 5)
        assert not any(s == 1 and k == "AUTOPILOT_VERSION" for _, s, k in heard)
        # the device goes away and a new one takes its path (a USB radio unplugged, plugged back)
        line.relink_b()
        gone = loop.time()
        await _until(lambda: not link.connected, 5)  # type: ignore[attr-defined]
        await _until(lambda: link.connected, 10)  # type: ignore[attr-defined]
        await _until(lambda: {s for t, s, k in heard if k == "HEARTBEAT" and t > gone + 0.5} == {1, 2}, 10)
        assert link.bindings is not None and sorted(link.bindings.bound) == [1, 2]
    finally:
        await link.close()
        await srv.stop()


def test_a_flight_of_two_vehicles_over_one_serial_line(tmp_path: Path, line: PtyLine) -> None:
    raw = {
        "fileversion": 1, "name": "serial",
        "domain": {"min": [0, 0, 0], "max": [40, 40, 15]},
        "agents": [{"id": 1, "start": [15, 5, 0], "url": f"serial://{line.b}:57600"},
                   {"id": 2, "start": [25, 5, 0], "url": f"serial://{line.b}:57600"}],
        "controller": {"iterations": 8, "grid_m": 1.0},
        "altitude": {"policy": "target", "target_m": 10},
        "safety": {"min_separation_m": 4, "geofence": {"min": [-5, -5, 0], "max": [45, 45, 20]}, "geofence_margin_m": 2},
    }
    mission = tmp_path / "serial.yaml"
    mission.write_text(yaml.safe_dump(raw))
    with subprocess.Popen([sys.executable, "-m", "mbc_gcs", "sim", "--mission", str(mission), "--serial", f"{line.a}:57600",
                           "--gcs-port", "0", "--speedup", "2"],
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT) as sim:
        try:
            assert sim.stdout is not None
            first = sim.stdout.readline()
            assert first.startswith("simulating 2 vehicle"), first + (sim.stderr.read() if sim.stderr else "")
            text = sim.stdout.readline() + sim.stdout.readline()
            assert text.count(f"serial {line.a} at 57600 baud") == 2
            fly = subprocess.run([sys.executable, "-m", "mbc_gcs", "fly", str(mission), "--no-tui", "--logs", str(tmp_path / "logs")],
                                 capture_output=True, text=True, cwd=ROOT, timeout=240)
        finally:
            sim.terminate()
            sim.communicate(timeout=20)
    assert fly.returncode == 0, fly.stderr[-3000:]
    assert f"link serial://{line.b}:57600: serial {line.b} at 57600 baud (vehicles 1, 2)" in fly.stderr
    (run,) = list((tmp_path / "logs").iterdir())
    s = json.loads((run / "summary.json").read_text())
    assert s["landed_all"] and s["iterations"] == 8 and s["lost"] == []
    assert s["separation_violations"] == s["geofence_violations"] == 0
    assert s["j_ratio"] < 2.0  # 8 iterations: still spreading out
