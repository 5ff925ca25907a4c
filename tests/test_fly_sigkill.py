"""The ground station killed with SIGKILL: the vehicles (a separate simulator process) fail safe,
hold then land, and the log up to the kill stays readable."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from conftest import ROOT, pair_mission, start_sim_process
from pymavlink import mavutil


def test_sigkill_vehicles_hold_then_land_and_the_log_is_readable(tmp_path: Path) -> None:
    sim, ports = start_sim_process(2, "--speedup", "2")
    gcs: subprocess.Popen[str] | None = None
    clients: list = []
    try:
        mission = pair_mission(tmp_path, "killed", ports, {"min": [-20, -20, 0], "max": [60, 60, 40]},
                               {"iterations": 300, "grid_m": 2.0}, {"target_m": 20})
        logs = tmp_path / "logs"
        gcs = subprocess.Popen([sys.executable, "-m", "mbc_gcs", "fly", str(mission), "--no-tui", "--logs", str(logs)],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        assert gcs.stderr is not None
        deadline = time.time() + 120
        for line in gcs.stderr:
            if line.startswith("iteration") or time.time() > deadline:
                break
        time.sleep(2.0)
        os.kill(gcs.pid, signal.SIGKILL)
        gcs.wait(10)
        t_kill = time.time()
        # watch the vehicles without sending heartbeats (they would count as a ground station)
        for port in ports:
            c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=201, source_component=1)
            c.mav.ping_send(0, 0, 0, 0)  # any message registers us as a peer
            clients.append(c)
        first_hold: dict[int, float] = {}
        landed: set[int] = set()
        end = time.time() + 60
        while time.time() < end and len(landed) < 2:
            for i, c in enumerate(clients):
                hb = c.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
                if hb is None or hb.get_srcSystem() != i + 1:
                    continue
                main, sub = (hb.custom_mode >> 16) & 0xFF, hb.custom_mode >> 24
                if (main, sub) == (4, 3) and i not in first_hold:
                    first_hold[i] = time.time() - t_kill
                if not hb.base_mode & 128:
                    landed.add(i)
        assert landed == {0, 1}, "both vehicles landed and disarmed by themselves"
        # offboard loss (COM_OF_LOSS_T 1 s simulated = 0.5 s wall at 2x) then hold: heartbeats are 1 Hz
        assert first_hold and all(t < 0.5 + 1.0 + 0.3 for t in first_hold.values()), first_hold
        # the log up to the kill is readable
        (run,) = list(logs.iterdir())
        mlog = mavutil.mavlink_connection(str(run / "flight.tlog"))
        n = 0
        try:
            while mlog.recv_match() is not None:
                n += 1
        finally:
            mlog.close()
        assert n > 100
        lines = (run / "iterations.jsonl").read_text().splitlines()
        assert json.loads(lines[0])["kind"] == "start"  # no final record: the process was killed
        assert len(lines) > 1 and all(json.loads(line)["iteration"] == k for k, line in enumerate(lines[1:]))
    finally:
        for c in clients:
            c.close()
        for p in (gcs, sim):
            if p is not None:
                if p.poll() is None:
                    p.kill()
                p.communicate(timeout=10)  # drains and closes the pipes
