"""`mbc-gcs fly --dry-run`: the thesis mission for 4 agents against simulated vehicles over UDP."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import yaml
from conftest import MISSIONS, ROOT
from pymavlink import mavutil


def test_dry_run_four_agents_full_mission(tmp_path: Path) -> None:
    # 300 of the mission's 500 iterations (the 4-agent team is within 1 % long before; a dry run
    # costs a core for 0.13 s per iteration here, and the suite has a time budget)
    logs = tmp_path / "logs"
    proc = subprocess.run(
        [sys.executable, "-m", "mbc_gcs", "fly", "--dry-run", str(MISSIONS / "4agents.yaml"), "--no-tui", "--speedup", "25",
         "--iterations", "300", "--logs", str(logs)],
        capture_output=True, text=True, cwd=ROOT, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    (run,) = list(logs.iterdir())
    summary = json.loads((run / "summary.json").read_text())
    assert summary["landed_all"] is True
    # J_opt polishes the flown end too, so no flight reports beating the optimum
    assert 1.0 - 1e-9 <= summary["j_ratio"] <= 1.02
    assert summary["separation_violations"] == 0 and summary["geofence_violations"] == 0 and summary["obstacle_violations"] == 0
    assert summary["iterations"] == 300 and summary["source"] == "telemetry"
    # central mode: the radio carries every vehicle's set-points (4 x 10 per iteration), heartbeats on each link
    assert summary["mode"] == "central" and "broadcast" not in summary
    per = summary["downlink_bytes_by_message"]
    assert per["set_position_target_local_ned"] >= 4 * 10 * 50 and per["heartbeat"] >= 4 * 21 * 0.9
    assert summary["downlink_bytes_per_iteration"] >= sum(per.values()) * 0.9
    # the log: iterations.jsonl: a start record, a line per iteration, the final positions; the
    # mission copy, a tlog pymavlink reads
    recs = [json.loads(line) for line in (run / "iterations.jsonl").read_text().splitlines()]
    assert [r.get("kind", "iteration") for r in recs] == ["start"] + ["iteration"] * 300 + ["final"]
    assert recs[0]["seed"] == 1 and recs[0]["ids"] == [1, 2, 3, 4]
    rec = recs[-2]
    assert len(rec["measured_enu"]) == 4 and len(rec["commanded_enu"]) == 4 and len(recs[-1]["measured_enu"]) == 4
    assert yaml.safe_load((run / "mission.yaml").read_text())["name"] == "4agents"
    mlog = mavutil.mavlink_connection(str(run / "flight.tlog"))
    sysids: set[int] = set()
    sent = 0
    try:
        while (m := mlog.recv_match()) is not None:
            sysids.add(m.get_srcSystem())
            sent += m.get_srcSystem() == 255 and m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    finally:
        mlog.close()
    assert {1, 2, 3, 4, 255} <= sysids
    assert sent > 1000


def test_fly_bad_mission_exits_2_before_anything(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("fileversion: 1\nagents: 3\n")
    proc = subprocess.run([sys.executable, "-m", "mbc_gcs", "fly", "--dry-run", str(bad), "--logs", str(tmp_path / "logs")],
                          capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and "domain: required field is missing" in proc.stderr
    assert not (tmp_path / "logs").exists()


def test_ctrl_c_lands_everyone_and_closes_the_log(tmp_path: Path) -> None:
    import signal
    import time

    logs = tmp_path / "logs"
    proc = subprocess.Popen(
        [sys.executable, "-m", "mbc_gcs", "fly", "--dry-run", str(MISSIONS / "4agents.yaml"), "--no-tui", "--speedup", "25",
         "--logs", str(logs)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
    )
    try:
        deadline = time.time() + 120
        assert proc.stderr is not None
        for line in proc.stderr:
            if line.startswith("iteration") or time.time() > deadline:
                break
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert "Traceback" not in err
    (run,) = list(logs.iterdir())
    summary = json.loads((run / "summary.json").read_text())
    assert summary["stopped_by"] == "SIGINT"
    assert summary["landed_all"] is True
    assert summary["iterations"] < 500
    assert any(e["event"] == "operator_stop" for e in summary["events"])


def _short_mission(tmp_path: Path, autopilot: str = "px4", end_action: str = "land") -> Path:
    raw = yaml.safe_load((MISSIONS / "4agents.yaml").read_text())
    raw["agents"]["autopilot"] = autopilot
    raw["controller"]["iterations"] = 100
    raw["end_action"] = end_action
    p = tmp_path / "m.yaml"
    p.write_text(yaml.safe_dump(raw))
    return p


async def test_ardupilot_dry_run(tmp_path: Path) -> None:
    from mbc_gcs.flight import FlightOptions, fly
    from mbc_gcs.mission import load_mission

    m = load_mission(_short_mission(tmp_path, "ardupilot"))
    summary, run = await fly(m, FlightOptions(dry_run=True, speedup=25, logs=tmp_path / "logs"))
    assert summary["landed_all"] and summary["j_ratio"] < 1.05
    assert summary["separation_violations"] == summary["geofence_violations"] == 0


async def test_a_dropped_link_leaves_the_set_and_the_others_finish(tmp_path: Path) -> None:
    from mbc_gcs.flight import FlightOptions, fly
    from mbc_gcs.mission import load_mission
    from sim.server import Faults

    m = load_mission(_short_mission(tmp_path))
    opts = FlightOptions(dry_run=True, speedup=25, logs=tmp_path / "logs", sim_faults={1: Faults(link_drop_at=60.0)})
    summary, run = await fly(m, opts)
    assert summary["lost"] == [2]
    assert summary["landed_all"]  # every reachable vehicle landed
    lost = [e for e in summary["events"] if e["event"] == "vehicle_lost"]
    assert lost and lost[0]["vehicle"] == 2
    last = [json.loads(line) for line in (run / "iterations.jsonl").read_text().splitlines()][-2]
    assert last["active"] == [1, 3, 4]  # not re-added


async def test_twenty_percent_packet_loss_both_ways_the_mission_completes(tmp_path: Path) -> None:
    from mbc_gcs.flight import FlightOptions, fly
    from mbc_gcs.mission import load_mission
    from sim.server import Faults

    m = load_mission(_short_mission(tmp_path))
    opts = FlightOptions(dry_run=True, speedup=25, logs=tmp_path / "logs", sim_faults={i: Faults(packet_loss=0.2) for i in range(4)})
    summary, _ = await fly(m, opts)
    assert summary["landed_all"] and summary["lost"] == []
    assert summary["iterations"] == 100
    assert summary["separation_violations"] == summary["geofence_violations"] == summary["obstacle_violations"] == 0


async def test_mavsdk_backend_dry_run_full_mission(tmp_path: Path) -> None:
    """The same checks as the pymavlink 4-agent run, flown through MAVSDK-Python 4 (200 iterations:
    the 4-agent mission is within 1 % of J_opt long before; the suite's time goes to the 500 of the
    pymavlink run)."""
    from mbc_gcs.flight import FlightOptions, fly
    from mbc_gcs.mission import load_mission
    from mbc_gcs.replay import load_log, verify

    raw = yaml.safe_load((MISSIONS / "4agents.yaml").read_text())
    raw["agents"]["backend"] = "mavsdk"
    raw["controller"]["iterations"] = 200
    p = tmp_path / "m.yaml"
    p.write_text(yaml.safe_dump(raw))
    seen: list[dict] = []
    summary, run = await fly(load_mission(p), FlightOptions(dry_run=True, speedup=25, logs=tmp_path / "logs",
                                                            monitor=seen.append))
    assert summary["landed_all"] is True and summary["end_action_done"] is True
    assert summary["j_ratio"] <= 1.02
    assert summary["separation_violations"] == 0 and summary["geofence_violations"] == 0 and summary["obstacle_violations"] == 0
    assert summary["iterations"] == 200 and summary["lost"] == [] and summary["failsafe"] == []
    # the dashboard's rows name the backend
    assert seen and {r["backend"] for r in seen[-1]["vehicles"]} == {"mavsdk"}
    # the speed limits were read through MAVSDK's param plugin
    assert all(src.startswith("vehicle ") for src in summary["speed_limits"]["source"].values()), summary["speed_limits"]
    # the relay kept the tlog complete: MAVSDK's set-points and the vehicles' telemetry are in it
    mlog = mavutil.mavlink_connection(str(run / "flight.tlog"))
    kinds: set[tuple[int, str]] = set()
    try:
        while (m := mlog.recv_match(type=["HEARTBEAT", "SET_POSITION_TARGET_LOCAL_NED"])) is not None:
            kinds.add((m.get_srcSystem(), m.get_type()))
    finally:
        mlog.close()
    assert {(s, "HEARTBEAT") for s in (1, 2, 3, 4)} <= kinds and (245, "SET_POSITION_TARGET_LOCAL_NED") in kinds
    ok, msg = verify(load_log(run))
    assert ok, msg
