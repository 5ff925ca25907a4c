"""Per-agent trajectories as a table (``trajectories.csv``), from a plan or from a flight's log.

One row per agent per step: where the agent was, the target it was given, and the team's J at
that step. Columns (units in the names):

``step``: 0, 1, ... over the whole run; ``phase``: ``climb`` (dimension 2's take-off, before the
coverage controller), ``coverage`` or ``final`` (the positions after the last iteration, no
target); ``iteration``: the controller's iteration (empty during the climb); ``t_s``: mission
time (a plan: step x iteration period, the time the plan assumes; a flight: the log's clock);
``id``; ``active`` (1 or 0); ``x_m, y_m, z_m``: position [m, ENU from the mission origin; a
flight: measured]; ``target_x_m, target_y_m, target_z_m``: the commanded position; ``j_m2``: J
with the altitude term at that step [m^2]; ``j_ratio``: J / J_opt.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # pragma: no cover
    from .planner import PlanResult
    from .replay import FlightLog

__all__ = ("COLUMNS", "flight_rows", "plan_rows", "write_trajectories")

COLUMNS = ("step", "phase", "iteration", "t_s", "id", "active", "x_m", "y_m", "z_m",
           "target_x_m", "target_y_m", "target_z_m", "j_m2", "j_ratio")


def _num(v: float | None, digits: int = 4) -> str:
    if v is None or not math.isfinite(v):
        return ""
    return f"{v:.{digits}f}".rstrip("0").rstrip(".") if digits else str(int(v))


def _g(v: float | None) -> str:
    return "" if v is None or not math.isfinite(v) else repr(float(v))


def _row(step: int, phase: str, iteration: int | None, t_s: float, aid: int, active: bool, pos: Sequence[float],
         target: Sequence[float] | None, j: float | None, jopt: float | None) -> list[str]:
    tgt = ["", "", ""] if target is None else [_num(float(c)) for c in target]
    ratio = j / jopt if j is not None and jopt else None
    return [str(step), phase, "" if iteration is None else str(iteration), _num(t_s, 3), str(aid), "1" if active else "0",
            *(_num(float(c)) for c in pos), *tgt, _g(j), _g(ratio)]


def plan_rows(result: PlanResult) -> Iterator[list[str]]:
    """The rows of a plan's ``trajectories.csv`` (perfect tracking: each target is the next position)."""
    run = result.run
    hist = run.history
    ids = [a.id for a in result.mission.agent_list()]
    period = result.mission.timing.iteration_period_s
    jo = result.jopt.value
    last = len(hist) - 1
    for k in range(len(hist)):
        climb = k < run.climb_steps
        it = None if climb else k - run.climb_steps
        phase = "climb" if climb else ("final" if k == last else "coverage")
        j = None if it is None else float(run.j[it])
        for n, aid in enumerate(ids):
            yield _row(k, phase, it, k * period, aid, True, hist[k, n], None if k == last else hist[k + 1, n], j, jo)


def flight_rows(log: FlightLog, jopt: float | None, j_final: float | None = None) -> Iterator[list[str]]:
    """The rows of a flight's ``trajectories.csv``: measured positions and commanded targets from
    ``iterations.jsonl``, then the final record's positions (when the log has one)."""
    ids = log.ids
    step = 0
    for rec in log.records:
        active = set(rec["active"])
        j = float(rec["j"]) + float(rec["j_alt"])
        for n, aid in enumerate(ids):
            yield _row(step, "coverage", int(rec["iteration"]), float(rec["t"]), aid, aid in active,
                       rec["measured_enu"][n], rec["commanded_enu"][n], j, jopt)
        step += 1
    if log.final is not None and log.records:
        active = set(log.records[-1]["active"])
        for n, aid in enumerate(ids):
            yield _row(step, "final", len(log.records), float(log.final["t"]), aid, aid in active,
                       log.final["measured_enu"][n], None, j_final, jopt)


def write_trajectories(path: Path, rows: Iterable[Sequence[Any]]) -> Path:
    """Write ``trajectories.csv`` (a header of :data:`COLUMNS`, then ``rows``); returns ``path``."""
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(COLUMNS)
        w.writerows(rows)
    return path
