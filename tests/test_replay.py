"""`mbc-gcs replay` and `mbc-gcs logs` on a real dry-run log (4 simulated vehicles over UDP)."""

from __future__ import annotations

import asyncio
import json
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import MISSIONS, ROOT

from mbc_gcs.engine import NUMERICS
from mbc_gcs.replay import load_log, log_metrics, rebroadcast, refly, scan_tlog, verify

ITERATIONS = 40


@pytest.fixture(scope="module")
def flown(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One dry-run log, flown once for the module (copy it before changing it)."""
    from mbc_gcs.flight import FlightOptions, fly
    from mbc_gcs.mission import load_mission

    tmp = tmp_path_factory.mktemp("flown")
    raw = yaml.safe_load((MISSIONS / "4agents.yaml").read_text())
    raw["controller"]["iterations"] = ITERATIONS
    (tmp / "m.yaml").write_text(yaml.safe_dump(raw))
    _, run = asyncio.run(fly(load_mission(tmp / "m.yaml"), FlightOptions(dry_run=True, speedup=25, logs=tmp / "logs")))
    return run


def _copy(run: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "logs" / run.name
    shutil.copytree(run, dst)
    return dst


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "mbc_gcs", *args], capture_output=True, text=True, cwd=ROOT, timeout=120)


def test_replay_reproduces_the_summary_metrics_exactly(flown: Path) -> None:
    summary = json.loads((flown / "summary.json").read_text())
    log = load_log(flown)
    assert log.complete and log.problems == []
    metrics = log_metrics(log)
    assert metrics is not None
    assert metrics["iterations"] == summary["iterations"] == ITERATIONS
    for key, value in metrics.items():
        assert summary[key] == value, key  # exactly: the same computation on the same numbers
    proc = _cli("replay", str(flown), "--json", "--no-plots")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["metrics"] == metrics


def test_the_report_writes_plots_and_a_summary_screen(flown: Path, tmp_path: Path) -> None:
    proc = _cli("replay", str(flown), "--out", str(tmp_path / "rep"))
    assert proc.returncode == 0, proc.stderr
    for name in ("trajectories.png", "j.png", "separation_tracking.png", "report.json"):
        assert (tmp_path / "rep" / name).stat().st_size > 1000 or name == "report.json"
    assert "complete" in proc.stdout and "identical to summary.json" in proc.stdout and "J final / J_opt" in proc.stdout
    # why the flight converged later than its plan, in numbers the log holds
    assert "plan vs flight" in proc.stdout and "start height" in proc.stdout and "climb rate" in proc.stdout
    pvf = json.loads((tmp_path / "rep" / "report.json").read_text())["plan_vs_flight"]
    assert pvf["start_height_m"]["flight"] > 2.0 and pvf["start_height_m"]["plan"] == 0.0  # after take-off vs the ground
    # the plan climbs at most at PX4's MPC_Z_VEL_MAX_UP (3 m/s), and the vehicles no faster
    assert 0.5 < pvf["climb_rate_m_s"]["flight_median"] <= pvf["climb_rate_m_s"]["plan_max"] + 0.05
    assert pvf["climb_rate_m_s"]["plan_max"] == 3.0
    # the tlog counts as a table: a row per system id, who it is
    assert "ground station" in proc.stdout and "vehicle 4" in proc.stdout and "{" not in proc.stdout
    rep = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert [v["id"] for v in rep["vehicles"]] == [1, 2, 3, 4]
    assert all(v["final_state"] == "landed" for v in rep["vehicles"])
    assert len(rep["separation_m"]) == ITERATIONS and min(rep["separation_m"]) >= 5.0
    modes = {(e["vehicle"], e.get("mode")) for e in rep["tlog_events"] if e["event"] == "mode"}
    assert {(v, "OFFBOARD") for v in (1, 2, 3, 4)} <= modes and {(v, "LAND") for v in (1, 2, 3, 4)} <= modes


def test_verify_passes_on_the_log_and_fails_on_one_altered_setpoint(flown: Path, tmp_path: Path) -> None:
    ok, msg = verify(load_log(flown))
    assert ok, msg
    assert _cli("replay", str(flown), "--verify").returncode == 0
    bad = _copy(flown, tmp_path)
    lines = (bad / "iterations.jsonl").read_text().splitlines()
    recs = [json.loads(line) for line in lines]
    k = next(i for i, r in enumerate(recs) if r.get("iteration") == 17)
    recs[k]["commanded_enu"][2][0] += 1e-9  # vehicle 3, a nanometre
    (bad / "iterations.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    ok, msg = verify(load_log(bad))
    assert not ok and msg.startswith("iteration 17, vehicle 3:")
    proc = _cli("replay", str(bad), "--verify")
    assert proc.returncode == 1 and "iteration 17, vehicle 3" in proc.stdout
    assert "numerics" not in msg  # flown with this engine's numerics: the difference is the log's
    # a log from before the numerics were recorded (numerics 1): the failure says why it may differ
    start = next(i for i, r in enumerate(recs) if r.get("kind") == "start")
    assert recs[start].pop("numerics") == NUMERICS
    (bad / "iterations.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    ok, msg = verify(load_log(bad))
    assert not ok and f"flown with engine numerics 1 and this is {NUMERICS}" in msg


def test_pymavlink_reads_the_tlog_every_vehicle(flown: Path) -> None:
    from pymavlink import mavutil

    tlog = flown / "flight.tlog"
    mlog = mavutil.mavlink_connection(str(tlog))
    seen: set[int] = set()
    try:
        while (m := mlog.recv_match(type="HEARTBEAT")) is not None:
            seen.add(m.get_srcSystem())
    finally:
        mlog.close()
    assert seen == {1, 2, 3, 4, 255}
    tool = Path(sys.executable).parent / "mavlogdump.py"
    if not tool.exists():
        tool = Path(shutil.which("mavlogdump.py") or "mavlogdump.py")
    proc = subprocess.run([sys.executable, str(tool), "--types", "HEARTBEAT", "--show-source", str(tlog)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-500:]
    assert all(f"srcSystem={s} " in proc.stdout for s in (1, 2, 3, 4, 255))
    # and our own scanner agrees with pymavlink on the count
    scan = scan_tlog(tlog)
    assert scan["bad_frames"] == 0 and set(scan["packets_by_sysid"]) == {1, 2, 3, 4, 255}


def test_a_truncated_and_corrupted_log_reports_what_is_there(flown: Path, tmp_path: Path) -> None:
    cut = _copy(flown, tmp_path)
    (cut / "summary.json").unlink()
    data = (cut / "iterations.jsonl").read_bytes()
    lines = data.split(b"\n")
    # keep the start record and 25 iterations, then half of the next line (a crash mid-write)
    kept = b"\n".join(lines[:26]) + b"\n" + lines[26][: len(lines[26]) // 2]
    (cut / "iterations.jsonl").write_bytes(kept)
    tl = (cut / "flight.tlog").read_bytes()
    (cut / "flight.tlog").write_bytes(tl[: len(tl) * 2 // 3 + 5] + b"\x00\xfd garbage \xff" * 50)
    log = load_log(cut)
    assert len(log.records) == 25 and not log.complete
    assert "ends at iteration 24" in log.end_text()
    assert any("last line is cut short" in p for p in log.problems)
    proc = _cli("replay", str(cut))
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stdout + proc.stderr
    assert "cut short: ends at iteration 24" in proc.stdout and "no summary.json" in proc.stdout
    assert "J final / J_opt" in proc.stdout  # the metrics of what is there
    assert _cli("replay", str(cut), "--verify").returncode == 0  # the 25 iterations there re-run identically
    # a line of garbage in the middle is skipped with a note; a folder that is no log is a clear error
    lines = (cut / "iterations.jsonl").read_bytes().split(b"\n")
    (cut / "iterations.jsonl").write_bytes(b"\n".join(lines[:10] + [b"{not json"] + lines[10:]))
    log = load_log(cut)
    assert len(log.records) == 25 and any("line 11 is not a JSON record; skipped" in p for p in log.problems)
    proc = _cli("replay", str(tmp_path))
    assert proc.returncode == 2 and "not a flight log" in proc.stderr and "Traceback" not in proc.stderr


def test_records_with_wrong_fields_are_skipped_and_a_bad_final_record_ignored(flown: Path, tmp_path: Path) -> None:
    cut = _copy(flown, tmp_path)
    recs = [json.loads(line) for line in (cut / "iterations.jsonl").read_text().splitlines()]
    its = [k for k, r in enumerate(recs) if r.get("kind", "iteration") == "iteration"]
    recs[its[3]]["j"] = [1.0, 2.0]  # a list where a number belongs
    recs[its[4]]["j_alt"] = None
    fin = next(k for k, r in enumerate(recs) if r.get("kind") == "final")
    recs[fin]["measured_enu"] = [[1.0, 2.0]] * 4  # positions with two coordinates
    (cut / "iterations.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    log = load_log(cut)
    assert len(log.records) == len(its) - 2 and log.final is None
    assert any(f"line {its[3] + 1} is not a valid iteration record" in p for p in log.problems)
    assert any("not a valid final record; ignored" in p for p in log.problems)
    proc = _cli("replay", str(cut), "--no-plots")
    assert proc.returncode == 0 and "Traceback" not in proc.stdout + proc.stderr


def test_replay_writes_trajectories_csv_from_iterations_jsonl(flown: Path, tmp_path: Path) -> None:
    import csv

    proc = _cli("replay", str(flown), "--out", str(tmp_path / "rep"), "--no-plots")
    assert proc.returncode == 0, proc.stderr
    with (tmp_path / "rep" / "trajectories.csv").open() as f:
        rows = list(csv.DictReader(f))
    records = [json.loads(line) for line in (flown / "iterations.jsonl").read_text().splitlines()]
    its = [r for r in records if r.get("kind", "iteration") == "iteration"]
    final = next(r for r in records if r.get("kind") == "final")
    assert len(rows) == 4 * (len(its) + 1)
    summary = json.loads((flown / "summary.json").read_text())
    for r in rows:
        k, i = int(r["step"]), int(r["id"]) - 1
        pos = [float(r[c]) for c in ("x_m", "y_m", "z_m")]
        if r["phase"] == "final":
            assert k == len(its) and pos == pytest.approx(final["measured_enu"][i], abs=1e-4) and r["target_x_m"] == ""
            assert float(r["j_ratio"]) == pytest.approx(summary["j_ratio"], rel=1e-12)
            continue
        rec = its[k]
        assert int(r["iteration"]) == rec["iteration"] and float(r["t_s"]) == pytest.approx(rec["t"], abs=1e-3)
        assert pos == pytest.approx(rec["measured_enu"][i], abs=1e-4)
        assert [float(r[c]) for c in ("target_x_m", "target_y_m", "target_z_m")] == pytest.approx(rec["commanded_enu"][i], abs=1e-4)
        assert float(r["j_m2"]) == rec["j"] + rec["j_alt"] and r["active"] == "1"


def test_replay_figures_have_labelled_axes_and_a_legend_per_vehicle(flown: Path) -> None:
    from test_research import assert_readable

    from mbc_gcs.replay import build_report, report_figures
    from mbc_gcs.style import plt

    log = load_log(flown)
    figs = report_figures(log, build_report(log, scan_tlog(flown / "flight.tlog")))
    assert [n for n, _ in figs] == ["trajectories.png", "j.png", "separation_tracking.png"]
    for name, fig in figs:
        assert_readable(fig, name)
        texts = {t.get_text() for ax in fig.axes if ax.get_legend() for t in ax.get_legend().get_texts()}
        if name != "j.png":
            assert {f"vehicle {v}" for v in (1, 2, 3, 4)} <= texts, name
        plt().close(fig)
    top = figs[0][1].axes[0]
    kinds = {a.get_gid() for a in top.patches}
    assert {"domain", "geofence"} <= kinds  # the field outline and the fence in the replay's top view


def test_logs_prints_full_run_names_and_durations_with_units(flown: Path, tmp_path: Path) -> None:
    import os

    run = _copy(flown, tmp_path)
    long = tmp_path / "logs" / (run.name + "-with-a-long-name-that-a-narrow-terminal-would-cut")
    run.rename(long)
    proc = subprocess.run([sys.executable, "-m", "mbc_gcs", "logs", str(tmp_path / "logs")], capture_output=True, text=True,
                          cwd=ROOT, timeout=60, env={**os.environ, "COLUMNS": "70"})
    assert proc.returncode == 0, proc.stderr
    assert long.name in proc.stdout  # whole, on one line: it can be copied into `replay`
    assert " s " in proc.stdout or " s\n" in proc.stdout or "min" in proc.stdout


def test_logs_lists_the_runs(flown: Path, tmp_path: Path) -> None:
    done = _copy(flown, tmp_path)
    crashed = tmp_path / "logs" / "20990101T000000Z-crashed"
    shutil.copytree(flown, crashed)
    (crashed / "summary.json").unlink()
    proc = _cli("logs", str(tmp_path / "logs"), "--json")
    assert proc.returncode == 0, proc.stderr
    rows = {r["run"]: r for r in json.loads(proc.stdout)}
    assert rows[done.name]["agents"] == 4 and rows[done.name]["iterations"] == ITERATIONS
    assert rows[done.name]["outcome"].startswith("completed, land done")
    assert rows[crashed.name]["outcome"] == "incomplete (no summary.json)" and rows[crashed.name]["iterations"] == ITERATIONS
    assert _cli("logs", str(tmp_path / "nowhere")).returncode == 2


async def test_rebroadcast_to_another_ground_station_every_vehicle(flown: Path) -> None:
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    rx.bind(("127.0.0.1", 0))
    rx.setblocking(False)
    port = rx.getsockname()[1]
    mav = mavlink.MAVLink(None)
    mav.robust_parsing = True
    got: list[tuple[int, str]] = []
    loop = asyncio.get_running_loop()
    done = asyncio.Event()

    def readable() -> None:
        while True:
            try:
                data = rx.recv(65536)
            except BlockingIOError:
                return
            for m in mav.parse_buffer(data) or []:
                got.append((m.get_srcSystem(), m.get_type()))

    loop.add_reader(rx.fileno(), readable)
    try:
        n = await rebroadcast(flown / "flight.tlog", f"udpout://127.0.0.1:{port}", speed=20.0, start_s=1.0, end_s=3.0)
        await asyncio.sleep(0.2)
        done.set()
    finally:
        loop.remove_reader(rx.fileno())
        rx.close()
    assert n > 1000 and len(got) >= 0.95 * n
    assert {s for s, k in got if k == "HEARTBEAT"} == {1, 2, 3, 4}
    assert 255 not in {s for s, _ in got}  # the vehicles' side only, unless --all


def test_refly_with_the_same_model_reproduces_the_trajectories(flown: Path, tmp_path: Path) -> None:
    res = refly(load_log(flown))
    assert [v["id"] for v in res["vehicles"]] == [1, 2, 3, 4]
    for v in res["vehicles"]:
        # the tlog's wall-clock stamps map the set-points onto the vehicles' clocks; at 25x a few
        # ms of event-loop delay is a fraction of a mission second: 0.4-0.95 m RMS in repeated runs,
        # idle and loaded (a straight-line clock fit gave 3.3 m on a loaded machine)
        assert v["setpoints"] > 200 and v["rms_m"] < 2.5, v
    proc = _cli("replay", str(flown), "--refly", "--out", str(tmp_path))
    assert proc.returncode == 0 and (tmp_path / "refly.json").exists()
    # a slower vehicle cannot follow the same set-points: the comparison shows it
    slow = refly(load_log(flown), model={"max_speed_xy_m_s": 2.0, "max_speed_up_m_s": 1.0})
    assert all(s["rms_m"] > 3 * v["rms_m"] + 1.0 for s, v in zip(slow["vehicles"], res["vehicles"]))
    proc = _cli("replay", str(flown), "--refly", "--model", "no_such=1")
    assert proc.returncode == 2 and "unknown model parameter" in proc.stderr


@pytest.mark.parametrize("bad", [{"horizontal_m_s": 12.0, "up_m_s": float("nan"), "down_m_s": 1.5},
                                 {"horizontal_m_s": 12.0, "up_m_s": -3.0, "down_m_s": 1.5},
                                 {"horizontal_m_s": True, "up_m_s": 3.0, "down_m_s": 1.5},
                                 {"up_m_s": 3.0}, "fast", [1, 2, 3]])
def test_a_garbage_speed_limits_record_is_reported_and_the_mission_s_are_used(flown: Path, tmp_path: Path, bad: object) -> None:
    from mbc_gcs.limits import speed_limits

    good = load_log(flown)
    assert good.start is not None and speed_limits(good.mission)[1]["up_m_s"] == "mission"  # the flight's, applied
    dst = tmp_path / "log"
    shutil.copytree(flown, dst)
    lines = (dst / "iterations.jsonl").read_text().splitlines()
    k = next(i for i, line in enumerate(lines) if json.loads(line).get("kind") == "start")
    lines[k] = json.dumps({**json.loads(lines[k]), "speed_limits": bad})
    (dst / "iterations.jsonl").write_text("\n".join(lines) + "\n")
    log = load_log(dst)
    assert any("speed_limits are not three positive numbers" in p for p in log.problems), log.problems
    assert speed_limits(log.mission)[1]["up_m_s"] == "px4 default"  # the mission file's own, untouched


def test_a_log_from_before_the_lookahead_verifies_with_each_step_flown(flown: Path, tmp_path: Path) -> None:
    """A log whose start record does not name the lookahead was flown before it existed: verify
    re-runs it with each iteration's step (the commands such a flight gave for these measured
    positions), and the same commands under a start record that names it do not verify."""
    from mbc_gcs.engine import Engine

    old = _copy(flown, tmp_path)
    log = load_log(old)
    assert log.start is not None and log.start["lookahead"] == {"iterations": 60, "every": 5}
    recs = [json.loads(line) for line in (old / "iterations.jsonl").read_text().splitlines()]
    assert log.mission is not None
    eng = Engine(log.mission, seed=log.start["seed"], iterations=log.start["iterations"], lookahead=False)
    for r in recs:
        if r.get("kind") == "start":
            del r["lookahead"]
        elif "iteration" in r and "measured_enu" in r:
            active = np.array([aid in set(r["active"]) for aid in log.ids])
            r["commanded_enu"] = eng.step(np.array(r["measured_enu"]), active).targets.tolist()
    (old / "iterations.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    ok, msg = verify(load_log(old))
    assert ok, msg
    start = next(r for r in recs if r.get("kind") == "start")
    start["lookahead"] = {"iterations": 60, "every": 5}
    (old / "iterations.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    ok, msg = verify(load_log(old))
    assert not ok
