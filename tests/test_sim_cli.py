"""`python -m sim` and `mbc-gcs sim` as a user runs them."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from conftest import MISSIONS, ROOT

from sim.cli import homes_from_mission


def run(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=ROOT, timeout=timeout)


def test_python_m_sim_prints_ports_and_stops() -> None:
    p = run("-m", "sim", "--count", "3", "--layout", "udp-server", "--base-port", "0", "--duration", "2", "--speedup", "4")
    assert p.returncode == 0, p.stderr
    lines = [line for line in p.stdout.splitlines() if line.startswith("vehicle")]
    assert len(lines) == 3 and all("udp://127.0.0.1:" in line for line in lines)
    assert "simulator stopped" in p.stdout


def test_mbc_gcs_sim_ardupilot_tcp_from_a_mission() -> None:
    p = run("-m", "mbc_gcs", "sim", "--mission", str(MISSIONS / "4agents.yaml"), "--autopilot", "ardupilot",
            "--layout", "ardupilot", "--base-port", "0", "--duration", "1", "--speedup", "4")
    assert p.returncode == 0, p.stderr
    assert p.stdout.count("tcp://127.0.0.1:") == 4


def test_bad_arguments_are_reported_without_a_traceback(tmp_path: Path) -> None:
    key = tmp_path / "key"
    key.write_bytes(b"short")
    for args in (["--signing-key", str(key)], ["--signing-key", str(tmp_path / "none")], ["--mission", str(tmp_path / "none.yaml")],
                 ["--speedup", "0", "--count", "1"]):
        p = run("-m", "sim", *args)
        assert p.returncode != 0
        assert "Traceback" not in p.stderr
        assert "error:" in p.stderr


def test_homes_from_a_mission_follow_the_enu_starts() -> None:
    homes = homes_from_mission(str(MISSIONS / "9agents.yaml"))
    assert [h[0] for h in homes] == list(range(1, 10))
    lat0, lon0 = 47.397742, 8.545594
    # agent 3 starts 125 m east, 0 m north of the origin
    sid, ap, lat, lon, alt = homes[2]
    assert abs(lat - lat0) < 1e-9 and (lon - lon0) * 111_320 * 0.6764 == pytest.approx(125, abs=0.5)
    assert ap == "px4" and alt == 488.0


def test_more_vehicles_than_mavlink_ids_is_a_clear_error() -> None:
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "sim", "--count", "300", "--duration", "1"], capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0
    assert "system ids are 1-254" in proc.stderr and "Traceback" not in proc.stderr
