"""The flight log: one directory per flight with flight.tlog (every MAVLink frame both ways),
rejected.tlog (what came in and was dropped), iterations.jsonl (one record per MBC iteration,
enough for ``replay --verify`` to re-run the engine), the mission and summary.json."""

from __future__ import annotations

import json
import shutil
from collections import Counter
from contextlib import suppress
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from ..console import fmt
from ..engine import Engine
from ..limits import caps_summary
from ..metrics import j_opt
from ..mission import Mission
from ..planner import final_j, history_metrics, tuning
from ..tlog import TlogWriter
from .context import Events, Fleet, Outcome
from .options import REJECTED_TLOG_MAX_BYTES, TLOG_MAX_DELAY_S

__all__ = ("FlightRecorder", "summary", "summary_lines")


class FlightRecorder:
    """The log directory ``logs/<UTC stamp>-<mission>`` and the files written while flying."""

    def __init__(self, logs: Path, mission: Mission) -> None:
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
        self.dir = logs / f"{stamp}-{mission.display_name}"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.tlog = TlogWriter(self.dir / "flight.tlog", max_delay_s=TLOG_MAX_DELAY_S)
        self.jsonl = open(self.dir / "iterations.jsonl", "a", buffering=1)
        self._rejected: TlogWriter | None = None

    def keep_mission(self, mission: Mission) -> None:
        """The mission file as flown, and its hash."""
        if mission.source:
            with suppress(OSError):
                shutil.copyfile(mission.source, self.dir / "mission.yaml")
        (self.dir / "mission.sha256").write_text(f"{mission.sha256}\n")

    def record(self, rec: dict[str, Any]) -> None:
        """One line of iterations.jsonl (dropped once the log is closed)."""
        if not self.jsonl.closed:
            self.jsonl.write(json.dumps(rec) + "\n")

    def rejected(self, raw: bytes) -> None:
        """A dropped frame, into rejected.tlog (up to its cap)."""
        if self._rejected is None:
            self._rejected = TlogWriter(self.dir / "rejected.tlog")
        if self._rejected.bytes < REJECTED_TLOG_MAX_BYTES:
            self._rejected.write(raw, outgoing=False)

    def write_summary(self, out: dict[str, Any]) -> None:
        (self.dir / "summary.json").write_text(json.dumps(out, indent=2, default=float) + "\n")

    def close(self) -> None:
        self.tlog.close()
        if self._rejected is not None:
            self._rejected.close()
        self.jsonl.close()


def summary(mission: Mission, res: dict[str, Any] | None, *, dry_run: bool, fleet: Fleet, events: Events,
            outcome: Outcome, final_states: dict[str, str], stalled: bool, rejected: dict[str, Any],
            mission_s: float, sim_lost_s: float | None, done: bool, wall_s: float,
            agents: list[dict[str, Any]] | None = None, radio: dict[str, Any] | None = None,
            speed_source: dict[str, str] | None = None) -> dict[str, Any]:
    """summary.json: the metrics from telemetry (when the MBC loop ran), how it ended, what was
    rejected on the links, and the radio traffic (broadcast mode: the broadcasts and reports;
    ``agents`` and ``radio``: a broadcast-mode dry run's agents and shared channel)."""
    out: dict[str, Any] = {
        "mission": mission.display_name, "variant": mission.controller.variant, "dimension": mission.controller.dimension,
        "agents": len(fleet.ids), "iterations": len(res["j"]) if res else 0, "dry_run": dry_run,
    }
    if res is not None:
        hist = res["history"]
        engine: Engine = res["engine"]
        act = np.asarray(res["active"], dtype=bool)
        # the flown end polished too, as a plan's: a team that found a better minimum than the
        # restarts did is measured against that minimum, not reported below 1
        jo = j_opt(engine.grid, int(act.sum()), extra_starts=[hist[-1][act, : engine.nc]]).value
        jf, j_alt, _ = final_j(engine, hist[-1], act)
        out["seed"] = engine.seed
        out.update(history_metrics(mission, hist, list(res["j"]) + [jf + j_alt], jo))
        out["lloyd_converged_iteration_5pct"] = None
        out.update(caps_summary(engine.mission, speed_source))
    out.update({
        "wall_s": wall_s, "per_iteration_ms": None, "mission_s": round(mission_s, 3),
        # dry runs: simulated seconds the clock stood still because the machine fell behind
        "sim_lost_s": None if sim_lost_s is None else round(sim_lost_s, 3),
        "end_action": outcome.final_action, "end_action_done": done,
        "landed_all": all(fleet.on_ground(a) for a in fleet.reachable()),
        "stopped_by": outcome.stopped_by, "stop_detail": outcome.stop_detail, "aborted": outcome.abort,
        "lost": sorted(fleet.lost),
        "failsafe": events.vehicles("vehicle_failsafe"),
        "taken_by_operator": events.vehicles("vehicle_taken_by_operator"),
        "lagging": events.vehicles("lagging"),
        "controller_stalled": stalled,
        "rejected": rejected,
        "final_states": final_states,
        "final_positions_enu": {str(aid): None if (p := fleet.enu(aid)) is None else [round(float(c), 3) for c in p]
                                for aid in fleet.ids},
        "origins": {str(aid): None if (v := fleet.cache.vehicles.get(aid)) is None or v.origin is None else
                    {"source": v.origin_source, "lat_deg": round(v.origin.lat_deg, 7), "lon_deg": round(v.origin.lon_deg, 7),
                     "alt_m": round(v.origin.alt_m, 2)} for aid in fleet.ids},
        "events": events.items, "source": "telemetry",
        "tuning": tuning(mission, (res or {}).get("mode")),
        "warnings": [f"iteration {e['iteration']}: {e['text']}" for e in events.items if e["event"] == "no_motion"],
        "relocation": mission.relocation,
        # the same records as a plan's summary.json (the events say when each move arrived)
        "relocations": list(res["engine"].relocations) if res is not None and res.get("engine") is not None else [],
    })
    out.update(radio_summary(mission, res, agents, radio))
    return out


def radio_summary(mission: Mission, res: dict[str, Any] | None, agents: list[dict[str, Any]] | None,
                  radio: dict[str, Any] | None) -> dict[str, Any]:
    """The mode and what went over the radio: the median bytes the ground station sent per
    iteration (every message counted, once however many vehicles hear it), by message; in
    broadcast mode the overrides, the reports and the largest step mismatch."""
    down: list[Counter[str]] = list(res.get("downlink", [])) if res else []
    totals = sorted(sum(c.values()) for c in down)
    kinds = sorted({k for c in down for k in c})
    out: dict[str, Any] = {
        "mode": (res or {}).get("mode") or mission.controller.mode,
        "downlink_bytes_per_iteration": float(np.median(totals)) if totals else None,
        "downlink_bytes_by_message": {k: float(np.median([c.get(k, 0) for c in down])) for k in kinds},
    }
    gb = (res or {}).get("broadcast")
    if gb is not None:
        s = gb.summary()
        out["broadcast_overrides"] = sum(s["overrides_by_kind"].values())
        out["agent_step_mismatch_max_m"] = gb.mismatch_max_m if s["reports"].get("checked") else None
        out["broadcast"] = {**s, **({"agents": agents} if agents else {}), **({"radio": radio} if radio else {})}
    return out


SUMMARY_KEYS = ("j_ratio", "converged_iteration_5pct", "mean_path_m", "path_ratio", "min_separation_m",
                "separation_violations", "obstacle_violations", "geofence_violations", "end_action", "end_action_done",
                "landed_all", "wall_s")
"""What ``mbc-gcs fly`` prints of summary.json."""


def summary_lines(out: dict[str, Any], logdir: Path) -> list[str]:
    """The lines ``mbc-gcs fly`` prints at the end: the key figures, what was rejected, who stopped it, the log."""
    lines = [f"{k}: {fmt(out.get(k))}" for k in SUMMARY_KEYS]
    lines.append(f"mode: {out.get('mode')}, downlink {fmt(out.get('downlink_bytes_per_iteration'))} bytes per iteration")
    if out.get("mode") == "broadcast":
        b = out.get("broadcast") or {}
        lines.append(f"broadcast: {b.get('broadcasts')} sent, {out.get('broadcast_overrides')} overrides, reports "
                     f"{(b.get('reports') or {}).get('checked', 0)} checked, step mismatch max "
                     f"{fmt(out.get('agent_step_mismatch_max_m'))} m")
    # telemetry that came before a vehicle's first heartbeat is dropped as a matter of course: not shown
    shown = {who: {why: n for why, n in c.items() if why != "before_heartbeat"} for who, c in (out.get("rejected") or {}).items()}
    if any(shown.values()):
        lines.append("rejected: " + "; ".join(f"{who}: " + ", ".join(f"{why} {n}" for why, n in c.items())
                                              for who, c in shown.items() if c))
    if out.get("stopped_by"):
        lines.append(f"stopped by: {out['stopped_by']}" + (f" ({out['stop_detail']})" if out.get("stop_detail") else ""))
    lines.append(f"log: {logdir}")
    return lines
