"""``mbc-gcs sweep``: a study's runs as Dask tasks, their results as one table.

- :func:`execute` runs on a worker: one run's plan (:func:`mbc_gcs.planner.run_plan`, as
  ``mbc-gcs plan`` runs it) or dry run (``mbc-gcs fly --dry-run`` in its own process, its own
  temporary log folder and ephemeral ports), and returns a flat row. It never raises: a failed run
  is a row with its error.
- :func:`sweep` submits the runs to a Dask cluster (a ``LocalCluster`` of one single-threaded worker
  process per core, started and shut down here, or an existing scheduler), takes the rows as they
  finish (a lost worker's tasks are re-run by Dask), and writes ``results.parquet``,
  ``results.csv``, ``summary.md`` and the plots. Rows also go to ``results.jsonl`` as they arrive,
  so an interrupted study loses nothing and ``--resume`` goes on from there.
"""

from __future__ import annotations

import contextlib
import csv
import json
import logging
import math
import os
import random
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import yaml

from .study import Study

__all__ = ("DRY_RUN_SPEEDUP", "KEY_METRICS", "SweepError", "SweepReport", "execute", "load_rows", "sweep", "write_outputs")

log = logging.getLogger("mbc_gcs").getChild("sweep")

KEY_METRICS = ("j_ratio", "converged_iteration_5pct", "converged_iteration_2pct", "converged_iteration_1pct", "path_ratio", "mean_path_m",
               "min_separation_m", "per_iteration_ms", "wall_s", "landed_all", "sim_lost_s")
"""The metrics summary.md and the plots show, where the runs have them."""

DRY_RUN_SPEEDUP = 25.0
"""A dry-run study's simulator speed-up unless its sim.speedup says otherwise."""

SKIP = {"mission_file", "overrides", "final_positions_enu", "events", "warnings", "relocations", "tuning"}
"""Summary fields that are not a run's result (paths, echoes of the mission, long lists)."""

COLUMNS_FIRST = ("run", "mission_hash", "status", "error")
COLUMNS_LAST = ("worker", "run_wall_s", "started_at", "finished_at")


class SweepError(Exception):
    """The study cannot be run (no cluster, an unwritable output folder)."""


# -- on a worker ---------------------------------------------------------------------------------
def _scalar(v: Any) -> bool:
    return v is None or isinstance(v, bool | int | float | str)


def flatten(summary: dict[str, Any]) -> dict[str, Any]:
    """A summary.json mapping as one row: its scalars, and one level of its mappings of scalars
    (``web.snapshots``); lists and deeper structures are left out."""
    out: dict[str, Any] = {}
    for k, v in summary.items():
        if k in SKIP:
            continue
        if _scalar(v):
            out[k] = None if isinstance(v, float) and not math.isfinite(v) else v
        elif isinstance(v, dict) and v and all(_scalar(x) for x in v.values()):
            for sub, x in v.items():
                out[f"{k}.{sub}"] = None if isinstance(x, float) and not math.isfinite(x) else x
        elif isinstance(v, dict) and v and all(isinstance(x, dict) and all(_number(y) for y in x.values()) for x in v.values()):
            totals: dict[str, float] = {}  # counts per vehicle and reason (``rejected``): the total per reason
            for x in v.values():
                for sub, y in x.items():
                    totals[sub] = totals.get(sub, 0) + y
            out.update({f"{k}.{sub}": n for sub, n in totals.items()})
    return out


def _number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _plan(task: dict[str, Any]) -> dict[str, Any]:
    from .mission import parse_mission
    from .planner import run_plan, summary

    m = parse_mission(task["mission"], source=f"study run {task['index']}")
    result = run_plan(m, seed=m.controller.seed, reference=task["reference"])
    return summary(result)


def _dry_run(task: dict[str, Any]) -> dict[str, Any]:
    sim = task["sim"]
    with tempfile.TemporaryDirectory(prefix="mbc-sweep-") as tmp:
        path = Path(tmp) / "mission.yaml"
        path.write_text(yaml.safe_dump(task["mission"], sort_keys=False))
        args = [sys.executable, "-m", "mbc_gcs", "fly", "--dry-run", str(path), "--no-tui", "--logs", str(Path(tmp) / "logs"),
                "--speedup", str(sim.get("speedup", DRY_RUN_SPEEDUP))]
        if sim.get("packet_loss"):
            args += ["--sim-packet-loss", str(sim["packet_loss"])]
        if sim.get("wind"):
            args += ["--sim-wind", *[str(float(v)) for v in sim["wind"]]]
        if sim.get("gusts"):
            args += ["--sim-gusts", str(sim["gusts"])]
        if sim.get("noise"):
            args += ["--sim-noise", str(sim["noise"])]
        try:
            p = subprocess.run(args, capture_output=True, text=True, timeout=task["timeout_s"], stdin=subprocess.DEVNULL)
        except subprocess.TimeoutExpired:
            raise RuntimeError(f"the dry run took longer than {task['timeout_s']:g} s") from None
        found = sorted((Path(tmp) / "logs").glob("*/summary.json"))
        if not found:
            tail = " | ".join((p.stderr or "").strip().splitlines()[-3:])
            raise RuntimeError(f"the dry run wrote no summary (exit {p.returncode}): {tail}")
        out: dict[str, Any] = json.loads(found[-1].read_text())
        out["exit_code"] = p.returncode
        return out


def execute(task: dict[str, Any]) -> dict[str, Any]:
    """Run one study run (on a Dask worker, or anywhere) and return its row."""
    t0 = time.perf_counter()
    started = time.time()
    row: dict[str, Any] = {"run": task["index"], "mission_hash": task["key"], **{k: _cell(v) for k, v in task["values"].items()}}
    try:
        summ = _plan(task) if task["kind"] == "plan" else _dry_run(task)
        row.update({k: v for k, v in flatten(summ).items() if k not in row})
        row["status"] = "ok"
        row["error"] = None
    except Exception as e:  # noqa: BLE001 - a failed run is a row with its error, not a lost study
        row["status"] = "failed"
        row["error"] = f"{type(e).__name__}: {e}"
    row["worker"] = f"{socket.gethostname()}:{os.getpid()}"
    row["run_wall_s"] = round(time.perf_counter() - t0, 3)
    row["started_at"] = round(started, 3)
    row["finished_at"] = round(time.time(), 3)
    return row


def _cell(v: Any) -> Any:
    """A grid value as a table cell (lists and mappings as JSON text)."""
    return v if _scalar(v) else json.dumps(v, separators=(",", ":"))


# -- the study -----------------------------------------------------------------------------------
@dataclass
class SweepReport:
    out: Path
    rows: list[dict[str, Any]] = field(default_factory=list)
    ran: int = 0
    skipped: int = 0
    failed: int = 0
    wall_s: float = 0.0
    workers: int = 0
    scheduler: str = ""
    written: list[Path] = field(default_factory=list)


def load_rows(out: Path) -> list[dict[str, Any]]:
    """The rows a study folder already holds (results.jsonl, else results.parquet)."""
    rows: list[Any] = []
    jl = out / "results.jsonl"
    pq = out / "results.parquet"
    if jl.is_file():
        for line in jl.read_text(errors="replace").splitlines():
            with contextlib.suppress(ValueError):
                rows.append(json.loads(line))
    elif pq.is_file():
        import pyarrow as pa
        import pyarrow.parquet as papq

        try:
            rows = list(papq.read_table(pq).to_pylist())
        except (OSError, pa.ArrowException):
            rows = []
    # a row counts only as what sweep writes: a mapping with its run's hash (a line cut short by a
    # crash, or anything else in the file, is not a result)
    return [r for r in rows if isinstance(r, dict) and isinstance(r.get("mission_hash"), str)]


def _columns(rows: list[dict[str, Any]], axes: list[str]) -> list[str]:
    seen: dict[str, None] = {}
    for r in rows:
        for k in r:
            seen.setdefault(k, None)
    middle = [k for k in seen if k not in COLUMNS_FIRST and k not in COLUMNS_LAST and k not in axes]
    return [*COLUMNS_FIRST, *[a for a in axes if a in seen], *middle, *[k for k in COLUMNS_LAST if k in seen]]


def write_outputs(study: Study, rows: list[dict[str, Any]], out: Path, plots: bool = True) -> list[Path]:
    """results.parquet, results.csv, summary.md and the plots of a study's rows."""
    import pyarrow as pa
    import pyarrow.parquet as papq

    rows = sorted(rows, key=lambda r: r.get("run", 0))
    cols = _columns(rows, study.axes)
    table: dict[str, list[Any]] = {c: [r.get(c) for r in rows] for c in cols}
    arrays = {}
    for c, vals in table.items():
        try:
            arrays[c] = pa.array(vals)
        except (pa.ArrowInvalid, pa.ArrowTypeError):  # mixed kinds in one column: as text
            arrays[c] = pa.array([None if v is None else str(v) for v in vals])
    written = []
    papq.write_table(pa.table(arrays), out / "results.parquet")
    written.append(out / "results.parquet")
    with (out / "results.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for r in rows:
            w.writerow(["" if r.get(c) is None else r.get(c) for c in cols])
    written.append(out / "results.csv")
    from .study_report import plot_study, summary_md

    (out / "summary.md").write_text(summary_md(study, rows))
    written.append(out / "summary.md")
    if plots:
        written += plot_study(study, rows, out / "plots")
    return written


def sweep(study: Study, out: Path, *, scheduler: str | None = None, workers: int | None = None, resume: bool = False,
          plots: bool = True, progress: Callable[[dict[str, Any]], None] | None = None,
          only: set[str] | None = None) -> SweepReport:
    """Run every run of ``study`` on Dask (or the runs whose hash is in ``only``); write the
    results to ``out``. With ``resume`` the folder keeps every result it has for the study, in
    ``only`` or not.

    Raises:
        SweepError: the output folder cannot be written, or the cluster cannot be reached or started.
    """
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / "study.yaml").write_text(yaml.safe_dump(study.spec.model_dump(), sort_keys=False))
    except OSError as e:
        raise SweepError(f"cannot write to {out}: {e.strerror or e}") from None
    rep = SweepReport(out=out)
    previous = load_rows(out) if resume else []
    done = {r["mission_hash"]: r for r in previous if r.get("status") == "ok"}
    chosen = [r for r in study.runs if only is None or r.key in only]
    todo = [r for r in chosen if r.key not in done]
    rep.skipped = len(chosen) - len(todo)
    rows: list[dict[str, Any]] = [dict(done[r.key], run=r.index) for r in study.runs if r.key in done]
    jl = out / "results.jsonl"
    with jl.open("w") as f:  # the rows kept, then every new one as it arrives
        for r in rows:
            f.write(json.dumps(r) + "\n")
    t0 = time.monotonic()
    if todo:
        _run_on_dask(todo, rows, rep, jl, scheduler, workers, progress, t0)
    rep.rows = rows
    rep.failed = sum(1 for r in rows if r.get("status") != "ok")
    rep.wall_s = time.monotonic() - t0
    try:
        rep.written = [jl, *write_outputs(study, rows, out, plots=plots)]
    except OSError as e:
        raise SweepError(f"cannot write to {out}: {e.strerror or e}") from None
    return rep


def _reachable(address: str) -> None:
    """Fail at once, with one line, when nothing listens at a tcp:// scheduler address (Dask itself
    retries for its whole timeout)."""
    if not address.startswith("tcp://"):
        return
    host, _, port = address[len("tcp://"):].rpartition(":")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=5.0):
            pass
    except ValueError:
        raise SweepError(f"--scheduler {address}: expected tcp://HOST:PORT") from None
    except OSError as e:
        raise SweepError(f"--scheduler {address}: cannot reach the Dask scheduler ({e.strerror or e})") from None


def _run_on_dask(todo: Iterable[Any], rows: list[dict[str, Any]], rep: SweepReport, jl: Path, scheduler: str | None,
                 workers: int | None, progress: Callable[[dict[str, Any]], None] | None, t0: float) -> None:
    import dask.distributed

    dd: Any = dask.distributed  # (untyped)
    if not log.isEnabledFor(logging.DEBUG):
        # distributed sets its own loggers' levels when it is imported; its start-up chatter
        # (scheduler, nanny, stale scratch folders) is not news to a sweep's user (-v shows it)
        logging.getLogger("distributed").setLevel(logging.WARNING)
    Client, LocalCluster, as_completed = dd.Client, dd.LocalCluster, dd.as_completed
    todo = list(todo)
    cluster = None
    try:
        if scheduler:
            _reachable(scheduler)
            try:
                client = Client(scheduler, timeout="10s")
            except (OSError, TimeoutError) as e:
                raise SweepError(f"--scheduler {scheduler}: cannot reach the Dask scheduler ({e})") from None
        else:
            n = workers or os.cpu_count() or 1
            # No dashboard; the scheduler's HTTP server (its health routes) starts anyway, on
            # 8787 unless told: an ephemeral loopback port, so two sweeps (or a user's own
            # cluster) never clash over it.
            cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                                   scheduler_kwargs={"dashboard": False, "dashboard_address": "127.0.0.1:0"},
                                   silence_logs=logging.ERROR, host="127.0.0.1")
            client = Client(cluster)
    except SweepError:
        raise
    except Exception as e:  # noqa: BLE001 - distributed raises many kinds; one clear line
        raise SweepError(f"cannot start a local Dask cluster: {e}") from None
    client = cast(Any, client)
    try:
        rep.scheduler = str(client.scheduler.address)
        rep.workers = len(client.scheduler_info(n_workers=-1).get("workers", {}))
        # submitted in a shuffled (fixed) order: a grid lists its small runs before its large
        # ones, and the ETA (the mean run so far) should not take the first ones as typical
        order = list(todo)
        random.Random(len(order)).shuffle(order)
        by_key = {f"mbc-run-{r.index}-{r.key}": r for r in order}
        futures = client.map(execute, [r.task() for r in by_key.values()], key=list(by_key), pure=False)
        state: dict[str, Any] = {"total": len(todo), "done": 0, "failed": 0, "running": 0, "eta_s": None, "workers": rep.workers,
                 "scheduler": rep.scheduler}
        if progress:
            progress(dict(state))
        with jl.open("a") as f:
            for fut in as_completed(futures):
                try:
                    row = fut.result()
                except Exception as e:  # noqa: BLE001 - a task Dask gave up on (its workers kept dying)
                    run = by_key[fut.key]
                    row = {"run": run.index, "mission_hash": run.key, **{k: _cell(v) for k, v in run.values.items()},
                           "status": "failed", "error": f"{type(e).__name__}: {e}"}
                rows.append(row)
                f.write(json.dumps(row) + "\n")
                f.flush()
                rep.ran += 1
                state["done"] += 1
                state["failed"] += row.get("status") != "ok"
                with contextlib.suppress(Exception):
                    info = client.scheduler_info(n_workers=-1).get("workers", {})
                    # the scheduler hands a worker a task ahead of its free thread: running is
                    # what the threads can hold, not what is queued on them
                    threads = sum(int(w.get("nthreads", 1)) for w in info.values())
                    state["running"] = min(sum(len(v) for v in client.processing().values()), threads)
                    state["workers"] = len(info)
                elapsed = time.monotonic() - t0
                state["eta_s"] = elapsed / state["done"] * (state["total"] - state["done"])
                if progress:
                    progress(dict(state))
    finally:
        with contextlib.suppress(Exception):
            client.close()
        if cluster is not None:
            with contextlib.suppress(Exception):
                cluster.close()
