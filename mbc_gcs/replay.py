"""Reading flight logs back: the report, the offline re-run check, the tlog scanner and the run list.

A log directory (written by :mod:`mbc_gcs.flight`) holds ``mission.yaml`` + ``mission.sha256``,
``iterations.jsonl`` (a ``start`` record, one record per iteration, a ``final`` record),
``flight.tlog`` and ``summary.json``. Every reader here takes what is there: a log cut short by a
crash (no summary, a half-written last line, garbage appended to the tlog) gives what it holds and
a list of problems, never a traceback.
"""

from __future__ import annotations

import hashlib
import json
import math
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sim.codec import MAVLINK_V2, frame_size

from .console import fmt
from .flight.options import GCS_SYSID
from .limits import AXES, SpeedLimits, step_caps, with_speed_limits
from .limits import speed_limits as _speed_limits
from .mission import Mission, MissionError, load_mission
from .protocol import mavlink

__all__ = (
    "FlightLog", "LogError", "list_runs", "load_log", "log_metrics", "print_report", "refly_table", "runs_table", "scan_tlog",
    "verify",
)

class LogError(Exception):
    """The directory is not a flight log at all."""


@dataclass
class FlightLog:
    path: Path
    mission: Mission | None = None
    start: dict[str, Any] | None = None
    records: list[dict[str, Any]] = field(default_factory=list)
    final: dict[str, Any] | None = None
    summary: dict[str, Any] | None = None
    problems: list[str] = field(default_factory=list)
    broadcasts: dict[int, bytes] = field(default_factory=dict)
    """Broadcast mode: each iteration's broadcast body as sent (docs/broadcast.md)."""
    reports: list[dict[str, Any]] = field(default_factory=list)
    """Broadcast mode: the agents' reports as received (``from``: the sender's system id, ``payload``)."""

    @property
    def complete(self) -> bool:
        return self.final is not None and self.summary is not None

    @property
    def ids(self) -> list[int]:
        if self.start is not None:
            return list(self.start["ids"])
        return [a.id for a in self.mission.agent_list()] if self.mission is not None else []

    def measured(self) -> np.ndarray:
        """Measured positions per iteration [m, ENU], shape (T, N, 3)."""
        return np.array([r["measured_enu"] for r in self.records], dtype=float).reshape(len(self.records), -1, 3)

    def commanded(self) -> np.ndarray:
        return np.array([r["commanded_enu"] for r in self.records], dtype=float).reshape(len(self.records), -1, 3)

    def times(self) -> np.ndarray:
        return np.array([r["t"] for r in self.records], dtype=float)

    def end_text(self) -> str:
        """Where the log ends, in words."""
        if self.complete:
            return f"complete, end action {self.summary.get('end_action')}"  # type: ignore[union-attr]
        if not self.records:
            return "ends before the first iteration"
        last = self.records[-1]
        return (f"cut short: ends at iteration {last['iteration']} (t = {last['t']:.1f} s)"
                + ("" if self.final is not None else ", no final positions") + ("" if self.summary else ", no summary.json"))


def _read_records(path: Path, log: FlightLog) -> None:
    try:
        raw = path.read_bytes()
    except OSError as e:
        log.problems.append(f"iterations.jsonl: cannot read ({e.strerror or e})")
        return
    lines = raw.split(b"\n")
    if lines and lines[-1] == b"":
        lines.pop()
    n_agents: int | None = None
    for k, line in enumerate(lines, 1):
        try:
            rec = json.loads(line)
            if not isinstance(rec, dict):
                raise ValueError("not a record")
        except (ValueError, UnicodeDecodeError):
            where = "the last line is cut short" if k == len(lines) else f"line {k} is not a JSON record"
            log.problems.append(f"iterations.jsonl: {where}; {'ignored' if k == len(lines) else 'skipped'}")
            continue
        kind = rec.get("kind", "iteration")
        if kind == "start":
            log.start = rec
            continue
        if kind in ("broadcast", "report"):
            try:
                if kind == "broadcast":
                    log.broadcasts[int(rec["iteration"])] = bytes.fromhex(rec["body"])
                else:
                    log.reports.append({"t": float(rec["t"]), "from": int(rec["from"]), "payload": bytes.fromhex(rec["payload"])})
            except (KeyError, TypeError, ValueError):
                log.problems.append(f"iterations.jsonl: line {k} is not a valid {kind} record; skipped")
            continue
        if kind == "final":
            try:
                f = np.asarray(rec["measured_enu"], dtype=float)
                list(rec["active"])
                if f.ndim != 2 or f.shape[1] != 3 or (n_agents is not None and f.shape[0] != n_agents):
                    raise ValueError("shape")
            except (KeyError, TypeError, ValueError):
                log.problems.append(f"iterations.jsonl: line {k} is not a valid final record; ignored")
                continue
            log.final = rec
            continue
        try:
            m, c = np.asarray(rec["measured_enu"], dtype=float), np.asarray(rec["commanded_enu"], dtype=float)
            int(rec["iteration"]), float(rec["t"]), list(rec["active"]), float(rec["j"]), float(rec["j_alt"])
            if m.ndim != 2 or m.shape[1] != 3 or c.shape != m.shape or (n_agents is not None and m.shape[0] != n_agents):
                raise ValueError("shape")
        except (KeyError, TypeError, ValueError):
            log.problems.append(f"iterations.jsonl: line {k} is not a valid iteration record; skipped")
            continue
        n_agents = m.shape[0]
        if log.records and rec["iteration"] != log.records[-1]["iteration"] + 1:
            log.problems.append(f"iterations.jsonl: iteration {rec['iteration']} follows {log.records[-1]['iteration']}")
        log.records.append(rec)


def _logged_limits(rec: Any) -> SpeedLimits | None:
    """The speed limits of a start record, None unless three finite positive numbers."""
    if not isinstance(rec, dict):
        return None
    vals = [rec.get(axis) for axis in AXES]
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0 for v in vals):
        return None
    return SpeedLimits(*(float(v) for v in vals))  # type: ignore[arg-type]


def load_log(path: str | Path) -> FlightLog:
    """Read a log directory (whatever of it is there).

    Raises:
        LogError: ``path`` is not a directory or holds neither iterations.jsonl nor flight.tlog.
    """
    p = Path(path)
    if not p.is_dir():
        raise LogError(f"{p}: not a directory")
    if not (p / "iterations.jsonl").exists() and not (p / "flight.tlog").exists():
        raise LogError(f"{p}: not a flight log (no iterations.jsonl, no flight.tlog)")
    log = FlightLog(p)
    mfile = p / "mission.yaml"
    if mfile.exists():
        try:
            log.mission = load_mission(mfile)
        except MissionError as e:
            log.problems.append(f"mission.yaml: {e.problems[0] if getattr(e, 'problems', None) else e}")
        want = p / "mission.sha256"
        if want.exists():
            have = hashlib.sha256(mfile.read_bytes()).hexdigest()
            if want.read_text().strip() != have:
                log.problems.append("mission.yaml does not match mission.sha256 (edited after the flight?)")
    else:
        log.problems.append("no mission.yaml: metrics need the mission")
    if (p / "iterations.jsonl").exists():
        _read_records(p / "iterations.jsonl", log)
    else:
        log.problems.append("no iterations.jsonl")
    if log.mission is not None and log.start is not None and "speed_limits" in log.start:
        lim = _logged_limits(log.start["speed_limits"])
        if lim is None:
            log.problems.append("iterations.jsonl: the start record's speed_limits are not three positive numbers; "
                                "the mission's are used")
        else:  # the limits the flight read from its vehicles: the re-run steps by them too
            log.mission = with_speed_limits(log.mission, lim)
    sfile = p / "summary.json"
    if sfile.exists():
        try:
            log.summary = json.loads(sfile.read_text())
        except (ValueError, OSError):
            log.problems.append("summary.json is unreadable")
    else:
        log.problems.append("no summary.json: the flight did not finish")
    return log


def log_metrics(log: FlightLog) -> dict[str, Any] | None:
    """The summary's metrics rebuilt from the iteration records (None without mission or records).

    The same computation as the flight's summary (``planner.history_metrics`` on the measured
    positions of every iteration plus the final ones), so a complete log gives the same numbers.
    """
    from .engine import Engine
    from .metrics import j_opt
    from .planner import final_j, history_metrics

    if log.mission is None or not log.records:
        return None
    hist = log.measured()
    if log.final is not None:
        final = np.array(log.final["measured_enu"], dtype=float)
        active_ids = set(log.final["active"])
    else:
        final = hist[-1]
        active_ids = set(log.records[-1]["active"])
    active = np.array([aid in active_ids for aid in log.ids])
    seed = log.start.get("seed") if log.start else None
    engine = Engine(log.mission, seed=seed)
    jo = j_opt(engine.grid, int(active.sum())).value
    jf, j_alt, _ = final_j(engine, final, active)
    js = [float(r["j"]) + float(r["j_alt"]) for r in log.records] + [jf + j_alt]
    full = np.concatenate([hist, final[None]], axis=0)
    return {"iterations": len(log.records), **history_metrics(log.mission, full, js, jo)}


def verify(log: FlightLog) -> tuple[bool, str]:
    """Re-run the controller offline on the recorded measured positions and active sets, with the
    recorded seed; the commanded positions must equal the log's exactly. A broadcast-mode log's
    broadcasts must equal the re-run's byte for byte, and every agent report's step must be the
    one recomputed from its iteration's broadcast, its position and its state (within 1e-6 m).

    Returns (identical, message).
    """
    from .agentcore import ground_broadcast
    from .broadcast import encode_body
    from .engine import NUMERICS, Engine

    if log.mission is None:
        return False, "cannot verify: no readable mission.yaml"
    if not log.records:
        return False, "cannot verify: no iteration records"
    seed = log.start.get("seed") if log.start else None
    planned = (log.start or {}).get("iterations")
    mode = (log.start or {}).get("mode")
    # a log whose start record does not say "lookahead" was flown before it existed: each step flown
    engine = Engine(log.mission, seed=seed, iterations=int(planned) if isinstance(planned, int) and planned > 0 else None,
                    mode=mode if mode in ("central", "broadcast") else None,
                    lookahead=log.start is None or "lookahead" in log.start)
    ids = log.ids
    same = 0
    for rec in log.records:
        pos = np.array(rec["measured_enu"], dtype=float)
        active = np.array([aid in set(rec["active"]) for aid in ids])
        relocating = set(engine.transit)
        r = engine.step(pos, active)
        want = np.array(rec["commanded_enu"], dtype=float)
        diff = np.flatnonzero(np.any(r.targets != want, axis=1))
        if len(diff):
            k = int(diff[0])
            logged = (log.start or {}).get("numerics", 1)
            why = (f"; the log was flown with engine numerics {logged} and this is {NUMERICS}: the re-run rounds "
                   "differently, so only the version that flew it re-runs it bit for bit") if logged != NUMERICS else ""
            return False, (f"iteration {rec['iteration']}, vehicle {ids[k]}: logged {want[k].tolist()}, "
                           f"re-run {r.targets[k].tolist()} (|d| = {float(np.linalg.norm(r.targets[k] - want[k])):.3g} m){why}")
        sent = log.broadcasts.get(int(rec["iteration"]))
        if sent is not None:
            if encode_body(ground_broadcast(r, ids, relocating)) != sent:
                return False, f"iteration {rec['iteration']}: the logged broadcast differs from the re-run's"
            same += 1
    msg = f"{len(log.records)} iterations re-run: every commanded position identical"
    if not log.broadcasts and not log.reports:
        return True, msg
    ok, more = _verify_reports(log, int(seed) if isinstance(seed, int) else log.mission.controller.seed)
    return ok, f"{msg}; {same} broadcasts identical; {more}" if ok else more


def _verify_reports(log: FlightLog, seed: int) -> tuple[bool, str]:
    """Every agent report of a broadcast-mode log against the broadcast of its iteration."""
    from .agentcore import StepVerifier
    from .broadcast import BroadcastError, decode_body, decode_report
    from .flight.broadcasting import MISMATCH_LIMIT_M

    assert log.mission is not None
    check = StepVerifier(log.mission, seed, window=256)  # reports are in time order
    decoded: dict[int, Any] = {}
    worst, checked, holding = 0.0, 0, 0
    for k, rec in enumerate(log.reports, 1):
        try:
            rep = decode_report(rec["payload"])
        except BroadcastError as e:
            return False, f"report {k} (t = {rec['t']:.1f} s): {e}"
        if rep.agent_id != rec["from"]:
            return False, f"report {k}: names agent {rep.agent_id} but came from system {rec['from']}"
        if rep.status != 0:
            holding += 1
            continue
        body = log.broadcasts.get(rep.iteration)
        if body is None:
            return False, f"report {k}: agent {rep.agent_id} applied iteration {rep.iteration}, which no logged broadcast carries"
        if rep.iteration not in decoded:
            try:
                decoded[rep.iteration] = decode_body(rep.iteration, body)
            except BroadcastError as e:
                return False, f"the logged broadcast of iteration {rep.iteration} does not decode: {e}"
        mis = check.mismatch(decoded[rep.iteration], rep)
        if mis is None:
            continue
        checked += 1
        worst = max(worst, mis)
        if mis > MISMATCH_LIMIT_M:
            return False, (f"report {k}: agent {rep.agent_id}, iteration {rep.iteration}: its step is {mis:.3g} m from the "
                           "one recomputed from the broadcast, its position and its state")
    return True, f"{checked} agent reports match their steps (largest difference {worst:.2g} m; {holding} holding reports)"


# -- the tlog ------------------------------------------------------------------------------------
def iter_tlog(data: bytes) -> Iterator[tuple[float, int, int, bytes]]:
    """Frames of a tlog: (time [s], system id, message id, raw packet), without decoding.

    A tlog record is an 8-byte big-endian timestamp [us] followed by one MAVLink packet. After
    garbage or a cut the scanner looks for the next position where a record plausibly starts.
    """
    i, n = 0, len(data)
    last_t: float | None = None
    while i + 8 + 8 <= n:
        size = frame_size(data, i + 8)
        if size and i + 8 + size <= n:
            (us,) = struct.unpack_from(">Q", data, i)
            t = us * 1e-6
            if last_t is None or abs(t - last_t) < 86400.0:
                last_t = t
                # header byte offsets (MAVLink 2: sysid 5, msgid 7-9; MAVLink 1: sysid 3, msgid 5): pymavlink names none
                if data[i + 8] == MAVLINK_V2:
                    sysid, msgid = data[i + 13], data[i + 15] | data[i + 16] << 8 | data[i + 17] << 16
                else:
                    sysid, msgid = data[i + 11], data[i + 13]
                yield t, sysid, msgid, data[i + 8 : i + 8 + size]
                i += 8 + size
                continue
        i += 1


_EVENT_IDS = frozenset({mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_STATUSTEXT})


def scan_tlog(path: str | Path, decode: set[int] | frozenset[int] = _EVENT_IDS) -> dict[str, Any]:
    """Count a tlog's packets per system id and decode only the message ids in ``decode``
    (default HEARTBEAT and STATUSTEXT); bad frames (a CRC that does not match) are counted."""
    from pymavlink.dialects.v20 import ardupilotmega as apm

    data = Path(path).read_bytes()
    mav = apm.MAVLink(None)
    mav.robust_parsing = True
    counts: dict[int, int] = {}
    decoded: list[tuple[float, Any]] = []
    bad = 0
    t0 = t1 = None
    for t, sysid, msgid, raw in iter_tlog(data):
        counts[sysid] = counts.get(sysid, 0) + 1
        t0 = t if t0 is None else t0
        t1 = t
        if msgid in decode:
            try:
                msg = mav.decode(bytearray(raw))
            except Exception:  # noqa: BLE001 - pymavlink raises MAVError and struct errors on bad frames
                bad += 1
                continue
            decoded.append((t, msg))
    return {"packets_by_sysid": counts, "messages": decoded, "bad_frames": bad, "t0": t0, "t1": t1, "bytes": len(data)}


def tlog_events(scan: dict[str, Any], gcs_sysid: int = GCS_SYSID) -> list[dict[str, Any]]:
    """Mode and arming changes and warnings per vehicle from a tlog scan (seconds from its start)."""
    from .telemetry import mode_name

    events: list[dict[str, Any]] = []
    last: dict[int, tuple[str, bool]] = {}
    t0 = scan["t0"] or 0.0
    for t, msg in scan["messages"]:
        sysid = msg.get_srcSystem()
        if sysid == gcs_sysid or sysid == 0:
            continue
        if msg.get_type() == "HEARTBEAT" and msg.type != mavlink.MAV_TYPE_GCS and msg.get_srcComponent() == mavlink.MAV_COMP_ID_AUTOPILOT1:
            state = (mode_name(msg.autopilot, msg.base_mode, msg.custom_mode), bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED))
            if last.get(sysid) != state:
                if sysid in last:
                    if last[sysid][0] != state[0]:
                        events.append({"t_wall": round(t - t0, 3), "vehicle": sysid, "event": "mode", "mode": state[0]})
                    if last[sysid][1] != state[1]:
                        events.append({"t_wall": round(t - t0, 3), "vehicle": sysid, "event": "armed" if state[1] else "disarmed"})
                last[sysid] = state
        elif msg.get_type() == "STATUSTEXT" and msg.severity <= mavlink.MAV_SEVERITY_WARNING:
            text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
            events.append({"t_wall": round(t - t0, 3), "vehicle": sysid, "event": "text", "text": text.rstrip("\x00")})
    return events


# -- the run list --------------------------------------------------------------------------------
def list_runs(root: str | Path) -> list[dict[str, Any]]:
    """The runs under ``root`` (a logs/ directory), oldest first: a row each."""
    rows: list[dict[str, Any]] = []
    base = Path(root)
    if not base.is_dir():
        return rows
    for d in sorted(p for p in base.iterdir() if p.is_dir()):
        if not (d / "iterations.jsonl").exists() and not (d / "flight.tlog").exists():
            continue
        stamp, _, name = d.name.partition("-")
        row: dict[str, Any] = {"run": d.name, "date": stamp, "mission": name, "agents": None, "iterations": None,
                               "duration_s": None, "mission_s": None, "outcome": "incomplete (no summary.json)"}
        summary = None
        try:
            summary = json.loads((d / "summary.json").read_text())
        except (OSError, ValueError):
            pass
        if summary:
            row.update(mission=summary.get("mission", name), agents=summary.get("agents"), iterations=summary.get("iterations"),
                       duration_s=summary.get("wall_s"), mission_s=summary.get("mission_s"))
            broken = sum(int(summary.get(k) or 0) for k in ("separation_violations", "obstacle_violations", "geofence_violations"))
            if summary.get("controller_stalled"):
                outcome = "controller stalled"
            elif summary.get("stopped_by"):
                outcome = f"stopped ({summary['stopped_by']})"
            else:
                outcome = "completed"
            done = summary.get("end_action_done", summary.get("landed_all"))
            outcome += f", {summary.get('end_action') or 'end action'} {'done' if done else 'NOT done'}"
            if summary.get("lost"):
                outcome += f", lost {summary['lost']}"
            if broken:
                outcome += f", {broken} violations"
            row["outcome"] = outcome
            if summary.get("dry_run"):
                row["outcome"] += " (dry run)"
        else:
            try:
                lines = (d / "iterations.jsonl").read_bytes().splitlines()
                recs = []
                for line in lines:
                    with_ok = line.strip()
                    if not with_ok:
                        continue
                    try:
                        recs.append(json.loads(with_ok))
                    except ValueError:
                        continue
                its = [r for r in recs if isinstance(r, dict) and r.get("kind", "iteration") == "iteration"]
                if its:
                    row["iterations"] = len(its)
                    row["agents"] = len(its[-1].get("measured_enu", []))
                    row["mission_s"] = None if not math.isfinite(float(its[-1].get("t", math.nan))) else its[-1]["t"]
            except OSError:
                pass
        rows.append(row)
    return rows


# -- the report ----------------------------------------------------------------------------------
def build_report(log: FlightLog, scan: dict[str, Any] | None = None, plan: bool = True) -> dict[str, Any]:
    """Everything the report shows, as plain data (JSON-ready); ``plan``: also plan the mission
    offline and compare (:func:`plan_vs_flight`)."""
    rep: dict[str, Any] = {"log": str(log.path), "end": log.end_text(), "problems": list(log.problems),
                           "complete": log.complete, "iterations": len(log.records)}
    if log.mission is not None:
        rep["mission"] = log.mission.display_name
        rep["planned_iterations"] = (log.start or {}).get("iterations", log.mission.controller.iterations)
    rep["metrics"] = log_metrics(log)
    if plan:
        rep["plan_vs_flight"] = plan_vs_flight(log, rep["metrics"])
    if log.records:
        meas, cmd, t = log.measured(), log.commanded(), log.times()
        ids = log.ids
        # tracking error: where each vehicle was one iteration after it was given a target
        err = np.linalg.norm(meas[1:] - cmd[:-1], axis=2) if len(meas) > 1 else np.zeros((0, meas.shape[1]))
        act = np.array([[aid in set(r["active"]) for aid in ids] for r in log.records])
        err = np.where(act[:-1] & act[1:], err, np.nan) if len(err) else err
        from scipy.spatial.distance import pdist

        sep = np.array([pdist(m[a]).min() if a.sum() >= 2 else np.nan for m, a in zip(meas, act)])
        rep["t"] = t.tolist()
        rep["separation_m"] = sep.tolist()
        rep["j"] = [float(r["j"]) + float(r["j_alt"]) for r in log.records]
        errs = np.asarray(err, dtype=float)
        rep["tracking_m"] = [[float(e) if math.isfinite(e) else None for e in row] for row in errs] if len(err) else []
        per = []
        for k, aid in enumerate(ids):
            e = err[:, k] if len(err) else np.array([])
            e = e[np.isfinite(e)]
            path = float(np.linalg.norm(np.diff(meas[:, k], axis=0), axis=1).sum()) if len(meas) > 1 else 0.0
            per.append({"id": aid, "tracking_mean_m": float(e.mean()) if len(e) else None,
                        "tracking_p95_m": float(np.percentile(e, 95)) if len(e) else None,
                        "tracking_max_m": float(e.max()) if len(e) else None, "path_m": path,
                        "active_at_end": bool(act[-1, k])})
        rep["vehicles"] = per
    if log.summary is not None:
        for row in rep.get("vehicles", []):
            row["final_state"] = (log.summary.get("final_states") or {}).get(str(row["id"]))
        rep["events"] = [e for e in log.summary.get("events", []) if e.get("event") != "state"]
    if scan is not None:
        speed = float((log.start or {}).get("speedup") or 1.0)
        tev = tlog_events(scan)
        for e in tev:
            e["t"] = round(e.pop("t_wall") * speed, 2)
        rep["tlog"] = {"packets_by_sysid": {str(k): v for k, v in sorted(scan["packets_by_sysid"].items())},
                       "bad_frames": scan["bad_frames"], "bytes": scan["bytes"]}
        rep["tlog_events"] = tev
        if not log.summary:
            rep["events"] = tev
    return rep


def plan_vs_flight(log: FlightLog, metrics: dict[str, Any] | None) -> dict[str, Any] | None:
    """The same mission planned offline (perfect tracking, same seed and iterations) beside the
    flight, and what the log shows of why they differ: where the coverage started (height after
    take-off), how fast the vehicles climbed against the step the plan assumes, and how far they
    trailed their targets. None without mission, records or metrics."""
    from .mission import derive
    from .planner import run_plan

    if log.mission is None or not log.records or not metrics:
        return None
    planned = int((log.start or {}).get("iterations") or log.mission.controller.iterations)
    mission = log.mission if planned == log.mission.controller.iterations else derive(log.mission, {"controller.iterations": planned})
    seed = (log.start or {}).get("seed")
    plan = run_plan(mission, seed=seed, reference=False)
    meas, cmd, t = log.measured(), log.commanded(), log.times()
    starts = np.array([a.start for a in mission.agent_list()], dtype=float)
    flight_z0 = float(meas[0, :, 2].mean())
    plan_z0 = float(starts[:, 2].mean())
    # climb rate: vertical speed over the iterations where a vehicle was still more than 1 m below its target
    dz = np.diff(meas[:, :, 2], axis=0)
    dt = np.diff(t)[:, None]
    climbing = (cmd[:-1, :, 2] - meas[:-1, :, 2]) > 1.0
    rates = (dz / np.where(dt > 0, dt, np.nan))[climbing & (dt > 0)]
    rates = rates[np.isfinite(rates)]
    period = mission.timing.iteration_period_s
    trk = np.linalg.norm(meas[1:] - cmd[:-1], axis=2) if len(meas) > 1 else np.zeros((0, 1))
    out: dict[str, Any] = {
        "plan_j": [float(v) for v in plan.run.j],
        "plan_j_opt": plan.jopt.value,
        "plan_converged_iteration_5pct": plan.metrics["converged_iteration_5pct"],
        "flight_converged_iteration_5pct": metrics.get("converged_iteration_5pct"),
        "plan_j_ratio": plan.metrics["j_ratio"],
        "flight_j_ratio": metrics.get("j_ratio"),
        "start_height_m": {"plan": plan_z0, "flight": flight_z0},
        "climb_rate_m_s": {"plan_max": step_caps(mission).vertical_m[0] / period,
                           "flight_median": float(np.median(rates)) if rates.size else None,
                           "flight_p95": float(np.percentile(rates, 95)) if rates.size else None},
        "tracking_m": {"mean": float(np.mean(trk)) if trk.size else None, "p95": float(np.percentile(trk, 95)) if trk.size else None},
    }
    out["lines"] = _explain(out, mission)
    return out


def _explain(d: dict[str, Any], mission: Mission) -> list[str]:
    """plan_vs_flight in words (what ``replay`` prints)."""
    lines = []
    pc, fc = d["plan_converged_iteration_5pct"], d["flight_converged_iteration_5pct"]
    lines.append(f"within 5 % of J_opt: the plan at iteration {fmt(pc)}, the flight at {fmt(fc)}"
                 + (f" ({fc - pc:+d} iterations)" if pc is not None and fc is not None else "")
                 + f"; final J/J_opt {fmt(d['plan_j_ratio'])} planned, {fmt(d['flight_j_ratio'])} flown")
    sh = d["start_height_m"]
    if abs(sh["flight"] - sh["plan"]) > 0.5:
        lines.append(f"start height: the flight's coverage began at z = {sh['flight']:.1f} m (mean, after take-off), "
                     f"the plan's at z = {sh['plan']:.1f} m (the mission's starts)")
    cr = d["climb_rate_m_s"]
    if cr["flight_median"] is not None:
        lines.append(f"climb rate: the vehicles climbed at {cr['flight_median']:.2f} m/s (median; p95 {cr['flight_p95']:.2f}) "
                     f"while the plan climbs up to {cr['plan_max']:.2f} m/s (step_cap_m {mission.controller.step_cap_m:g} m, "
                     f"speed limit up {_speed_limits(mission)[0].up_m_s:g} m/s, {mission.timing.iteration_period_s:g} s "
                     "iterations)"
                     + (": the climb is slower than the plan assumes" if cr["flight_p95"] < 0.9 * cr["plan_max"] else ""))
    tr = d["tracking_m"]
    if tr["mean"] is not None:
        lines.append(f"lag: one iteration after each target, the vehicles were {tr['mean']:.2f} m from it (mean; p95 "
                     f"{tr['p95']:.2f} m); the plan assumes 0 (perfect tracking)")
    return lines


def plot_report(log: FlightLog, rep: dict[str, Any], out: Path) -> list[Path]:
    """Write the report's figures (:func:`report_figures`) into ``out``."""
    from . import style

    out.mkdir(parents=True, exist_ok=True)
    return [style.save(fig, out / name) for name, fig in report_figures(log, rep)]


def report_figures(log: FlightLog, rep: dict[str, Any]) -> list[tuple[str, Any]]:
    """Top view (site, cells, measured beside commanded) and altitude, J / J_opt beside the plan,
    separation and tracking error: one entry per vehicle in every legend. (file name, figure) pairs."""
    from . import style
    from .plots import draw_cells
    from .style import tag

    plt = style.plt()
    files: list[tuple[str, Any]] = []
    if not log.records:
        return files
    meas, cmd, t = log.measured(), log.commanded(), log.times()
    ids = log.ids
    colors = style.agent_colors(len(ids))
    per = len(ids) <= 20
    fig, ax = plt.subplots(1, 2, figsize=(13.5, 5.6), dpi=100)
    seen: set[str] = set()
    seen_z: set[str] = set()
    proxies: list[Any] = []
    if log.mission is not None:
        proxies = draw_cells(ax[0], log.mission, meas[-1, :, :2], seen)
        style.draw_site(ax[0], log.mission, seen)
    for k, aid in enumerate(ids):
        c = colors[k]
        (ln,) = ax[0].plot(meas[:, k, 0], meas[:, k, 1], "-", color=c, lw=1.2)
        tag(ln, f"vehicle {aid}" if per else "vehicle", f"vehicle {aid}" if per else "vehicles (colour per id)", seen)
        (ln,) = ax[0].plot(cmd[:, k, 0], cmd[:, k, 1], "--", color=c, lw=0.7)
        tag(ln, "commanded", "commanded (dashed)", seen)
        ax[0].annotate(str(aid), (meas[-1, k, 0], meas[-1, k, 1]), xytext=(3, 3), textcoords="offset points", fontsize=7)
        (ln,) = ax[1].plot(t, meas[:, k, 2], "-", color=c, lw=1.2)
        tag(ln, f"vehicle {aid}" if per else "vehicle", f"vehicle {aid}" if per else "vehicles (colour per id)", seen_z)
        (ln,) = ax[1].plot(t, cmd[:, k, 2], "--", color=c, lw=0.7)
        tag(ln, "commanded", "commanded (dashed)", seen_z)
    ax[0].set_xlabel("x east [m]")
    ax[0].set_ylabel("y north [m]")
    ax[0].set_title("top view: measured (solid), commanded (dashed), cells at the end")
    ax[0].legend(handles=style.handles(ax[0]) + proxies, fontsize=7, ncol=2, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    if log.mission is not None and log.mission.altitude.policy == "target":
        tag(ax[1].axhline(log.mission.altitude.target_m, color="k", ls=":", lw=0.9), "target", "target altitude", seen_z)
    ax[1].set_xlabel("mission time [s]")
    ax[1].set_ylabel("altitude z [m]")
    ax[1].set_title("altitude")
    ax[1].grid(True, alpha=0.3)
    style.legend(ax[1], loc="lower right", ncol=2 if len(ids) > 8 else 1)
    files.append(("trajectories.png", fig))

    m = rep.get("metrics") or {}
    fig, ax = plt.subplots(figsize=(7.5, 4.4), dpi=100)
    seen = set()
    j = np.array(rep["j"])
    if m.get("j_opt"):
        (ln,) = ax.plot(np.arange(len(j)), style.excess(j / m["j_opt"]), color="tab:blue", lw=1.3)
        tag(ln, "flight", "flight (from telemetry)", seen)
        pvf = rep.get("plan_vs_flight")
        if pvf:
            pj = np.array(pvf["plan_j"]) / pvf["plan_j_opt"]
            (ln,) = ax.plot(np.arange(len(pj)), style.excess(pj), "--", color="tab:gray", lw=1.0)
            tag(ln, "plan", "plan (perfect tracking, same seed)", seen)
        style.convergence_axis(ax, seen, "iteration")
        ax.set_title(f"coverage cost from telemetry (J_opt = {m['j_opt']:.4g} m^2)")
    else:
        (ln,) = ax.semilogy(np.arange(len(j)), j, color="tab:blue")
        tag(ln, "flight", "J (no mission: no J_opt)", seen)
        ax.set_ylabel("J [m^2]")
        ax.set_xlabel("iteration")
        ax.set_title("coverage cost from telemetry")
    style.legend(ax, loc="upper right")
    files.append(("j.png", fig))

    fig, ax = plt.subplots(2, 1, figsize=(8.5, 6.8), dpi=100, sharex=True)
    seen = set()
    (ln,) = ax[0].plot(t, rep["separation_m"], "-", lw=1.0, color="tab:blue")
    tag(ln, "separation", "closest pair", seen)
    if log.mission is not None:
        tag(ax[0].axhline(log.mission.safety.min_separation_m, color="red", ls="--", lw=0.8), "limit",
            f"min_separation_m ({log.mission.safety.min_separation_m:g} m)", seen)
    ax[0].set_ylabel("min separation [m]")
    ax[0].set_xlabel("mission time [s]")
    ax[0].set_title("separation and tracking over time")
    style.legend(ax[0], loc="upper right")
    trk = np.array([[np.nan if x is None else x for x in row] for row in rep["tracking_m"]], dtype=float)
    seen = set()
    for k, aid in enumerate(ids):
        if len(trk):
            (ln,) = ax[1].plot(t[1:], trk[:, k], lw=0.8, color=colors[k])
            tag(ln, f"vehicle {aid}" if per else "vehicle", f"vehicle {aid}" if per else "vehicles (colour per id)", seen)
    ax[1].set_ylabel("tracking error [m]")
    ax[1].set_xlabel("mission time [s]")
    if ax[1].lines:
        style.legend(ax[1], loc="upper right", ncol=2 if len(ids) > 8 else 1)
    files.append(("separation_tracking.png", fig))
    return files


# -- re-broadcast and re-fly -----------------------------------------------------------------------
async def rebroadcast(tlog: str | Path, url: str, speed: float = 1.0, start_s: float | None = None,
                      end_s: float | None = None, include_gcs: bool = False, gcs_sysid: int = GCS_SYSID,
                      progress: Any = None) -> int:
    """Send a tlog's packets to ``url`` as live MAVLink at the recorded pace times ``speed``.

    Only the vehicles' packets by default (another ground station watching wants those; ours
    would look like a second ground station). ``start_s`` / ``end_s`` are seconds from the
    tlog's first packet. Returns the packets sent.
    """
    import asyncio
    import time

    from .link import GCS_COMPID, MavCodec, create_link

    data = Path(tlog).read_bytes()
    frames = [(t, raw) for t, sysid, _, raw in iter_tlog(data) if include_gcs or sysid != gcs_sysid]
    if not frames:
        return 0
    t_first = frames[0][0]
    lo = -math.inf if start_s is None else start_s
    hi = math.inf if end_s is None else end_s
    frames = [(t - t_first, raw) for t, raw in frames if lo <= t - t_first <= hi]
    link = create_link(url, MavCodec(gcs_sysid, GCS_COMPID), lambda msg, now: None)
    await link.open()
    sent = 0
    try:
        if not frames:
            return 0
        t0_log = frames[0][0]
        t0 = time.monotonic()
        for k, (t, raw) in enumerate(frames):
            due = t0 + (t - t0_log) / speed
            delay = due - time.monotonic()
            if delay > 0.001:
                await asyncio.sleep(delay)
            link.send_raw(raw)
            sent += 1
            if progress is not None and k % 2000 == 0:
                progress(k, len(frames))
        if progress is not None:
            progress(len(frames), len(frames))
    finally:
        await link.close()
    return sent


def refly(log: FlightLog, wind_ned: tuple[float, float, float] = (0.0, 0.0, 0.0), rate_hz: float = 100.0,
          gcs_sysid: int = GCS_SYSID, model: dict[str, float] | None = None) -> dict[str, Any]:
    """Drive the simulator's vehicle model with the set-points recorded in the tlog and compare
    its trajectories with the recorded LOCAL_POSITION_NED.

    Each vehicle starts from its recorded state at its first set-point and follows its recorded
    set-points until its last one; times come from the vehicles' own clocks (time_boot_ms), the
    set-points' from the tlog mapped onto them. ``model`` overrides fields of the simulator's
    ``QuadParams`` (``max_speed_xy_m_s``, ``pos_p``...). Returns per-vehicle deviations [m].

    Raises:
        LogError: no tlog, or an unknown model parameter.
    """
    import dataclasses

    from sim.quad import FleetState, QuadParams, Setpoints, step

    known = {f.name for f in dataclasses.fields(QuadParams)}
    unknown = sorted(set(model or {}) - known)
    if unknown:
        raise LogError(f"unknown model parameter(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")

    tl = log.path / "flight.tlog"
    if not tl.exists():
        raise LogError(f"{log.path}: no flight.tlog to re-fly")
    scan = scan_tlog(tl, decode=frozenset({32, 84}))
    sp: dict[int, list[tuple[float, tuple[float, ...]]]] = {}
    pos: dict[int, list[tuple[float, float, tuple[float, ...]]]] = {}
    for t, msg in scan["messages"]:
        if msg.get_type() == "LOCAL_POSITION_NED" and msg.get_srcSystem() != gcs_sysid:
            pos.setdefault(msg.get_srcSystem(), []).append((t, msg.time_boot_ms * 1e-3, (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)))
    for t, msg in scan["messages"]:
        # set-points from any ground station in the log (ours: 255; MAVSDK's, through the relay: 245)
        if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and msg.get_srcSystem() not in pos:
            if msg.type_mask & 0b111 == 0:  # a position target, with its velocity feed-forward if any
                ff = (msg.vx, msg.vy, msg.vz) if msg.type_mask & 0b111000 == 0 else (math.nan, math.nan, math.nan)
                sp.setdefault(int(msg.target_system), []).append((t, (msg.x, msg.y, msg.z, *ff)))
    ids = sorted(v for v in sp if v in pos and len(pos[v]) > 10)
    if not ids:
        return {"vehicles": [], "problem": "no set-points with matching position telemetry in the tlog"}
    # each vehicle's clock against the tlog's, piecewise between its telemetry packets: the
    # simulator's clock does not keep a constant ratio to the wall (a loaded machine slows it),
    # so one straight line over a flight is off by seconds
    def boot_at(v: int, wall: np.ndarray) -> np.ndarray:
        w = np.array([p[0] for p in pos[v]])
        b = np.array([p[1] for p in pos[v]])
        at: np.ndarray = np.interp(wall, w, b)
        return at

    n = len(ids)
    spt = [boot_at(v, np.array([t for t, _ in sp[v]])) for v in ids]
    t_start = np.array([s[0] for s in spt])
    t_end = np.array([s[-1] for s in spt])
    spx = [np.array([x for _, x in sp[v]]) for v in ids]
    rec_t = [np.array([p[1] for p in pos[v]]) for v in ids]
    rec_x = [np.array([p[2] for p in pos[v]]) for v in ids]
    state = FleetState.on_the_ground(n)
    for k in range(n):
        j = max(0, int(np.searchsorted(rec_t[k], t_start[k])) - 1)
        state.pos_ned[k] = rec_x[k][j][:3]
        state.vel_ned[k] = rec_x[k][j][3:]
    state.on_ground[:] = False
    setp = Setpoints.hold(n)
    params = QuadParams(**(model or {}))
    # the vehicles flew the speed limits the flight read from them (a model given flies its own)
    speed_limits = None
    if log.mission is not None and not any(k.startswith("max_speed_") for k in (model or {})):
        lim = _speed_limits(log.mission)[0]
        speed_limits = np.tile([lim.horizontal_m_s, lim.up_m_s, lim.down_m_s], (n, 1))
    motors = np.ones(n, dtype=bool)
    wind = np.array(wind_ned, dtype=float)
    dt = 1.0 / rate_hz
    t = float(t_start.min())
    t_stop = float(t_end.max())
    out_t: list[float] = []
    out_x: list[np.ndarray] = []
    idx = np.zeros(n, dtype=int)
    while t <= t_stop:
        for k in range(n):
            while idx[k] + 1 < len(spt[k]) and spt[k][idx[k] + 1] <= t:
                idx[k] += 1
            if t < t_start[k]:  # not started yet: held on its recorded track
                j = max(0, int(np.searchsorted(rec_t[k], t)) - 1)
                state.pos_ned[k] = rec_x[k][j][:3]
                state.vel_ned[k] = rec_x[k][j][3:]
            setp.pos_ned[k] = spx[k][idx[k]][:3]
            setp.vel_ned[k] = spx[k][idx[k]][3:]
        step(state, setp, params, dt, motors, wind, speed_limits)
        out_t.append(t)
        out_x.append(state.pos_ned.copy())
        t += dt
    sim_t = np.array(out_t)
    sim_x = np.array(out_x)
    rows = []
    for k, v in enumerate(ids):
        sel = (rec_t[k] >= t_start[k]) & (rec_t[k] <= t_end[k])
        if not sel.any():
            continue
        rt = rec_t[k][sel]
        rx = rec_x[k][sel][:, :3]
        simx = np.stack([np.interp(rt, sim_t, sim_x[:, k, c]) for c in range(3)], axis=1)
        d = np.linalg.norm(simx - rx, axis=1)
        rows.append({"id": v, "from_s": round(float(t_start[k]), 2), "to_s": round(float(t_end[k]), 2),
                     "setpoints": len(spt[k]), "rms_m": float(np.sqrt(np.mean(d**2))), "max_m": float(d.max()),
                     "final_m": float(d[-1])})
    return {"vehicles": rows, "wind_ned": list(wind_ned), "rate_hz": rate_hz, "model": dict(model or {})}


def print_report(flog: FlightLog, rep: dict[str, Any], files: list[Path]) -> None:
    """What ``mbc-gcs replay LOGDIR`` prints: the metrics rebuilt from the log, per vehicle, events, the tlog."""
    from rich.console import Console
    from rich.table import Table

    con = Console()
    con.print(f"[bold]{rep.get('mission', '?')}[/bold]  {flog.path}")
    con.print(f"log: {rep['end']}" + (f", {rep['iterations']} of {rep.get('planned_iterations')} iterations"
                                      if rep.get("planned_iterations") else ""))
    for p in rep["problems"]:
        con.print(f"[yellow]note:[/yellow] {p}")
    m = rep.get("metrics")
    if m:
        t = Table(title="metrics rebuilt from the log")
        t.add_column("metric")
        t.add_column("value", justify="right")
        for label, k in REPORT_ROWS:
            t.add_row(label, fmt(m.get(k)))
        con.print(t)
        if flog.summary:
            differ = [k for k, v in m.items() if k in flog.summary and flog.summary[k] != v]
            con.print("identical to summary.json" if not differ else f"[yellow]differs from summary.json:[/yellow] {', '.join(differ)}")
    pvf = rep.get("plan_vs_flight")
    if pvf:
        con.print("[bold]plan vs flight[/bold] (the mission planned offline, same seed):")
        for line in pvf["lines"]:
            con.print(f"  {line}")
    if rep.get("vehicles"):
        t = Table(title="per vehicle")
        for c in ("id", "tracking mean [m]", "tracking p95 [m]", "tracking max [m]", "path [m]", "active at end", "final state"):
            t.add_column(c, justify="right")
        for v in rep["vehicles"]:
            t.add_row(str(v["id"]), fmt(v["tracking_mean_m"], 3), fmt(v["tracking_p95_m"], 3), fmt(v["tracking_max_m"], 3),
                      f"{v['path_m']:.1f}", "yes" if v["active_at_end"] else "no", str(v.get("final_state") or "-"))
        con.print(t)
    events = rep.get("events") or []
    if events:
        con.print(f"events ({len(events)}):")
        for e in events[:12]:
            con.print(f"  {e.get('t', 0):8.1f}  {e.get('event')}  " + " ".join(f"{k}={v}" for k, v in e.items() if k not in ("t", "event")))
        if len(events) > 12:
            con.print(f"  ... {len(events) - 12} more in report.json")
    if rep.get("tlog"):
        con.print(tlog_table(rep["tlog"], flog.ids))
    if files:
        con.print("wrote " + ", ".join(str(f) for f in files))


REPORT_ROWS = (
    ("J final / J_opt", "j_ratio"), ("J final [m^2]", "j_final"), ("J_opt [m^2]", "j_opt"),
    ("converged within 5 % at iteration", "converged_iteration_5pct"),
    ("converged within 1 % at iteration", "converged_iteration_1pct"), ("mean path per vehicle [m]", "mean_path_m"),
    ("straight-line bound [m]", "path_lower_bound_m"), ("path / bound", "path_ratio"),
    ("min separation [m]", "min_separation_m"), ("separation violations", "separation_violations"),
    ("obstacle violations", "obstacle_violations"), ("geofence violations", "geofence_violations"),
)
"""The metrics ``replay`` prints: (label with units, key)."""


def tlog_table(tl: dict[str, Any], ids: list[int], gcs_sysid: int = GCS_SYSID) -> Any:
    """flight.tlog's packet counts as a table: one row per MAVLink system id, who it is."""
    from rich.table import Table

    counts = tl["packets_by_sysid"]
    total = sum(counts.values())
    t = Table(title=f"flight.tlog: {total} packets, {tl['bytes']} bytes" + (f", {tl['bad_frames']} bad frames" if tl["bad_frames"] else ""))
    for c in ("system id", "who", "packets", "share"):
        t.add_column(c, justify="right" if c != "who" else "left")
    for sid, n in sorted(counts.items(), key=lambda kv: int(kv[0])):
        who = "ground station" if int(sid) == gcs_sysid else f"vehicle {sid}" if int(sid) in ids else "other"
        t.add_row(str(sid), who, str(n), f"{100.0 * n / total:.1f} %" if total else "-")
    return t


def refly_table(res: dict[str, Any], wind_ned: Any, model: dict[str, float]) -> Any:
    """``replay --refly``'s result as a rich table: the model against the recorded flight."""
    from rich.table import Table

    t = Table(title=f"re-flown with the recorded set-points (wind {list(wind_ned)} m/s NED"
                    + (f", {model}" if model else "") + "): model vs recorded")
    for c in ("vehicle", "from [s]", "to [s]", "set-points", "RMS [m]", "max [m]", "at the end [m]"):
        t.add_column(c, justify="right")
    for v in res["vehicles"]:
        t.add_row(str(v["id"]), f"{v['from_s']:.1f}", f"{v['to_s']:.1f}", str(v["setpoints"]), f"{v['rms_m']:.2f}",
                  f"{v['max_m']:.2f}", f"{v['final_m']:.2f}")
    return t


def runs_table(rows: list[dict[str, Any]], folder: str) -> Any:
    """``mbc-gcs logs``: the runs of a folder (:func:`list_runs`) as a rich table; run names are
    never cut (they are what ``replay`` takes)."""
    from rich.table import Table

    t = Table(title=f"runs in {folder}")
    width = max([len(r["run"]) for r in rows] + [3])
    t.add_column("run", no_wrap=True, min_width=width)
    t.add_column("mission", no_wrap=True)
    for c in ("agents", "iterations", "wall time", "mission time"):
        t.add_column(c, justify="right", no_wrap=True)
    t.add_column("outcome")
    for r in rows:
        t.add_row(r["run"], str(r["mission"]), str(r["agents"] or "-"), str(r["iterations"] or "-"),
                  _duration(r["duration_s"]), _duration(r.get("mission_s")), r["outcome"])
    return t


def _duration(s: float | None) -> str:
    """A duration with its unit: '42.1 s', '3 min 05 s', '1 h 02 min'."""
    if s is None or not math.isfinite(s):
        return "-"
    if s < 60:
        return f"{s:.1f} s"
    if s < 3600:
        return f"{int(s // 60)} min {int(s % 60):02d} s"
    return f"{int(s // 3600)} h {int(s % 3600 // 60):02d} min"
