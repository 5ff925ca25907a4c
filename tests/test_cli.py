"""The command line as a user runs it: exit codes, messages, files written."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from conftest import MISSIONS, ROOT, thesis_raw

from mbc_gcs.cli import main

REQUIRED_KEYS = {
    "mission", "variant", "dimension", "agents", "iterations", "seed", "j_final", "j_opt", "j_ratio",
    "converged_iteration_5pct", "converged_iteration_2pct", "converged_iteration_1pct", "lloyd_converged_iteration_5pct",
    "mean_path_m", "path_lower_bound_m", "path_ratio", "wall_s", "per_iteration_ms",
    "min_separation_m", "separation_violations", "obstacle_violations", "geofence_violations",
}


def run_cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "mbc_gcs", *args], capture_output=True, text=True,
                          cwd=cwd or ROOT, timeout=300)


def small_mission(tmp_path: Path, **controller: object) -> Path:
    raw = thesis_raw(4, iterations=60, **controller)
    p = tmp_path / "small.yaml"
    p.write_text(yaml.safe_dump(raw))
    return p


def test_plan_writes_summary_and_plots(tmp_path: Path) -> None:
    out = tmp_path / "out"
    proc = run_cli("plan", str(small_mission(tmp_path)), "--out", str(out), "--seed", "3")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert REQUIRED_KEYS <= summary.keys()
    assert summary["seed"] == 3 and summary["agents"] == 4 and summary["iterations"] == 60
    assert summary["separation_violations"] == 0
    for png in ("convergence.png", "trajectories.png", "topview.png", "paths.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "J final / J_opt" in proc.stdout
    assert "Traceback" not in proc.stderr


def test_plan_json_and_seed_reproducible(tmp_path: Path) -> None:
    m = small_mission(tmp_path)
    a = run_cli("plan", str(m), "--out", str(tmp_path / "a"), "--json", "--no-plots", "--no-reference")
    b = run_cli("plan", str(m), "--out", str(tmp_path / "b"), "--json", "--no-plots", "--no-reference")
    assert a.returncode == b.returncode == 0
    ja, jb = json.loads(a.stdout), json.loads(b.stdout)
    for key in ("j_final", "mean_path_m", "converged_iteration_5pct"):
        assert ja[key] == jb[key]


def test_invalid_mission_exits_2_with_one_line_per_problem(tmp_path: Path) -> None:
    raw = thesis_raw(4)
    raw["controller"]["K"] = 0
    raw["agents"] = [{"id": 1, "start": [1, 2]}]
    p = tmp_path / "bad.yaml"
    p.write_text(yaml.safe_dump(raw))
    out = tmp_path / "never"
    proc = run_cli("plan", str(p), "--out", str(out))
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert any("agents[0].start: expected 3 numbers, got 2" in line for line in lines)
    assert any("controller.K" in line for line in lines)
    assert not out.exists(), "nothing is run for an invalid mission"


@pytest.mark.parametrize(
    "args,code",
    [
        (["validate", str(MISSIONS / "9agents.yaml")], 0),
        (["validate", "does-not-exist.yaml"], 2),
        (["plan"], 2),
        (["frobnicate"], 2),
        ([], 2),
        (["plan", "does-not-exist.yaml"], 2),
    ],
)
def test_exit_codes(args: list[str], code: int, capsys: pytest.CaptureFixture[str]) -> None:
    try:
        rc = main(args)
    except SystemExit as e:  # argparse
        rc = int(e.code or 0)
    assert rc == code


def test_validate_reports_every_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("fileversion: 1\n")
    rc = main(["validate", str(MISSIONS / "4agents.yaml"), str(bad)])
    err = capsys.readouterr()
    assert rc == 2
    assert "4agents.yaml: ok" in err.out
    assert "domain: required field is missing" in err.err
    assert "agents: required field is missing" in err.err
    assert "broadcast mode" not in err.out


def test_validate_says_broadcast_mode_and_refuses_what_it_cannot_fly(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import yaml

    raw = yaml.safe_load((MISSIONS / "4agents.yaml").read_text())
    raw["controller"]["mode"] = "broadcast"
    (tmp_path / "b.yaml").write_text(yaml.safe_dump(raw))
    raw["controller"]["variant"] = "bc"
    (tmp_path / "bc.yaml").write_text(yaml.safe_dump(raw))
    assert main(["validate", str(tmp_path / "b.yaml")]) == 0
    assert "seed 1, flown in broadcast mode" in capsys.readouterr().out
    assert main(["validate", str(tmp_path / "bc.yaml")]) == 2
    assert "controller.mode: broadcast needs variant mbc or pbc" in capsys.readouterr().err


def test_schema_prints_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["schema"]) == 0
    schema = json.loads(capsys.readouterr().out)
    assert schema["title"].startswith("mbc-gcs mission")


def test_help_reads_well() -> None:
    proc = run_cli("--help")
    assert proc.returncode == 0
    for cmd in ("plan", "validate", "schema", "compare"):
        assert cmd in proc.stdout
    proc = run_cli("plan", "--help")
    assert "--out" in proc.stdout and "--seed" in proc.stdout


def test_fly_without_vehicles_says_what_it_tried_and_what_to_check(tmp_path: Path) -> None:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # free once closed: nothing answers there
    raw = yaml.safe_load((MISSIONS / "4agents.yaml").read_text())
    raw["agents"]["base_port"] = port
    raw["agents"]["count"] = 1
    m = tmp_path / "m.yaml"
    m.write_text(yaml.safe_dump(raw))
    p = run_cli("fly", str(m), "--no-tui", "--preflight-timeout", "2", "--logs", str(tmp_path / "logs"))
    assert p.returncode == 1 and "Traceback" not in p.stderr
    assert f"link udp://127.0.0.1:{port}: sends to UDP 127.0.0.1:{port} from local port" in p.stderr
    assert "vehicle 1: waiting for heartbeat (0 s)" in p.stderr
    assert "error: preflight checks failed after 2 s:" in p.stderr
    assert (f"error: vehicle 1: no heartbeat (link udp://127.0.0.1:{port}: sends to UDP 127.0.0.1:{port}" in p.stderr
            and "heard from vehicles none). Check that the vehicle is on and its system id is 1" in p.stderr)
    (run,) = list((tmp_path / "logs").iterdir())
    summary = json.loads((run / "summary.json").read_text())  # a log has a summary whatever the end
    assert summary["aborted"].startswith("preflight checks failed") and summary["iterations"] == 0
