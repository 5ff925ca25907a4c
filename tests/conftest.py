"""Shared fixtures: small missions built in memory, and an isolated J_opt cache."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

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


def make_mission(raw: dict[str, Any]) -> Mission:
    return parse_mission(raw, source="<test>")


@pytest.fixture
def mission9() -> Mission:
    return make_mission(thesis_raw(9))
