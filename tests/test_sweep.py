"""Studies and `mbc-gcs sweep`: the file format, runs on a local Dask cluster against `mbc-gcs plan`
of each run's mission, an external cluster (a `dask scheduler` and two `dask worker` processes on
127.0.0.1) that loses a worker mid-study, and dry runs two at a time."""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import re
import shutil
import signal
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml
from conftest import MISSIONS, ROOT, LineProc

from mbc_gcs.cli import main
from mbc_gcs.study import StudyError, load_study, parse_study

pytest.importorskip("distributed")
pytest.importorskip("pyarrow")

COMPARED = ("j_final", "j_opt", "j_ratio", "converged_iteration_5pct", "converged_iteration_2pct", "converged_iteration_1pct", "path_ratio", "mean_path_m",
            "min_separation_m", "separation_violations", "geofence_violations", "obstacle_violations", "safety_holds", "k_effective")
"""The metrics a sweep row must share with `mbc-gcs plan` (not the times)."""


def _study(tmp_path: Path, **fields: Any) -> Path:
    raw = {"fileversion": 1, "name": "t", "base": str(MISSIONS / "4agents.yaml"), "runs": "plan",
           "grid": {"controller.variant": ["mbc", "lloyd"], "controller.seed": {"range": [0, 3]}, "agents.count": [3, 4]},
           "set": {"controller.iterations": 200, "controller.grid_m": 4.0}}
    raw.update(fields)
    path = tmp_path / "study.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


# -- the file ------------------------------------------------------------------------------------
def test_a_study_expands_its_grid_in_file_order_with_ranges_linspaces_and_zips(tmp_path: Path) -> None:
    s = load_study(_study(tmp_path))
    assert len(s.runs) == 12 and s.axes == ["controller.variant", "controller.seed", "agents.count"]
    assert [r.values for r in s.runs[:3]] == [{"controller.variant": "mbc", "controller.seed": 0, "agents.count": 3},
                                             {"controller.variant": "mbc", "controller.seed": 0, "agents.count": 4},
                                             {"controller.variant": "mbc", "controller.seed": 1, "agents.count": 3}]
    r = s.runs[1]
    assert r.mission["controller"]["iterations"] == 200 and r.mission["agents"]["count"] == 4 and r.mission["controller"]["seed"] == 0
    assert len({x.key for x in s.runs}) == 12  # every run its own hash
    assert load_study(_study(tmp_path)).runs[5].key == s.runs[5].key  # and the same run the same hash
    z = load_study(_study(tmp_path, grid={"zip": {"agents.count": [3, 9], "agents.layout.x": [[80, 120], [60, 140]]},
                                          "controller.step_cap_m": {"linspace": [2, 5, 3]}}))
    assert [(r.values["agents.count"], r.values["agents.layout.x"], r.values["controller.step_cap_m"]) for r in z.runs] == [
        (3, [80, 120], 2.0), (3, [80, 120], 3.5), (3, [80, 120], 5.0), (9, [60, 140], 2.0), (9, [60, 140], 3.5), (9, [60, 140], 5.0)]


@pytest.mark.parametrize(("fields", "message"), [
    ({"grid": {"controller.variant": ["mbc", "nope"]}}, r"run 1 \(controller.variant = 'nope'\): controller.variant: Input should be"),
    ({"grid": {"controller.no_such_field": [1, 2]}}, r"controller.no_such_field: unknown field"),
    ({"grid": {"domain.min.x": [1]}}, r"domain.min: not a section, cannot set domain.min.x"),
    ({"grid": {"controller.seed": {"range": [3, 3]}}}, r"grid.controller.seed.range: .*range \[3, 3\] is empty"),
    ({"grid": {"controller.seed": []}}, r"grid.controller.seed: expected a non-empty list"),
    ({"grid": {"zip": {"agents.count": [3, 4], "controller.seed": [1]}}}, r"grid.zip: the lists change together"),
    ({"grid": {"sim.packet_loss": [0.1]}}, r"sim.packet_loss: simulator fields shape dry runs only"),
    ({"runs": "dry-run", "grid": {"sim.packet_loss": [0.1, 2.0]}}, r"grid.sim.packet_loss = 2.0: sim.packet_loss is the share"),
    ({"runs": "dry-run", "set": {"sim.weather": 1}}, r"set.sim.weather: unknown simulator field"),
    ({"set": {"controller.seed": 1}}, r"set.controller.seed: also a grid axis"),
    ({"runs": "flights"}, r"runs: Input should be 'plan' or 'dry-run'"),
    ({"base": "no/such/mission.yaml"}, r"base: no/such/mission.yaml: cannot read the file"),
    ({"name": "../x"}, r"name: String should match pattern"),
    ({"fileversion": 2}, r"fileversion: .*study fileversion 1, not 2"),
    ({"colour": "red"}, r"colour: unknown field"),
])
def test_a_bad_study_names_the_axis_the_value_and_the_field(tmp_path: Path, fields: dict[str, Any], message: str) -> None:
    with pytest.raises(StudyError) as err:
        load_study(_study(tmp_path, **fields))
    assert any(re.search(message, p) for p in err.value.problems), err.value.problems


def test_a_broken_study_file_is_a_clear_error_and_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("fileversion: 1\ngrid: [\n")
    assert main(["sweep", str(bad)]) == 2
    assert "YAML syntax error" in capsys.readouterr().err
    assert main(["sweep", str(_study(tmp_path, grid={"controller.variant": ["x"]}))]) == 2
    with pytest.raises(StudyError, match="expected a mapping"):
        parse_study([1, 2], "<s>", tmp_path)


def test_the_study_schema_is_printed(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["schema", "--study"]) == 0
    schema = json.loads(capsys.readouterr().out)
    assert schema["title"].startswith("mbc-gcs study") and {"base", "grid", "set", "runs"} <= set(schema["properties"])


def test_dry_lists_the_runs_and_runs_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sweep", str(_study(tmp_path)), "--dry", "--out", str(tmp_path / "o")]) == 0
    out = capsys.readouterr().out
    assert "12 runs of plan, every mission valid" in out and not (tmp_path / "o").exists()


# -- plans on a local cluster, against `mbc-gcs plan` ------------------------------------------------
def _plan_of(mission: dict[str, Any], tmp: Path) -> dict[str, Any]:
    f = tmp / "m.yaml"
    f.write_text(yaml.safe_dump(mission, sort_keys=False))
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(["plan", str(f), "--json", "--no-plots", "--no-reference", "--out", str(tmp / "plan")]) == 0
    return dict(json.loads(buf.getvalue()))


def _rows(out: Path) -> list[dict[str, Any]]:
    import pyarrow.parquet as pq

    return sorted(pq.read_table(out / "results.parquet").to_pylist(), key=lambda r: r["run"])


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    return bool(a == b)


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    tmp = tmp_path_factory.mktemp("sweep")
    study = _study(tmp)
    out = tmp / "out"
    assert main(["sweep", str(study), "--out", str(out), "--workers", "2"]) == 0
    return study, out


def test_every_run_of_a_sweep_has_the_metrics_plan_gives_its_mission(local_sweep: tuple[Path, Path], tmp_path: Path) -> None:
    study_path, out = local_sweep
    study = load_study(study_path)
    rows = _rows(out)
    assert [r["run"] for r in rows] == list(range(12)) and all(r["status"] == "ok" for r in rows)
    assert len({r["worker"] for r in rows}) == 2  # both workers took runs
    for run, row in zip(study.runs, rows):
        assert row["mission_hash"] == run.key and row["controller.variant"] == run.values["controller.variant"]
        want = _plan_of(run.mission, tmp_path)
        for k in COMPARED:
            if k in want:
                assert _same(row[k], want[k]), (run.index, k, row[k], want[k])
    csv_text = (out / "results.csv").read_text().splitlines()
    assert csv_text[0].startswith("run,mission_hash,status,error,controller.variant,controller.seed,agents.count,") and len(csv_text) == 13
    md = (out / "summary.md").read_text()
    assert "| controller.variant | agents.count | runs | failed | j_ratio |" in md and md.count("\n| mbc |") + md.count("\n| lloyd |") == 4
    assert (out / "plots" / "agents_count.png").stat().st_size > 10_000


def test_resume_skips_what_is_done_and_runs_what_is_new(local_sweep: tuple[Path, Path], tmp_path: Path) -> None:
    study_path, out = local_sweep
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    before = {r["mission_hash"]: r for r in _rows(copy)}
    bigger = yaml.safe_load(study_path.read_text())
    bigger["grid"]["controller.seed"] = {"range": [0, 4]}  # 4 new runs
    (tmp_path / "s.yaml").write_text(yaml.safe_dump(bigger))
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        assert main(["sweep", str(tmp_path / "s.yaml"), "--out", str(copy), "--workers", "1", "--resume", "--no-plots"]) == 0
    assert "4 runs ran (12 already done), 0 failed" in err.getvalue()
    rows = _rows(copy)
    assert len(rows) == 16 and all(r["status"] == "ok" for r in rows)
    for r in rows:  # the kept rows are the very same results
        if r["mission_hash"] in before:
            assert r["run_wall_s"] == before[r["mission_hash"]]["run_wall_s"] and r["j_final"] == before[r["mission_hash"]]["j_final"]


def test_only_runs_a_slice_and_resume_keeps_every_result(local_sweep: tuple[Path, Path], tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    """--only runs the runs with the given axis values; with --resume the other results stay, so
    a study too big for one sitting is run a slice at a time."""
    study_path, out = local_sweep
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    bigger = yaml.safe_load(study_path.read_text())
    bigger["grid"]["controller.seed"] = {"range": [0, 4]}  # seed 3 is new: 4 runs, 2 of them mbc
    (tmp_path / "s.yaml").write_text(yaml.safe_dump(bigger))
    assert main(["sweep", str(tmp_path / "s.yaml"), "--dry", "--only", "controller.seed=3", "--only", "controller.variant=mbc"]) == 0
    assert "2 runs of plan (of 16), every mission valid" in capsys.readouterr().out
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        assert main(["sweep", str(tmp_path / "s.yaml"), "--out", str(copy), "--workers", "1", "--resume", "--no-plots",
                     "--only", "controller.seed=3", "--only", "controller.variant=mbc"]) == 0
    assert "2 runs ran (0 already done), 0 failed" in err.getvalue()
    rows = _rows(copy)
    assert len(rows) == 14 and all(r["status"] == "ok" for r in rows)
    assert sorted((r["controller.seed"], r["controller.variant"]) for r in rows if r["controller.seed"] == 3) == [(3, "mbc"), (3, "mbc")]
    for bad, message in (("controller.sed=1", "is not an axis of this study's grid"), ("controller.seed=9", "no run of the study"),
                         ("controller.seed", "expected AXIS=VALUE")):
        assert main(["sweep", str(tmp_path / "s.yaml"), "--dry", "--only", bad]) == 2
        assert message in capsys.readouterr().err


def test_resume_takes_only_real_rows_from_a_damaged_results_file(local_sweep: tuple[Path, Path], tmp_path: Path) -> None:
    study_path, out = local_sweep
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    jl = copy / "results.jsonl"
    lines = jl.read_text().splitlines()
    garbage = ["5", "not json", '{"status": "ok"}', '{"status": "ok", "mission_hash": 7}', '["a"]', "\x00\xff", lines[3][:40]]
    jl.write_text("\n".join(lines[:3] + garbage + lines[4:]) + "\n")  # row 3 cut short by a crash, strangers' lines around it
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        assert main(["sweep", str(study_path), "--out", str(copy), "--workers", "1", "--resume", "--no-plots"]) == 0
    assert "1 runs ran (11 already done), 0 failed" in err.getvalue()
    rows = _rows(copy)
    assert [r["run"] for r in rows] == list(range(12)) and all(r["status"] == "ok" for r in rows)
    assert len(jl.read_text().splitlines()) == 12  # rewritten from the real rows only


def test_a_failed_run_is_a_row_with_its_error(tmp_path: Path) -> None:
    from mbc_gcs.sweep import execute

    study = load_study(_study(tmp_path))
    broken = dict(study.runs[0].task(), mission={**study.runs[0].mission, "domain": {"min": [0, 0, 0], "max": [1, 1, 1]}})
    row = execute(broken)  # (a study validates every mission first; a worker still checks what it is given)
    assert row["status"] == "failed" and row["error"].startswith("MissionError: study run 0: ") and "altitude.target_m" in row["error"] and row["worker"]
    assert row["run"] == 0 and row["controller.variant"] == "mbc" and "j_ratio" not in row


# -- an external cluster that loses a worker ------------------------------------------------------
@pytest.fixture
def cluster() -> Iterator[tuple[str, list[LineProc]]]:
    dask = shutil.which("dask", path=str(Path(sys.executable).parent)) or shutil.which("dask")
    if dask is None:
        pytest.skip("no dask command")
    procs: list[LineProc] = []
    try:
        sched = LineProc([dask, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard", "--no-show"])
        procs.append(sched)
        address = sched.wait_for(r"Scheduler at:\s+(tcp://127\.0\.0\.1:\d+)").group(1)
        workers = [LineProc([dask, "worker", address, "--nthreads", "1", "--nworkers", "1", "--no-dashboard", "--host", "127.0.0.1",
                          "--name", f"w{k}"]) for k in range(2)]
        procs += workers
        for w in workers:
            w.wait_for(r"Registered to:")
        yield address, workers
    finally:
        for p in reversed(procs):
            p.stop()


def test_an_external_cluster_gives_the_same_table_and_a_killed_worker_loses_no_run(
        local_sweep: tuple[Path, Path], cluster: tuple[str, list[LineProc]], tmp_path: Path) -> None:
    address, workers = cluster
    study_path, local_out = local_sweep
    out = tmp_path / "ext"
    sweep = LineProc([sys.executable, "-m", "mbc_gcs", "sweep", str(study_path), "--out", str(out), "--scheduler", address, "--no-plots"])
    try:
        jl = out / "results.jsonl"

        def finished_by() -> list[str]:  # the worker of every row so far (a line still being written is not one)
            return [row["worker"] for row in (json.loads(line) for line in jl.read_text().splitlines() if line.endswith("}"))] \
                if jl.is_file() else []

        end = time.monotonic() + 120
        # kill once both workers have finished a run and at least two rows are in; on a busy
        # machine one of them may take the first several alone (seen: ten, while the other was
        # still starting), so after six rows the one that ran them is killed
        while time.monotonic() < end:
            by = finished_by()
            if (len(by) >= 2 and len(set(by)) == 2) or len(by) >= 6:
                break
            time.sleep(0.05)
        victim = workers[0]
        if len(set(by)) == 1:
            pid = int(by[0].rsplit(":", 1)[1])  # the worker column is host:pid; each LineProc is its own process group
            victim = next((w for w in workers if os.getpgid(pid) == w.p.pid), workers[0])
        done_at_kill = jl.read_text().count("\n")
        os.killpg(victim.p.pid, signal.SIGKILL)  # mid-study: its running task goes to the other worker
        victim.p.wait(10)
        assert sweep.p.wait(300) == 0, "".join(sweep.lines[-20:])
    finally:
        sweep.stop()
    rows, local = _rows(out), _rows(local_out)
    assert [r["run"] for r in rows] == list(range(12)) and all(r["status"] == "ok" for r in rows)
    assert len(jl.read_text().splitlines()) == 12  # no run lost, none twice
    assert 2 <= done_at_kill < 10, done_at_kill  # the worker died with runs to go
    after = {r["worker"] for r in rows[-3:]}
    assert len({r["worker"] for r in rows}) == 2 and len(after) >= 1
    for a, b in zip(rows, local):
        assert a["mission_hash"] == b["mission_hash"]
        for k in COMPARED:
            if k in b:
                assert _same(a[k], b[k]), (a["run"], k)


def test_no_scheduler_there_is_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    assert main(["sweep", str(_study(tmp_path)), "--out", str(tmp_path / "o"), "--scheduler", f"tcp://127.0.0.1:{port}"]) == 1
    assert "cannot reach the Dask scheduler" in capsys.readouterr().err
    assert main(["sweep", str(_study(tmp_path)), "--scheduler", "tcp://127.0.0.1:http"]) == 2
    assert "expected tcp://HOST:PORT" in capsys.readouterr().err


# -- dry runs, two at a time -------------------------------------------------------------------------
@pytest.mark.slow
def test_eight_dry_runs_two_at_a_time_without_port_clashes_or_cross_talk(tmp_path: Path) -> None:
    path = _study(tmp_path, runs="dry-run", grid={"sim.packet_loss": [0.0, 0.05], "controller.seed": {"range": [0, 4]}},
                  set={"controller.iterations": 12, "controller.grid_m": 8.0, "altitude.target_m": 20.0, "sim.speedup": 25})
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--out", str(out), "--workers", "2", "--no-plots"]) == 0
    rows = _rows(out)
    assert len(rows) == 8 and all(r["status"] == "ok" and r["exit_code"] == 0 for r in rows), [r.get("error") for r in rows]
    assert all(r["landed_all"] and r["agents"] == 4 and r["iterations"] == 12 for r in rows)
    assert len({r["worker"] for r in rows}) == 2
    # cross-talk would show as frames from another flight's vehicles (the same ids 1-4): none came from elsewhere
    assert all(not r.get("rejected.wrong_address") and not r.get("rejected.unknown_sysid") for r in rows)
    assert len({r["mission_hash"] for r in rows}) == 8
    assert all("rejected.before_heartbeat" in r for r in rows)  # (the per-vehicle counts are there, summed per reason)


@pytest.mark.parametrize(("args", "message"), [
    (["--sim-packet-loss", "0.1"], "shape the simulated vehicles of a dry run"),
    (["--dry-run", "--sim-packet-loss", "1.5"], "--sim-packet-loss: a share from 0 to 0.9"),
    (["--dry-run", "--sim-wind", "1", "nan", "0"], "--sim-wind needs finite numbers"),
    (["--dry-run", "--sim-gusts", "-1"], "--sim-gusts and --sim-noise are >= 0"),
    (["--sim-lag", "0.05"], "shape the simulated vehicles of a dry run"),
    (["--dry-run", "--sim-lag", "0"], "--sim-lag 0: give 0.005 to 5 mission seconds"),
    (["--dry-run", "--sim-lag", "0.1", "--sim-in-process"], "--sim-lag bounds a simulator in its own process"),
])
def test_fly_refuses_bad_simulator_conditions(args: list[str], message: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["fly", str(MISSIONS / "4agents.yaml"), "--no-tui", *args]) == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize("own_process", [True, False])
async def test_the_simulator_conditions_reach_the_simulated_vehicles(own_process: bool) -> None:
    from mbc_gcs.flight import FlightOptions
    from mbc_gcs.flight.bringup import start_simulator
    from mbc_gcs.flight.context import Fleet
    from mbc_gcs.mission import load_mission
    from mbc_gcs.vehicle import Clock

    fleet = Fleet(load_mission(MISSIONS / "4agents.yaml"))
    opts = FlightOptions(dry_run=True, sim_packet_loss=0.2, sim_wind_ned=(3.0, -1.0, 0.0), sim_gusts_m_s=1.5, sim_noise_m=0.3,
                         sim_process=own_process, sim_lag_s=0.07)
    sim, urls = await start_simulator(fleet, Clock(25.0), opts)
    try:
        assert len(urls) == 4
        faults = sim.server["faults"] if own_process else sim.faults  # what the simulator process was handed
        assert sorted(faults) == [0, 1, 2, 3] and all(f.packet_loss == 0.2 for f in faults.values())
        assert sim.cfg.wind.mean_ned == (3.0, -1.0, 0.0) and sim.cfg.wind.gust_m_s == 1.5
        assert all(v.position_noise_m == 0.3 for v in sim.cfg.vehicles)
        if own_process:
            assert sim.follower_lag_s == 0.07 and sim.clock.follower_lag_s == 0.07
    finally:
        await sim.stop()


@pytest.mark.parametrize("path", sorted((ROOT / "studies").glob("*.yaml")), ids=lambda p: p.name)
def test_every_shipped_study_is_valid(path: Path) -> None:
    """The studies docs/scaling.md reports on load, and every run's mission in them validates."""
    study = load_study(path)
    assert study.runs and all(r.mission for r in study.runs)
    assert len({r.key for r in study.runs}) == len(study.runs)  # no two runs are the same run
