"""The ``mbc-gcs`` command line.

Exit codes: 0 success; 1 the work failed (for example a plan that broke a safety rule); 2 bad
input (an invalid mission file or bad arguments), with one line per problem and nothing run;
130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .console import Progress

__all__ = ("main",)

log = logging.getLogger("mbc_gcs")

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2
EXIT_OPERATOR_STOP = 3
"""fly: the operator stopped the flight (Ctrl-C, SIGTERM, land-all / kill from another terminal,
a pilot switching every vehicle to LAND or RTL); the vehicles were landed (or held) and
summary.json says who (stopped_by, stop_detail)."""
EXIT_INTERRUPTED = 130


def _parser() -> argparse.ArgumentParser:
    from . import __version__

    p = argparse.ArgumentParser(
        prog="mbc-gcs",
        description="Fly quadrotor teams through Multi-step Broadcast Control coverage missions.",
        epilog="Mission files are YAML (fileversion: 1); see missions/ and `mbc-gcs schema`.",
    )
    p.add_argument("--version", action="version", version=f"mbc-gcs {__version__}")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    plan = sub.add_parser(
        "plan",
        help="run a mission offline (perfect tracking) and report its metrics",
        description="Run the mission's controller offline with perfect-tracking agents, print a "
        "metrics table, and write summary.json and plots (convergence, trajectories, top view "
        "with Voronoi cells, path lengths) to the output folder.",
    )
    plan.add_argument("mission", help="mission file (YAML)")
    plan.add_argument("--out", metavar="DIR", help="output folder (default: plans/<mission>-<variant>-seed<seed>, "
                      "with -it<N> when --iterations is given)")
    plan.add_argument("--seed", type=int, help="random seed (default: controller.seed)")
    plan.add_argument("--variant", choices=("bc", "pbc", "mbc", "lloyd"),
                      help="the controller (default: controller.variant); fields the file leaves out take this variant's defaults")
    plan.add_argument("--iterations", type=int, metavar="N", help="iterations (default: controller.iterations)")
    plan.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    plan.add_argument("--no-reference", action="store_true", help="skip the Lloyd reference run")
    plan.add_argument("--json", action="store_true", help="print summary.json to stdout instead of a table")

    val = sub.add_parser("validate", help="check a mission file", description="Check mission files; print every problem, one line each.")
    val.add_argument("mission", nargs="+", help="mission file(s)")

    sc = sub.add_parser("schema", help="print the mission (or study) JSON schema",
                        description="Print the JSON schema of mission files, or of study files with --study (for editors).")
    sc.add_argument("--study", action="store_true", help="the schema of study files (mbc-gcs sweep)")

    sw = sub.add_parser(
        "sweep", help="run a study: a mission over a grid of fields, on Dask",
        description="Run every combination of a study file's grid (plans or dry runs) as Dask tasks, on a local cluster "
                    "(one worker process per core) or an existing one, and write results.parquet, results.csv, summary.md "
                    "and plots to sweeps/<name>/.",
        epilog="Exit codes: 0 every run ok; 1 some runs failed (their rows say why); 2 a bad study file or arguments; "
               "130 interrupted (the rows so far are kept: --resume goes on).")
    sw.add_argument("study", help="study file (YAML; mbc-gcs schema --study)")
    sw.add_argument("--out", metavar="DIR", help="output folder (default sweeps/<name>/)")
    sw.add_argument("--scheduler", metavar="ADDRESS", help="an existing Dask scheduler (tcp://HOST:8786) instead of a local cluster")
    sw.add_argument("--workers", type=int, help="local cluster: worker processes (default: one per core)")
    sw.add_argument("--resume", action="store_true", help="skip the runs the output folder already has a result for (same hash)")
    sw.add_argument("--no-plots", action="store_true", help="skip the plots")
    sw.add_argument("--dry", action="store_true", help="validate and list the runs; run nothing")
    sw.add_argument("--only", action="append", default=[], metavar="AXIS=V1[,V2...]",
                    help="run only the runs with these values of a grid axis (repeatable; with --resume the folder keeps "
                         "every result it has, so a big study can be run a slice at a time)")

    cmp_ = sub.add_parser(
        "compare",
        help="compare the variants on a mission (--mission), or reproduce the thesis's Tables 4.2 and 4.3",
        description="With --mission: plan the mission with each variant (each with its own defaults for the "
        "fields the file leaves out) over several seeds, and write a table and a J/J_opt-over-iterations plot. "
        "Without: run the thesis setup for N = 4, 9, 16 agents in 2D and 3D and write a table and a plot beside "
        "the thesis's numbers.",
    )
    cmp_.add_argument("--mission", metavar="FILE", help="compare the variants on this mission")
    cmp_.add_argument("--variants", nargs="+", choices=("bc", "pbc", "mbc", "lloyd"), default=None, metavar="VARIANT",
                      help="--mission: the variants (default: bc pbc mbc lloyd)")
    cmp_.add_argument("--iterations", type=int, metavar="N", help="--mission: iterations (default: the mission's)")
    cmp_.add_argument("--agents", type=int, nargs="+", default=[4, 9, 16], metavar="N", help="thesis tables: team sizes")
    cmp_.add_argument("--seeds", type=int, default=5, help="seeds per case, 0..N-1 (medians reported; default 5)")
    cmp_.add_argument("--out", metavar="DIR", help="output folder (default: plans/compare-<mission>, or plans/compare)")
    cmp_.add_argument("--base", metavar="MISSION", help="thesis tables: mission to take settings from (default: built-in thesis setup)")
    fly = sub.add_parser(
        "fly",
        help="fly a mission (real vehicles, or simulated ones with --dry-run)",
        description="Fly the mission: preflight checks, take-off, the closed MBC loop over MAVLink, "
        "the end action. Ctrl-C lands every vehicle. The log goes to logs/<UTC time>-<mission>/.",
        epilog="Exit codes: 0 the mission completed and every vehicle did its end action; 1 failed (preflight, "
        "take-off, every vehicle lost, a violation); 2 bad mission or arguments; 3 stopped by the operator "
        "(Ctrl-C, SIGTERM, land-all / kill, every vehicle switched to LAND or RTL by a pilot).",
    )
    fly.add_argument("mission", help="mission file (YAML)")
    fly.add_argument("--dry-run", action="store_true", help="fly simulated vehicles started in this process")
    fly.add_argument("--speedup", type=float, default=50.0, help="dry run: simulation speed-up (default 50)")
    fly.add_argument("--iterations", type=int, help="override the mission's iteration count")
    fly.add_argument("--min-agents", type=int, help="proceed with at least this many healthy vehicles")
    fly.add_argument("--no-feedforward", action="store_true",
                     help="stream each step's target alone, not a ramp to it with a velocity feed-forward")
    fly.add_argument("--logs", default="logs", metavar="DIR", help="where the run's log folder goes (default logs/)")
    fly.add_argument("--no-tui", action="store_true", help="plain log lines instead of the live dashboard (the default on a terminal; "
                     "plain lines whenever stdout is not a terminal)")
    fly.add_argument("--signing-key", metavar="FILE", help="MAVLink 2 signing key (32 bytes, or 64 hex digits)")
    fly.add_argument("--on-stop", choices=("land", "rtl", "hold"),
                     help="what every vehicle does on Ctrl-C / SIGTERM, after braking (default: the mission's stop_action, land)")
    fly.add_argument("--preflight-timeout", type=float, default=120.0, metavar="S",
                     help="wait this long for booting vehicles (heartbeat, GPS, origin, position estimate); default 120 s")
    fly.add_argument("--forward", action="append", default=[], metavar="URL",
                     help="forward every vehicle's traffic to URL, live (QGroundControl: udpout://127.0.0.1:14550); "
                          "what the watcher sends goes to the vehicles; repeatable")
    fly.add_argument("--forward-readonly", action="store_true", help="drop what --forward watchers send")
    fly.add_argument("--mode", choices=("central", "broadcast"),
                     help="central: stream every vehicle its set-points; broadcast: one message per iteration for the "
                          "fleet, an agent beside each autopilot computes its step (default: the mission's controller.mode)")
    fly.add_argument("--broadcast-loss", type=float, default=0.0, metavar="P",
                     help="broadcast-mode dry run: each vehicle loses this share of the shared radio's downlink (0-0.9)")
    fly.add_argument("--broadcast-cut", metavar="AT:SECONDS",
                     help="broadcast-mode dry run: cut the radio's downlink AT mission seconds after the first "
                          "iteration, for SECONDS")
    fly.add_argument("--sim-packet-loss", type=float, default=0.0, metavar="P",
                     help="dry run: every simulated vehicle loses this share of its packets, both ways (0-0.9)")
    fly.add_argument("--sim-wind", type=float, nargs=3, metavar=("N", "E", "D"), help="dry run: mean wind [m/s, NED]")
    fly.add_argument("--sim-gusts", type=float, default=0.0, metavar="M_S", help="dry run: gust standard deviation [m/s]")
    fly.add_argument("--sim-noise", type=float, default=0.0, metavar="M", help="dry run: position noise standard deviation [m]")
    fly.add_argument("--sim-param", action="append", default=[], metavar="NAME=VALUE",
                     help="dry run: a parameter every simulated autopilot starts with, e.g. MPC_Z_VEL_MAX_UP=2 (repeatable)")
    fly.add_argument("--sim-lag", type=float, default=None, metavar="S",
                     help="dry run: how far [mission s] the simulation may run past this side's last look at the clock "
                          "(default 0.05: the ground station's wall-time delays reach the vehicles as at most this much "
                          "mission time; larger runs faster on a busy machine and is less faithful)")
    fly.add_argument("--sim-in-process", action="store_true",
                     help="dry run: run the simulated vehicles in this process's event loop instead of a process of their "
                          "own (one core for both: slower with many vehicles)")
    fly.add_argument("--web", nargs="?", const="", metavar="[HOST:]PORT",
                     help="serve a live browser view of the flight (default 127.0.0.1:8765; port 0: any free port); "
                          "another address than the loopback needs the token of the printed URL")
    fly.add_argument("--web-control", action="store_true",
                     help="--web: show a land-all button (asks for confirmation; does what Ctrl-C does)")

    ag = sub.add_parser(
        "agent", help="run a vehicle's broadcast-mode agent (on its companion computer)",
        description="Sit between one vehicle's autopilot and the radio: relay the traffic both ways, compute the "
        "vehicle's own step from each broadcast, stream its set-points to the autopilot (OFFBOARD / GUIDED), report "
        "back, and brake and hold when no valid broadcast came for two iteration periods. Ctrl-C stops it (the "
        "autopilot's own offboard-loss failsafe then acts).")
    ag.add_argument("--mission", required=True, help="the mission file the ground station flies")
    ag.add_argument("--id", required=True, type=int, help="this vehicle's agent id (its MAVLink system id)")
    ag.add_argument("--autopilot", required=True, metavar="URL",
                    help="the autopilot link: serial:///dev/ttyAMA0:921600, udpin://0.0.0.0:14540, tcp://...")
    ag.add_argument("--radio", required=True, metavar="URL",
                    help="the radio link to the ground station: serial:///dev/ttyUSB0:57600, udpout://HOST:PORT")
    ag.add_argument("--signing-key", metavar="FILE", help="MAVLink 2 signing key (the ground station's)")
    ag.add_argument("--seed", type=int, help="the run's seed (default: the mission's controller.seed)")
    ag.add_argument("--no-feedforward", action="store_true",
                    help="stream each step's target alone, not a ramp to it with a velocity feed-forward")

    la = sub.add_parser("land-all", help="land every vehicle of a mission now (from another terminal)",
                        description="Connect to every agent of the mission and command a landing in place.")
    la.add_argument("mission", help="mission file (YAML)")
    la.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for each vehicle's heartbeat")
    la.add_argument("--signing-key", metavar="FILE", help="MAVLink 2 signing key, for vehicles that require signed commands")
    la.add_argument("--via", metavar="URL", help="reach every vehicle through this URL instead of the mission's (beside a "
                    "flight that holds the mission's ports: the vehicles' second port, udpin://0.0.0.0:14550)")
    kill = sub.add_parser("kill", help="force-disarm every vehicle of a mission (they fall): asks first",
                          description="Force-disarm every agent of the mission (COMPONENT_ARM_DISARM with 21196): "
                          "the motors stop at once and flying vehicles fall. Asks for confirmation.")
    kill.add_argument("mission", help="mission file (YAML)")
    kill.add_argument("--yes", action="store_true", help="do not ask")
    kill.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for each vehicle's heartbeat")
    kill.add_argument("--signing-key", metavar="FILE", help="MAVLink 2 signing key, for vehicles that require signed commands")
    kill.add_argument("--via", metavar="URL", help="reach every vehicle through this URL instead of the mission's")

    ss = sub.add_parser("setup-signing", help="provision a MAVLink 2 signing key on every vehicle (SETUP_SIGNING)",
                        description="Send SETUP_SIGNING with the key to every agent of the mission, then check that each "
                        "one signs with it. The key travels in the clear: do this over a link you trust (USB, a cable).")
    ss.add_argument("mission", help="mission file (YAML)")
    ss.add_argument("--signing-key", required=True, metavar="FILE", help="the key (32 bytes, or 64 hex digits)")
    ss.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for each phase (default 10)")
    rp = sub.add_parser(
        "replay",
        help="a flight's report from its log; --verify, --to URL, --refly",
        description="Rebuild a flight's metrics and plots from its log directory (trajectories measured beside "
        "commanded, J and J/J_opt, separation, tracking error, events) and print a summary. Works on a log "
        "cut short by a crash. --verify re-runs the controller offline and checks the commanded set-points "
        "match exactly (exit 1 if not); --to re-broadcasts the tlog as live MAVLink; --refly drives the "
        "simulator's vehicle model with the recorded set-points.",
    )
    rp.add_argument("logdir", help="a run's folder, e.g. logs/20261213T040602Z-9agents")
    rp.add_argument("--out", metavar="DIR", help="where the plots and report.json go (default LOGDIR/report)")
    rp.add_argument("--no-plots", action="store_true", help="numbers only")
    rp.add_argument("--json", action="store_true", help="print the report as JSON")
    rp.add_argument("--verify", action="store_true", help="re-run the controller on the recorded positions and seed")
    rp.add_argument("--to", metavar="URL", help="re-broadcast flight.tlog to URL (udpout://HOST:PORT, udpin://, tcp://)")
    rp.add_argument("--speed", type=float, default=1.0, help="--to: pace factor over the recorded one (default 1)")
    rp.add_argument("--start", type=float, metavar="T", help="--to: from T seconds after the tlog's start")
    rp.add_argument("--end", type=float, metavar="T", help="--to: until T seconds after the tlog's start")
    rp.add_argument("--all", action="store_true", help="--to: the ground station's own packets too")
    rp.add_argument("--refly", action="store_true", help="drive the vehicle model with the recorded set-points and compare")
    rp.add_argument("--wind", type=float, nargs=3, metavar=("N", "E", "D"), default=(0.0, 0.0, 0.0),
                    help="--refly: wind [m/s, NED]")
    rp.add_argument("--model", action="append", default=[], metavar="KEY=VALUE",
                    help="--refly: change the vehicle model (e.g. max_speed_xy_m_s=4, pos_p=0.5); repeatable")
    rp.add_argument("--web", nargs="?", const="", metavar="[HOST:]PORT",
                    help="serve the flight in a browser view with play / pause / speed and a time slider "
                         "(default 127.0.0.1:8765) until Ctrl-C")
    lg = sub.add_parser("logs", help="list the runs in a logs folder", description="List the runs in logs/ "
                        "(or DIR) with mission, date, agents, iterations, duration and outcome.")
    lg.add_argument("dir", nargs="?", default="logs", help="the logs folder (default logs/)")
    lg.add_argument("--json", action="store_true", help="print JSON")

    sim = sub.add_parser(
        "sim",
        help="run simulated vehicles standalone (any ground station can fly them)",
        description="Run the built-in quadrotor simulator; prints the port of each vehicle.",
    )
    sim.add_argument("--count", type=int, help="number of vehicles; more options: `mbc-gcs sim --help`")
    return p


def _setup_logging(verbose: bool) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    for noisy in ("matplotlib", "PIL", "pymavlink"):
        logging.getLogger(noisy).setLevel(logging.WARNING)


def _load(path: str) -> Any:
    from .mission import load_mission

    return load_mission(path)


def _report_mission_error(err: Any) -> int:
    for line in err.problems:
        print(f"error: {err.source}: {line}", file=sys.stderr)
    return EXIT_USAGE


def _derived(mission: Any, variant: str | None = None, iterations: int | None = None) -> Any:
    """The mission with the command line's --variant / --iterations (MissionError if invalid)."""
    from .mission import derive

    changes: dict[str, Any] = {}
    if variant:
        changes["controller.variant"] = variant
    if iterations is not None:
        changes["controller.iterations"] = iterations
    return derive(mission, changes) if changes else mission


def cmd_plan(args: argparse.Namespace) -> int:
    from .mission import MissionError

    if args.iterations is not None and args.iterations < 1:
        print("error: --iterations must be at least 1", file=sys.stderr)
        return EXIT_USAGE
    try:
        mission = _derived(_load(args.mission), args.variant, args.iterations)
    except MissionError as err:
        return _report_mission_error(err)
    from .export import plan_rows, write_trajectories
    from .planner import metrics_table, run_plan, summary

    seed = mission.controller.seed if args.seed is None else args.seed
    if args.out:
        out = Path(args.out)
    else:
        name = f"{mission.display_name}-{mission.controller.variant}-seed{seed}"
        out = Path("plans") / (name + (f"-it{args.iterations}" if args.iterations is not None else ""))
    with Progress() as prog:
        result = run_plan(mission, seed=seed, reference=not args.no_reference, progress=prog)
    summ = summary(result)
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / "summary.json").write_text(json.dumps(summ, indent=2) + "\n")
        written = [out / "summary.json", write_trajectories(out / "trajectories.csv", plan_rows(result))]
        if not args.no_plots:
            from .plots import plot_all

            written += plot_all(result, out)
    except OSError as e:
        print(f"error: cannot write to {out}: {e.strerror or e}", file=sys.stderr)
        return EXIT_FAILED
    for w in summ["warnings"]:
        print(f"warning: {w}", file=sys.stderr)
    if args.json:
        print(json.dumps(summ, indent=2))
    else:
        from rich.console import Console

        con = Console()
        con.print(metrics_table(summ))
        for line in relocation_lines(summ.get("relocations", [])):
            con.print(line, highlight=False, soft_wrap=True)
        con.print(f"wrote {', '.join(str(p) for p in written)}")
    unsafe = summ["separation_violations"] or summ["obstacle_violations"] or summ["geofence_violations"]
    if unsafe:
        print("error: the plan breaks a safety rule (see the violations above)", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK


def cmd_validate(args: argparse.Namespace) -> int:
    from .mission import MissionError

    code = EXIT_OK
    for path in args.mission:
        try:
            m = _load(path)
        except MissionError as err:
            code = _report_mission_error(err)
            continue
        print(f"{path}: ok ({describe_mission(m)})")
    return code


def _count(n: int, what: str, plural: str | None = None) -> str:
    return f"{n} {what if n == 1 else plural or what + 's'}"


def relocation_lines(moves: list[dict[str, Any]]) -> list[str]:
    """One line per relocation of a plan's summary: when, who, from where to where, how far."""
    out = []
    for r in moves:
        a = ", ".join(f"{v:.1f}" for v in r["from"])
        b = ", ".join(f"{v:.1f}" for v in r["to"])
        gain = 100.0 * (1.0 - r["j_polished_after"] / r["j_polished_before"]) if r["j_polished_before"] else 0.0
        out.append(f"relocation at iteration {r['iteration']}: agent {r['id']} ({a}) -> ({b}) along {r['way_m']:.0f} m, "
                   f"polished J {gain:.1f} % lower")
    return out


def describe_mission(m: Any) -> str:
    """What ``validate`` read, in one line: agents, controller, field, altitude, obstacles, the
    metric J measures (and whether agents relocate), weighted areas, caps, geofence, step cap,
    separation."""
    c = m.controller
    d = m.domain
    size = " x ".join(f"{hi - lo:g}" for lo, hi in zip(d.min, d.max))
    kinds = sorted({a.autopilot for a in m.agent_list()})
    alt = m.altitude
    altitude = f"altitude target {alt.target_m:g} m" if alt.policy == "target" else "altitude free (volumetric)"
    f = m.geofence_box()
    fence = ("geofence = the field" if m.safety.geofence is None else
             "geofence " + " x ".join(f"{lo:g}..{hi:g}" for lo, hi in zip(f.min, f.max)) + " m")
    parts = [
        f"{m.display_name}: {_count(m.n_agents, 'agent')} ({', '.join(kinds)})",
        f"{c.variant.upper()} {c.dimension}D, {c.iterations} iterations, seed {c.seed}"
        + (", flown in broadcast mode" if c.mode == "broadcast" else ""),
        f"field {size} m",
        altitude,
        _count(len(m.obstacles), "obstacle"),
        f"J {m.metric}" + (" with relocation" if m.relocation else ""),
        _count(len(m.density.boxes), "density box", "density boxes"),
        _count(len(alt.aoi_caps), "altitude cap over an area", "altitude caps over areas"),
        _count(len(alt.id_caps), "altitude cap by id", "altitude caps by id"),
        f"{fence} (margin {m.safety.geofence_margin_m:g} m)",
        f"step cap {c.step_cap_m:g} m",
        _speeds(m),
        f"separation {m.safety.min_separation_m:g} m",
    ]
    return ", ".join(parts)


def _speeds(m: Any) -> str:
    """The speed limits a mission steps by, as validate says them."""
    from .limits import speed_limits

    lim, src = speed_limits(m)
    where = sorted(set(src.values()))
    return (f"speed limits {lim.horizontal_m_s:g} / {lim.up_m_s:g} / {lim.down_m_s:g} m/s horizontal / up / down "
            f"({', '.join(where)})")


def cmd_schema(args: argparse.Namespace) -> int:
    if getattr(args, "study", False):
        from .study import study_schema

        print(json.dumps(study_schema(), indent=2))
        return EXIT_OK
    from .mission import mission_schema

    print(json.dumps(mission_schema(), indent=2))
    return EXIT_OK


def cmd_sweep(args: argparse.Namespace) -> int:
    from .study import StudyError, load_study, select_runs

    if args.workers is not None and args.workers < 1:
        print("error: --workers must be at least 1", file=sys.stderr)
        return EXIT_USAGE
    if args.scheduler and args.scheduler.startswith("tcp://") and not args.scheduler.rpartition(":")[2].isdigit():
        print(f"error: --scheduler {args.scheduler}: expected tcp://HOST:PORT (a Dask scheduler's address)", file=sys.stderr)
        return EXIT_USAGE
    if args.scheduler and args.workers:
        print("error: --workers sizes a local cluster; an existing one (--scheduler) has its own workers", file=sys.stderr)
        return EXIT_USAGE
    try:
        study = load_study(args.study)
    except StudyError as err:
        return _report_mission_error(err)
    out = Path(args.out) if args.out else Path("sweeps") / study.spec.name
    try:
        chosen = select_runs(study, args.only)
    except StudyError as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_USAGE
    if args.dry:
        for r in chosen:
            print(f"run {r.index} {r.key}: " + (", ".join(f"{k} = {v}" for k, v in r.values.items()) or "(the base mission)"))
        print(f"{len(chosen)} runs of {study.spec.runs}" + (f" (of {len(study.runs)})" if args.only else "")
              + f", every mission valid; results would go to {out}")
        return EXIT_OK
    from rich.console import Console

    from .sweep import SweepError, sweep

    con = Console(stderr=True)
    live = con.is_terminal
    bar: Any = None
    last = [0.0]

    def progress(state: dict[str, Any]) -> None:
        eta = state["eta_s"]
        text = (f"{state['done']}/{state['total']} done, {state['running']} running, {state['failed']} failed"
                + (f", ETA {_duration(eta)}" if eta is not None and state["done"] < state["total"] else "")
                + f" ({_count(state['workers'], 'worker')})")
        if bar is not None:
            bar.update(task, completed=state["done"], total=state["total"], info=text)
        elif state["done"] in (0, state["total"]) or time.monotonic() - last[0] >= 10.0:
            last[0] = time.monotonic()
            print(f"sweep: {text}", file=sys.stderr, flush=True)

    only = {r.key for r in chosen} if args.only else None
    local = _count(args.workers or os.cpu_count() or 1, "worker")
    print(f"sweep {study.spec.name}: {len(chosen)} runs of {study.spec.runs}" + (f" (of {len(study.runs)}, --only)" if args.only else "")
          + f" -> {out}" + (f" on {args.scheduler}" if args.scheduler else f" on a local Dask cluster ({local})"),
          file=sys.stderr, flush=True)
    try:
        if live:
            from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

            with Progress(TextColumn("runs"), BarColumn(), TextColumn("{task.fields[info]}"), TimeElapsedColumn(), console=con,
                          transient=True) as bar:
                task = bar.add_task("runs", total=len(chosen), info="starting the cluster")
                rep = sweep(study, out, scheduler=args.scheduler, workers=args.workers, resume=args.resume,
                            plots=not args.no_plots, progress=progress, only=only)
        else:
            rep = sweep(study, out, scheduler=args.scheduler, workers=args.workers, resume=args.resume,
                        plots=not args.no_plots, progress=progress, only=only)
    except SweepError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print(f"interrupted: the rows so far are in {out / 'results.jsonl'}; mbc-gcs sweep {args.study} --resume goes on",
              file=sys.stderr)
        return EXIT_INTERRUPTED
    print(f"{rep.ran} runs ran ({rep.skipped} already done), {rep.failed} failed, in {_duration(rep.wall_s)} on "
          f"{_count(rep.workers, 'worker')} ({rep.scheduler})", file=sys.stderr)
    for row in rep.rows:
        if row.get("status") != "ok":
            print(f"failed: run {row.get('run')}: {row.get('error')}", file=sys.stderr)
    print(f"wrote {', '.join(str(p) for p in rep.written)}")
    return EXIT_FAILED if rep.failed else EXIT_OK


def _duration(s: float) -> str:
    s = max(0.0, float(s))
    if s < 90:
        return f"{s:.0f} s"
    if s < 5400:
        return f"{s / 60:.1f} min"
    return f"{s / 3600:.1f} h"


def cmd_fly(args: argparse.Namespace) -> int:
    import asyncio

    from .flight import FlightError, FlightOptions, fly
    from .mission import MissionError

    try:
        mission = _load(args.mission)
    except MissionError as err:
        return _report_mission_error(err)
    if not args.speedup > 0 or (args.iterations is not None and args.iterations < 1) or not args.preflight_timeout > 0:
        print("error: --speedup, --iterations and --preflight-timeout must be positive", file=sys.stderr)
        return EXIT_USAGE
    from .link import LinkError, parse_url

    for url in args.forward:
        try:
            parse_url(url)
        except LinkError as e:
            print(f"error: --forward {e}", file=sys.stderr)
            return EXIT_USAGE
    try:
        key = _signing_key(args.signing_key)
    except ValueError as e:
        print(e, file=sys.stderr)
        return EXIT_USAGE
    from .mission import broadcast_problems

    bad = broadcast_problems(mission, args.mode)
    cut = None
    if args.broadcast_cut:
        try:
            at, _, dur = args.broadcast_cut.partition(":")
            cut = (float(at), float(dur))
            if not (cut[0] >= 0 and cut[1] > 0):
                raise ValueError
        except ValueError:
            bad.append("--broadcast-cut: AT:SECONDS, two numbers, AT >= 0 and SECONDS > 0")
    if not 0.0 <= args.broadcast_loss <= 0.9:
        bad.append("--broadcast-loss: a share from 0 to 0.9")
    web = None
    if args.web is not None:
        from .web.scene import parse_web_address

        try:
            web = parse_web_address(args.web)
        except ValueError as e:
            bad.append(str(e))
    elif args.web_control:
        bad.append("--web-control puts a button on the browser view: give --web too")
    wind = tuple(args.sim_wind) if args.sim_wind else (0.0, 0.0, 0.0)
    sim_given = (args.sim_packet_loss or args.sim_gusts or args.sim_noise or args.sim_wind or args.sim_param
                 or args.sim_in_process or args.sim_lag is not None)
    if sim_given and not args.dry_run:
        bad.append("--sim-packet-loss, --sim-wind, --sim-gusts, --sim-noise, --sim-param, --sim-lag and --sim-in-process "
                   "shape the simulated vehicles of a dry run (--dry-run)")
    if args.sim_lag is not None and not (0.005 <= args.sim_lag <= 5.0):
        bad.append(f"--sim-lag {args.sim_lag:g}: give 0.005 to 5 mission seconds")
    if args.sim_lag is not None and args.sim_in_process:
        bad.append("--sim-lag bounds a simulator in its own process: not with --sim-in-process")
    sim_params: dict[str, float] = {}
    for item in args.sim_param:
        name, _, value = item.partition("=")
        try:
            v = float(value)
            if not (name.strip() and len(name.strip()) <= 16 and math.isfinite(v)):
                raise ValueError
            sim_params[name.strip()] = v
        except ValueError:
            bad.append(f"--sim-param {item!r}: NAME=VALUE, a parameter name of up to 16 characters and a finite number")
    if not 0.0 <= args.sim_packet_loss <= 0.9:
        bad.append("--sim-packet-loss: a share from 0 to 0.9")
    if not all(math.isfinite(v) for v in wind) or not (math.isfinite(args.sim_gusts) and args.sim_gusts >= 0) \
            or not (math.isfinite(args.sim_noise) and args.sim_noise >= 0):
        bad.append("--sim-wind needs finite numbers; --sim-gusts and --sim-noise are >= 0")
    broadcast = (args.mode or mission.controller.mode) == "broadcast"
    if (cut or args.broadcast_loss) and not (broadcast and args.dry_run):
        bad.append("--broadcast-loss and --broadcast-cut shape a broadcast-mode dry run's radio (--dry-run --mode broadcast)")
    if bad:
        for line in bad:
            print(f"error: {line}", file=sys.stderr)
        return EXIT_USAGE
    every = [0]

    def progress(it: int, total: int, info: dict[str, Any]) -> None:
        if it == total or it - every[0] >= max(1, total // 20):
            every[0] = it
            ratio = f", J/J_opt {info['j_ratio']:.4f}" if info.get("j_ratio") else ""
            print(f"iteration {it}/{total}: J {info['j']:.1f} m^2{ratio}, {info['active']} vehicles", file=sys.stderr, flush=True)

    tui = sys.stdout.isatty() and not args.no_tui
    dash: Any = None
    if tui:
        from .dashboard import Dashboard

        dash = Dashboard()

    def say(line: str) -> None:
        if dash is not None:
            dash.console.print(line)
        else:
            print(line, file=sys.stderr, flush=True)

    opts = FlightOptions(dry_run=args.dry_run, speedup=args.speedup, logs=Path(args.logs), min_agents=args.min_agents,
                         iterations=args.iterations, feedforward=not args.no_feedforward, signing_key=key,
                         progress=None if tui else progress,
                         stop_action=args.on_stop, preflight_timeout_s=args.preflight_timeout, say=say,
                         forward=list(args.forward), forward_readonly=args.forward_readonly,
                         monitor=dash.update if dash is not None else None, mode=args.mode,
                         broadcast_loss=args.broadcast_loss, broadcast_cut=cut, web=web, web_control=args.web_control,
                         sim_packet_loss=args.sim_packet_loss, sim_wind_ned=wind, sim_gusts_m_s=args.sim_gusts, sim_noise_m=args.sim_noise,
                         sim_params=sim_params, sim_process=not args.sim_in_process,
                         **({"sim_lag_s": args.sim_lag} if args.sim_lag is not None else {}))
    try:
        if dash is not None:
            with dash:
                summary, logdir = asyncio.run(fly(mission, opts))
        else:
            summary, logdir = asyncio.run(fly(mission, opts))
    except FlightError as e:
        lines = e.args[0] if e.args and isinstance(e.args[0], list) else [str(e)]
        for line in lines:
            print(f"error: {line}", file=sys.stderr)
        return EXIT_OPERATOR_STOP if lines and str(lines[0]).startswith("stopped by") else EXIT_FAILED
    from rich.console import Console

    from .flight.record import summary_lines

    con = Console()
    for line in summary_lines(summary, logdir):
        con.print(line)
    unsafe = summary["separation_violations"] or summary["obstacle_violations"] or summary["geofence_violations"]
    ok = summary.get("end_action_done") and not unsafe
    if summary.get("stopped_by") and ok:
        return EXIT_OPERATOR_STOP
    return EXIT_OK if ok else EXIT_FAILED


def cmd_agent(args: argparse.Namespace) -> int:
    import asyncio

    from .agent import Agent
    from .link import LinkError, parse_url
    from .mission import MissionError

    try:
        mission = _load(args.mission)
    except MissionError as err:
        return _report_mission_error(err)
    try:
        key = _signing_key(args.signing_key)
        for url in (args.autopilot, args.radio):
            parse_url(url)
        agent = Agent(mission, args.id, args.autopilot, args.radio, signing_key=key, seed=args.seed,
                      say=lambda line: print(line, file=sys.stderr, flush=True), feedforward=not args.no_feedforward)
    except (ValueError, LinkError) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE

    async def go() -> None:
        try:
            await agent.run()
        finally:
            print(f"agent {args.id}: {agent.stats()}", file=sys.stderr)

    try:
        asyncio.run(go())
    except LinkError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK


def _operator(args: argparse.Namespace, action: str) -> int:
    import asyncio

    from .mission import MissionError
    from .operator import command_all

    try:
        mission = _load(args.mission)
    except MissionError as err:
        return _report_mission_error(err)
    if action == "kill" and not args.yes:
        if not sys.stdin.isatty():
            print("error: kill needs confirmation: run it in a terminal or pass --yes", file=sys.stderr)
            return EXIT_USAGE
        answer = input(f"Force-disarm all {mission.n_agents} vehicles of {mission.display_name}? Flying ones fall. Type 'kill': ")
        if answer.strip() != "kill":
            print("not confirmed: nothing sent", file=sys.stderr)
            return EXIT_FAILED
    try:
        key = _signing_key(args.signing_key)
    except ValueError as e:
        print(e, file=sys.stderr)
        return EXIT_USAGE
    if args.via:
        from .link import LinkError, parse_url

        try:
            parse_url(args.via)
        except LinkError as e:
            print(f"error: --via {e}", file=sys.stderr)
            return EXIT_USAGE
    result = asyncio.run(command_all(mission, action, timeout_s=args.timeout, signing_key=key, via=args.via))
    for aid, what in result.items():
        print(f"vehicle {aid}: {what}")
    done = "killed" if action == "kill" else "landing"
    return EXIT_OK if all(v == done for v in result.values()) else EXIT_FAILED


def cmd_land_all(args: argparse.Namespace) -> int:
    return _operator(args, "land")


def cmd_kill(args: argparse.Namespace) -> int:
    return _operator(args, "kill")


def cmd_compare(args: argparse.Namespace) -> int:
    from .compare import VARIANTS, run_compare, run_mission_compare
    from .mission import MissionError

    if args.seeds < 1 or any(n < 1 for n in args.agents) or (args.iterations is not None and args.iterations < 1):
        print("error: --seeds, --agents and --iterations must be positive", file=sys.stderr)
        return EXIT_USAGE
    if args.mission:
        if args.base:
            print("error: --base is for the thesis tables; with --mission the mission is the base", file=sys.stderr)
            return EXIT_USAGE
        try:
            mission = _derived(_load(args.mission), None, args.iterations)
        except MissionError as err:
            return _report_mission_error(err)
        out = Path(args.out) if args.out else Path("plans") / f"compare-{mission.display_name}"
        with Progress() as prog:
            md, files, rows = run_mission_compare(mission, args.variants or list(VARIANTS), args.seeds, out, progress=prog)
        print(md)
        print(f"wrote {', '.join(str(f) for f in files)}")
        return EXIT_OK
    if args.variants or args.iterations is not None:
        print("error: --variants and --iterations need --mission", file=sys.stderr)
        return EXIT_USAGE
    base = None
    if args.base:
        try:
            base = _load(args.base)
        except MissionError as err:
            return _report_mission_error(err)
    with Progress() as prog:
        md, files = run_compare(args.agents, args.seeds, Path(args.out or "plans/compare"), base=base, progress=prog)
    print(md)
    print(f"wrote {', '.join(str(f) for f in files)}")
    return EXIT_OK


def _signing_key(path: str | None) -> bytes | None:
    """The 32-byte signing key in the file at ``path`` (None: no signing).

    Raises:
        ValueError: the file is missing or holds no key (the message says why).
    """
    if not path:
        return None
    from sim.cli import read_key

    try:
        return read_key(path)
    except SystemExit as e:
        raise ValueError(str(e)) from None


def cmd_setup_signing(args: argparse.Namespace) -> int:
    import asyncio

    from .mission import MissionError
    from .operator import setup_signing

    try:
        mission = _load(args.mission)
    except MissionError as err:
        return _report_mission_error(err)
    try:
        key = _signing_key(args.signing_key)
    except ValueError as e:
        print(e, file=sys.stderr)
        return EXIT_USAGE
    if key is None:  # --signing-key is required: never reached
        print("error: setup-signing needs --signing-key", file=sys.stderr)
        return EXIT_USAGE
    result = asyncio.run(setup_signing(mission, key, timeout_s=args.timeout))
    for aid, what in result.items():
        print(f"vehicle {aid}: {what}")
    return EXIT_OK if all(w == "signing on" for w in result.values()) else EXIT_FAILED


def cmd_replay(args: argparse.Namespace) -> int:
    from .replay import LogError, build_report, load_log, plot_report, print_report, scan_tlog

    try:
        flog = load_log(args.logdir)
    except LogError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    if args.to:
        return _replay_to(args, flog)
    if args.web is not None:
        return _replay_web(args, flog)
    if args.verify:
        from .replay import verify

        ok, msg = verify(flog)
        for p in flog.problems:
            print(f"note: {p}", file=sys.stderr)
        print(("identical: " if ok else "DIFFERENT: ") + msg)
        return EXIT_OK if ok else EXIT_FAILED
    if args.refly:
        return _replay_refly(args, flog)
    scan = None
    tl = flog.path / "flight.tlog"
    if tl.exists():
        try:
            scan = scan_tlog(tl)
        except OSError as e:
            flog.problems.append(f"flight.tlog: cannot read ({e.strerror or e})")
    else:
        flog.problems.append("no flight.tlog")
    rep = build_report(flog, scan)
    out = Path(args.out) if args.out else flog.path / "report"
    files: list[Path] = []
    try:
        out.mkdir(parents=True, exist_ok=True)
        if not args.no_plots:
            files = plot_report(flog, rep, out)
        (out / "report.json").write_text(json.dumps(rep, indent=1, default=float) + "\n")
        files.append(out / "report.json")
        if flog.records:
            from .export import flight_rows, write_trajectories

            m = rep.get("metrics") or {}
            files.append(write_trajectories(out / "trajectories.csv", flight_rows(flog, m.get("j_opt"), m.get("j_final"))))
    except OSError as e:
        print(f"error: cannot write the report to {out}: {e.strerror or e}", file=sys.stderr)
        return EXIT_FAILED
    if args.json:
        print(json.dumps(rep, indent=1, default=float))
        return EXIT_OK
    print_report(flog, rep, files)
    return EXIT_OK


def _replay_web(args: argparse.Namespace, flog: Any) -> int:
    import asyncio

    from .web import WebError, WebView, parse_web_address
    from .web.scene import scene, timeline
    from .web.server import serve_until_stopped

    try:
        host, port = parse_web_address(args.web)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    if flog.mission is None:
        print(f"error: {flog.path}: no readable mission.yaml, so no scene to draw", file=sys.stderr)
        return EXIT_USAGE
    for p in flog.problems:
        print(f"note: {p}", file=sys.stderr)
    if not flog.records:
        print(f"error: {flog.path}: the log has no iteration to play", file=sys.stderr)
        return EXIT_USAGE
    tl = timeline(flog)
    try:
        view = WebView(scene(flog.mission, kind="replay", iterations=tl["total"]), host, port, timeline=tl)
        asyncio.run(serve_until_stopped(view, lambda line: print(line, file=sys.stderr, flush=True)))
    except WebError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK


def _replay_to(args: argparse.Namespace, flog: Any) -> int:
    import asyncio

    from .link import LinkError, parse_url
    from .replay import rebroadcast

    tl = flog.path / "flight.tlog"
    if not tl.exists():
        print(f"error: {flog.path}: no flight.tlog to re-broadcast", file=sys.stderr)
        return EXIT_USAGE
    if not args.speed > 0:
        print("error: --speed must be positive", file=sys.stderr)
        return EXIT_USAGE
    try:
        parse_url(args.to)
    except (LinkError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE

    def progress(k: int, n: int) -> None:
        print(f"sent {k}/{n} packets", file=sys.stderr, flush=True)

    try:
        n = asyncio.run(rebroadcast(tl, args.to, speed=args.speed, start_s=args.start, end_s=args.end,
                                    include_gcs=args.all, progress=progress))
    except LinkError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_FAILED
    print(f"re-broadcast {n} packets to {args.to}")
    return EXIT_OK


def _replay_refly(args: argparse.Namespace, flog: Any) -> int:
    from rich.console import Console

    from .replay import LogError, refly, refly_table

    model: dict[str, float] = {}
    for item in args.model:
        key, sep, value = item.partition("=")
        try:
            model[key.strip()] = float(value)
            if not sep:
                raise ValueError
        except ValueError:
            print(f"error: --model {item!r}: expected KEY=NUMBER", file=sys.stderr)
            return EXIT_USAGE
    try:
        res = refly(flog, wind_ned=tuple(args.wind), model=model)
    except LogError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    if not res["vehicles"]:
        print(f"error: {res.get('problem', 'nothing to re-fly')}", file=sys.stderr)
        return EXIT_FAILED
    out = Path(args.out) if args.out else flog.path / "report"
    out.mkdir(parents=True, exist_ok=True)
    (out / "refly.json").write_text(json.dumps(res, indent=1) + "\n")
    if args.json:
        print(json.dumps(res, indent=1))
        return EXIT_OK
    con = Console()
    con.print(refly_table(res, args.wind, model))
    con.print(f"wrote {out / 'refly.json'}")
    return EXIT_OK


def cmd_logs(args: argparse.Namespace) -> int:
    from rich.console import Console

    from .replay import list_runs, runs_table

    if not Path(args.dir).is_dir():
        print(f"error: {args.dir}: no such folder", file=sys.stderr)
        return EXIT_USAGE
    rows = list_runs(args.dir)
    if args.json:
        print(json.dumps(rows, indent=1))
        return EXIT_OK
    if not rows:
        print(f"no runs in {args.dir}")
        return EXIT_OK
    table = runs_table(rows, args.dir)
    con = Console()
    need = con.measure(table, options=con.options.update_width(10_000)).maximum
    if need > con.width:  # never cut a run name: a narrow terminal wraps the line instead
        con = Console(width=need)
    con.print(table)
    return EXIT_OK


COMMANDS = {
    "setup-signing": cmd_setup_signing,
    "replay": cmd_replay,
    "logs": cmd_logs,
    "plan": cmd_plan,
    "validate": cmd_validate,
    "schema": cmd_schema,
    "sweep": cmd_sweep,
    "compare": cmd_compare,
    "fly": cmd_fly,
    "agent": cmd_agent,
    "land-all": cmd_land_all,
    "kill": cmd_kill,
}


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "sim":
        # the simulator has its own arguments (shared with `python -m sim`)
        from sim.cli import main as sim_main

        return sim_main(argv[1:], prog="mbc-gcs sim")
    parser = _parser()
    args = parser.parse_args(argv)
    if not args.command:
        parser.print_help(sys.stderr)
        return EXIT_USAGE
    _setup_logging(args.verbose)
    try:
        return COMMANDS[args.command](args)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        return EXIT_OK


def run() -> None:
    """Console-script entry point."""
    sys.exit(main())
