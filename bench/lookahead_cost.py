"""Benchmark: what MBC's lookahead costs in compute (issue 17, "Paths").

Plans the thesis mission (`run_trace`, perfect tracking, 500 iterations) with the lookahead
(MBC's default) and without it (``controller.lookahead: null``, the controller alone), the two
arms alternating in one run, and the same mission with more agents on a grid over the ground
(as bench/compute.py's scaling rows). Per arm: the controller loop's wall time, and the path
ratio and 5 % convergence beside it.

    python bench/lookahead_cost.py [--reps 5] [--agents 100,1024] [--name lookahead_cost]

Writes bench/results/<NAME>.json.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path
from typing import Any

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import spread_team, write  # noqa: E402

from mbc_gcs.engine import Engine  # noqa: E402
from mbc_gcs.metrics import j_opt  # noqa: E402
from mbc_gcs.mission import Mission, derive, parse_mission  # noqa: E402
from mbc_gcs.planner import history_metrics, run_trace  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def thesis_mission(n: int | None = None) -> Mission:
    raw = yaml.safe_load((ROOT / "missions" / "9agents.yaml").read_text())
    if n is not None:
        spread_team(raw, n)
        raw["name"] = f"thesis-{n}"
    return parse_mission(raw, source="missions/9agents.yaml")


def arm(m: Mission, lookahead: bool, jo: float | None) -> dict[str, Any]:
    mm = m if lookahead else derive(m, {"controller.lookahead": None})
    tr = run_trace(mm, seed=0)
    row: dict[str, Any] = {"lookahead": lookahead, "wall_s": round(tr.wall_s, 4)}
    if jo is not None:
        met = history_metrics(mm, tr.history, tr.j, jo)
        row.update({"path_ratio": round(met["path_ratio"], 4), "converged_5pct": met["converged_iteration_5pct"],
                    "j_ratio": round(met["j_ratio"], 5)})
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--agents", default="100,1024", help="larger teams, one run per arm (comma-separated; empty: none)")
    ap.add_argument("--name", default="lookahead_cost")
    args = ap.parse_args()
    m = thesis_mission()
    jo = j_opt(Engine(m).grid, m.n_agents).value
    runs: list[dict[str, Any]] = []
    for rep in range(args.reps):
        for la in (False, True):
            row = {"agents": 9, "rep": rep, **arm(m, la, jo)}
            runs.append(row)
            print(row, flush=True)
    out: dict[str, Any] = {"thesis": runs}
    walls = {la: [r["wall_s"] for r in runs if r["lookahead"] is la] for la in (False, True)}
    out["thesis_median_s"] = {"plain": statistics.median(walls[False]), "lookahead": statistics.median(walls[True])}
    out["thesis_ratio"] = out["thesis_median_s"]["lookahead"] / out["thesis_median_s"]["plain"]
    print(out["thesis_median_s"], "ratio", round(out["thesis_ratio"], 2), flush=True)
    big = []
    for n in [int(a) for a in args.agents.split(",") if a]:
        mn = thesis_mission(n)
        for la in (False, True):
            row = {"agents": n, **arm(mn, la, None)}
            big.append(row)
            print(row, flush=True)
    out["teams"] = big
    print(write(args.name, out))


if __name__ == "__main__":
    main()
