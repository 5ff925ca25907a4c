"""Shared fixtures: small missions built in memory, and an isolated J_opt cache."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
import yaml

from mbc_gcs.mission import Mission, parse_mission

ROOT = Path(__file__).resolve().parent.parent
MISSIONS = ROOT / "missions"


def start_sim_process(count: int, *extra: str) -> tuple[subprocess.Popen[str], list[int]]:
    """``python -m sim`` in its own process (UDP server layout, ephemeral ports) and the ports it
    printed. The caller terminates it."""
    sim = subprocess.Popen([sys.executable, "-m", "sim", "--count", str(count), "--layout", "udp-server", "--base-port", "0", *extra],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    ports: list[int] = []
    assert sim.stdout is not None
    try:
        while len(ports) < count:
            line = sim.stdout.readline()
            assert line, f"the simulator stopped: {sim.stderr.read() if sim.stderr else ''}"
            if m := re.search(r"udp://127\.0\.0\.1:(\d+)", line):
                ports.append(int(m.group(1)))
    except BaseException:
        sim.kill()
        sim.wait()
        raise
    return sim, ports


class LineProc:
    """A command in a process group of its own whose output (stdout and stderr together) is read
    line by line as it comes (a full pipe would stall it); ``stop`` ends the whole group."""

    def __init__(self, args: list[str]) -> None:
        self.p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT,
                                  start_new_session=True)
        self.lines: list[str] = []
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            self.lines.append(line)

    def wait_for(self, pattern: str, timeout_s: float = 60.0) -> re.Match[str]:
        """The first line matching ``pattern``, waiting for it while the process runs."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            for line in list(self.lines):
                if m := re.search(pattern, line):
                    return m
            if self.p.poll() is not None and not self.reader.is_alive():
                break
            time.sleep(0.1)
        raise AssertionError(f"no {pattern!r} in: {''.join(self.lines[-20:])}")

    def wait(self, timeout_s: float) -> int:
        rc = self.p.wait(timeout_s)
        self.reader.join(10)
        return rc

    def stop(self) -> None:
        if self.p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.p.pid, signal.SIGTERM)
            try:
                self.p.wait(20)
            except subprocess.TimeoutExpired:
                os.killpg(self.p.pid, signal.SIGKILL)
                self.p.wait(10)
        with contextlib.suppress(ProcessLookupError):  # what the process group left behind (a worker's children)
            os.killpg(self.p.pid, signal.SIGKILL)
        self.reader.join(10)
        if self.p.stdout is not None:
            self.p.stdout.close()


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MBC_GCS_CACHE", str(tmp_path_factory.getbasetemp() / "cache"))


def thesis_raw(n: int = 9, **controller: Any) -> dict[str, Any]:
    """The thesis setup as raw mission data, with controller overrides."""
    ctrl = {"iterations": 120, "grid_m": 4.0}
    ctrl.update(controller)
    return {
        "fileversion": 1,
        "name": f"t{n}",
        "domain": {"min": [0, 0, 0], "max": [200, 200, 200]},
        "agents": {"count": n, "layout": {"kind": "grid", "x": [75, 125], "y": [0, 25], "z": 0}},
        "controller": ctrl,
        "altitude": {"policy": "target", "target_m": 200},
        "safety": {"geofence": {"min": [-10, -10, 0], "max": [210, 210, 205]}, "geofence_margin_m": 5},
    }


def pair_mission(tmp_path: Path, name: str, ports: list[int], domain: dict[str, Any], controller: dict[str, Any],
                 altitude: dict[str, Any]) -> Path:
    """A mission file for two vehicles of :func:`start_sim_process` (on ``ports``), 5 m apart."""
    raw = {
        "fileversion": 1, "name": name,
        "origin": {"lat_deg": 47.397742, "lon_deg": 8.545594, "alt_m": 488.0},
        "domain": domain,
        "agents": [{"id": 1, "start": [0, 0, 0], "url": f"udpout://127.0.0.1:{ports[0]}"},
                   {"id": 2, "start": [5, 0, 0], "url": f"udpout://127.0.0.1:{ports[1]}"}],
        "controller": controller,
        "altitude": altitude,
        "safety": {"min_separation_m": 3, "geofence_margin_m": 2},
    }
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


def make_mission(raw: dict[str, Any]) -> Mission:
    return parse_mission(raw, source="<test>")


@pytest.fixture
def mission9() -> Mission:
    return make_mission(thesis_raw(9))
