"""The live dashboard: rendering a status snapshot, and `mbc-gcs fly` on a terminal (a pty)."""

from __future__ import annotations

import os
import pty
import re
import subprocess
import sys
import time
from pathlib import Path

from conftest import MISSIONS, ROOT
from rich.console import Console

from mbc_gcs.dashboard import render

STATUS = {
    "mission": "demo", "phase": "mbc", "t": 42.0, "iteration": 12, "total": 500, "j": 1234.5, "j_ratio": 1.234,
    "min_separation_m": 17.3, "active": 2,
    "vehicles": [
        {"id": 1, "backend": "mavlink", "state": "offboard", "mode": "OFFBOARD", "armed": True, "active": True,
         "lagging": False, "pos_enu": [1.0, 2.0, 30.0], "target_enu": [1.5, 2.0, 31.0], "tracking_m": 0.4,
         "battery_pct": 88.0, "link_age_s": 0.05},
        {"id": 7, "backend": "mavsdk", "state": "failsafe", "mode": "RTL", "armed": True, "active": False,
         "lagging": True, "pos_enu": [9.0, 9.0, 20.0], "target_enu": None, "tracking_m": 6.2,
         "battery_pct": 9.0, "link_age_s": 2.5},
    ],
    "events": [{"t": 40.0, "event": "vehicle_failsafe", "vehicle": 7, "mode": "RTL"}],
}


def test_render_shows_every_column_and_vehicle() -> None:
    con = Console(record=True, width=200, color_system=None)
    con.print(render(STATUS))
    out = con.export_text()
    for text in ("demo", "iteration 12/500", "J/J_opt 1.234", "min separation 17.3 m", "backend", "state", "mode", "armed",
                 "position ENU", "target ENU", "tracking", "battery", "link age", "offboard", "OFFBOARD", "failsafe",
                 "mavsdk", "6.20 LAG", "9 %", "vehicle_failsafe  vehicle=7 mode=RTL"):
        assert text in out, text
    assert re.search(r"│\s*1 │ mavlink │ offboard", out)
    assert "broadcast mode" not in out
    con = Console(record=True, width=200, color_system=None)
    con.print(render({**STATUS, "mode": "broadcast"}))
    assert "mbc  broadcast mode  t 42.0 s" in con.export_text()


def test_render_shows_the_preflight_wait_and_rejected_frames() -> None:
    status = {"phase": "preflight", "wait_left_s": 87.0, "rejected_other": 1200,
              "vehicles": [{"id": 1, "state": "discovered", "waiting": "position estimate (LOCAL_POSITION_NED)", "rejected": 42},
                           {"id": 2, "state": "healthy", "rejected": 0}]}
    con = Console(record=True, width=220, color_system=None)
    con.print(render(status))
    out = con.export_text()
    assert "waiting for the vehicles, 87 s left" in out and "rejected from unknown senders: 1200" in out
    assert "discovered: waiting for position estimate" in out and "rejected" in out
    assert re.search(r"│\s*42\s*│", out)


def test_render_with_nothing_known_yet() -> None:
    con = Console(record=True, width=200, color_system=None)
    con.print(render({"vehicles": [{"id": 3, "state": "unknown"}]}))
    out = con.export_text()
    assert "unknown" in out and "-" in out


def test_fly_on_a_terminal_shows_the_dashboard(tmp_path: Path) -> None:
    master, slave = pty.openpty()
    env = dict(os.environ, COLUMNS="180", LINES="40", TERM="xterm")
    proc = subprocess.Popen(
        [sys.executable, "-m", "mbc_gcs", "fly", "--dry-run", str(MISSIONS / "4agents.yaml"), "--iterations", "15",
         "--logs", str(tmp_path / "logs")],
        stdin=slave, stdout=slave, stderr=slave, cwd=ROOT, env=env, close_fds=True,
    )
    os.close(slave)
    chunks: list[bytes] = []
    try:
        deadline = time.time() + 180
        while time.time() < deadline:
            try:
                data = os.read(master, 65536)
            except OSError:  # the child closed the terminal
                break
            if not data:
                break
            chunks.append(data)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        os.close(master)
    out = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", b"".join(chunks).decode(errors="replace"))
    assert proc.returncode == 0, out[-2000:]
    assert "Traceback" not in out
    for text in ("tracking", "link age", "J/J_opt", "iteration 15/15", "offboard", "landed_all: True"):
        assert text in out, text
    assert "iteration 15/15: J" not in out  # the plain progress lines are for --no-tui / pipes


def test_fly_into_a_pipe_prints_plain_lines(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "mbc_gcs", "fly", "--dry-run", str(MISSIONS / "4agents.yaml"), "--iterations", "15",
         "--logs", str(tmp_path / "logs")],
        capture_output=True, text=True, cwd=ROOT, timeout=180,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "iteration 15/15: J" in proc.stderr
    import re

    assert re.search(r"iteration 15/15: J [\d.]+ m\^2, J/J_opt \d+\.\d{4}, 4 vehicles", proc.stderr), proc.stderr[-600:]
    assert "┃" not in proc.stdout + proc.stderr and "\x1b[" not in proc.stdout
    assert "landed_all: True" in proc.stdout
