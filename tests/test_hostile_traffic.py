"""A third party writes to every port the ground station listens on, for tens of seconds of a real-time
flight: garbage, corrupted frames, non-finite and out-of-range telemetry claiming the vehicles' ids,
forged heartbeats, unknown system ids. The flight completes (exit 0, no traceback), everyone lands,
no violation, J/J_opt as a clean run's, and the injector receives nothing. The same with signing on."""

from __future__ import annotations

import json
import math
import random
import re
import select
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
import yaml
from conftest import ROOT
from pymavlink.dialects.v20 import common as mavlink

pytestmark = pytest.mark.slow


def small_mission(tmp_path: Path, iterations: int = 20) -> Path:
    """3 PX4 agents covering 40 m x 40 m from 8 m: converges in about 15 iterations."""
    raw = {
        "fileversion": 1, "name": "hostile",
        "domain": {"min": [0, 0, 0], "max": [40, 40, 10]},
        "agents": {"count": 3, "layout": {"kind": "grid", "x": [12, 28], "y": [2, 8], "z": 0}},
        "controller": {"iterations": iterations, "grid_m": 1.0},
        "altitude": {"policy": "target", "target_m": 8},
        "safety": {"min_separation_m": 4, "geofence": {"min": [-5, -5, 0], "max": [45, 45, 15]}, "geofence_margin_m": 2},
        "timing": {"iteration_period_s": 1.0, "setpoint_rate_hz": 10},
    }
    p = tmp_path / "hostile.yaml"
    p.write_text(yaml.safe_dump(raw))
    return p


def forged_frames(rng: random.Random) -> list[bytes]:
    """One round of hostile traffic: what a stray sender, a buggy companion or an attacker writes."""
    out: list[bytes] = []
    for sysid in (1, 2, 3):
        enc = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
        nan = float("nan")
        out.append(enc.local_position_ned_encode(0, nan, 0.0, -10.0, 0.0, 0.0, 0.0).pack(enc))
        out.append(enc.local_position_ned_encode(0, math.inf, -math.inf, 1e30, 0.0, 0.0, 0.0).pack(enc))
        out.append(enc.local_position_ned_encode(0, 5000.0, 5000.0, -3000.0, 0.0, 0.0, 0.0).pack(enc))
        out.append(enc.global_position_int_encode(0, 950000000, 2000000000, 0, 0, 0, 0, 0, 0).pack(enc))
        out.append(enc.attitude_encode(0, nan, nan, nan, 0.0, 0.0, 0.0).pack(enc))
        # a forged autopilot heartbeat: disarmed, in LAND (PX4 AUTO.LAND)
        out.append(enc.heartbeat_encode(2, 12, 1, (4 << 16) | (6 << 24), 3).pack(enc))
        out.append(enc.extended_sys_state_encode(0, 1).pack(enc))
        out.append(enc.command_ack_encode(400, 0).pack(enc))
        out.append(enc.home_position_encode(int(1e9), 0, 0, nan, nan, nan, [1, 0, 0, 0], 0, 0, 0).pack(enc))
        out.append(enc.gps_global_origin_encode(0, 0, 0).pack(enc))
        out.append(enc.sys_status_encode(0, 0, 0, 0, 16000, -1, 127, 0, 0, 0, 0, 0, 0).pack(enc))
    stranger = mavlink.MAVLink(None, srcSystem=77, srcComponent=1)
    out.append(stranger.heartbeat_encode(2, 12, 129, 6 << 16, 4).pack(stranger))
    out.append(stranger.local_position_ned_encode(0, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0).pack(stranger))
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    out.append(gcs.heartbeat_encode(6, 8, 0, 0, 4).pack(gcs))
    # corrupted frames: a valid frame with one byte flipped (the CRC catches most), and cut ones
    for frame in list(out[:6]):
        b = bytearray(frame)
        k = rng.randrange(1, len(b))
        b[k] ^= 1 << rng.randrange(8)
        out.append(bytes(b))
        out.append(frame[: rng.randrange(1, len(frame))])
    out.append(bytes(rng.getrandbits(8) for _ in range(rng.randrange(1, 600))))
    out.append(b"\xfd" * 300)
    return out


class Injector(threading.Thread):
    """Sends hostile datagrams to ports as they are announced, from one socket; records what it receives."""

    def __init__(self, seconds: float) -> None:
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.ports: list[int] = []
        self.seconds = seconds
        self.sent = 0
        self.received: list[bytes] = []
        self.stop = threading.Event()

    def run(self) -> None:
        rng = random.Random(7)
        end = None
        while not self.stop.is_set():
            if self.ports and end is None:
                end = time.monotonic() + self.seconds
            if end is not None and time.monotonic() > end:
                break
            for frame in forged_frames(rng) if self.ports else ():
                for port in list(self.ports):
                    try:
                        self.sock.sendto(frame, ("127.0.0.1", port))
                        self.sent += 1
                    except OSError:
                        pass
            self._receive(0.05)

    def _receive(self, wait_s: float) -> None:
        """Keep whatever arrives within ``wait_s`` (nothing should)."""
        r, _, _ = select.select([self.sock], [], [], wait_s)
        if r:
            try:
                self.received.append(self.sock.recv(65535))
            except OSError:
                pass

    def drain(self, wait_s: float = 1.0) -> None:
        end = time.monotonic() + wait_s
        while time.monotonic() < end:
            self._receive(0.05)


def fly_cli(mission: Path, logs: Path, speedup: float, injector: Injector | None, *extra: str) -> tuple[int, str, dict[str, Any]]:
    err_lines: list[str] = []
    out = ""
    with subprocess.Popen([sys.executable, "-m", "mbc_gcs", "fly", "--dry-run", str(mission), "--no-tui", "--speedup",
                           str(speedup), "--logs", str(logs), *extra],
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT) as proc:
        try:
            assert proc.stderr is not None and proc.stdout is not None
            for line in proc.stderr:
                err_lines.append(line)
                if injector is not None and (m := re.search(r"from local port (\d+)", line)):
                    injector.ports.append(int(m.group(1)))  # every port the ground station listens on
            out = proc.stdout.read()
            proc.wait(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    err = "".join(err_lines)
    (run,) = [d for d in logs.iterdir() if d.is_dir()]
    summary = json.loads((run / "summary.json").read_text())
    return proc.returncode, err + out, summary


@pytest.fixture(scope="module")
def clean_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The same mission without an injector (sped up: the baseline of J/J_opt)."""
    tmp = tmp_path_factory.mktemp("clean")
    code, text, clean = fly_cli(small_mission(tmp), tmp / "logs", 4.0, None)
    assert code == 0, text[-2000:]
    assert not clean["rejected"].get("other") and not any(r.get("wrong_address") for r in clean["rejected"].values())
    return clean


@pytest.mark.parametrize("signing", [False, True], ids=["unsigned", "signed"])
def test_hostile_traffic_on_every_port_during_a_real_time_flight(tmp_path: Path, signing: bool,
                                                                   clean_run: dict[str, Any]) -> None:
    clean = clean_run
    mission = small_mission(tmp_path)
    extra: list[str] = []
    if signing:
        key = tmp_path / "key"
        key.write_bytes(bytes(range(32)))
        extra = ["--signing-key", str(key)]
    inj = Injector(seconds=30.0)
    inj.start()
    try:
        code, text, hostile = fly_cli(mission, tmp_path / "hostile", 1.0, inj, *extra)
    finally:
        inj.stop.set()
        inj.join(10)
    inj.drain(0.5)
    inj.sock.close()
    assert code == 0, text[-3000:]
    assert "Traceback" not in text
    assert len(inj.ports) == 3 and inj.sent > 20_000  # tens of seconds at every port
    assert hostile["wall_s"] > 25.0
    assert inj.received == []  # nothing goes back to a sender that never proved to be a vehicle
    assert hostile["landed_all"] and hostile["end_action_done"]
    assert hostile["separation_violations"] == hostile["geofence_violations"] == hostile["obstacle_violations"] == 0
    assert hostile["lost"] == [] and hostile["failsafe"] == []
    assert hostile["j_ratio"] <= 1.05 * clean["j_ratio"], (hostile["j_ratio"], clean["j_ratio"])
    rej = hostile["rejected"]
    if signing:  # nothing the injector sends is signed with the key: every frame fails the signature
        assert rej["link"]["bad_frames"] > 10_000 and not rej.get("other")
    else:
        for v in ("1", "2", "3"):
            assert rej[v].get("wrong_address", 0) > 1000  # the forged frames claiming each vehicle, counted
        assert rej["other"]["wrong_address"] > 100  # strangers and our own id, from a place no vehicle is
        assert rej["link"]["bad_frames"] > 100
