"""Benchmark: path length on a family of small missions, where the zig-zag of the perturbations
weighs most (issue 17, "Paths").

Each member is a plan (`run_trace`, perfect tracking, the mission's own engine and safety filter)
of 3D MBC to a target altitude: 3, 4 or 5 agents starting on the ground in a row along the south
edge of a W x H m site (60 x 40, 80 x 60, 40 x 40), climbing to 10, 20 or 30 m, seeds 1-3; a 1 m
grid, 300 iterations, the mission defaults otherwise (speed limits PX4's, step cap 5 m,
separation 3 m). Per member: the path ratio (mean path over the straight-line bound from the
starts to the final positions, matched by the optimal assignment), J/J_opt at the end and the
first iteration after which J stays within 5 % of J_opt.

    python bench/small_missions.py [--agents 3,4,5] [--seeds 1,2,3] [--smoothing S] [--no-lookahead]
                                   [--name small_missions]

``--smoothing S``: the controller's smoothing factor (target mode) instead of MBC's default (0).
``--no-lookahead``: every iteration's step flown (``controller.lookahead: null``) instead of MBC's
default lookahead.

Writes bench/results/<NAME>.json.
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write  # noqa: E402

from mbc_gcs.metrics import j_opt  # noqa: E402
from mbc_gcs.mission import parse_mission  # noqa: E402
from mbc_gcs.planner import history_metrics, run_trace  # noqa: E402

SITES = ((60, 40), (80, 60), (40, 40))
CLIMBS = (10, 20, 30)


def mission(n: int, w: float, h: float, climb: float, seed: int, lookahead: bool = True) -> Any:
    extra: dict[str, Any] = {} if lookahead else {"lookahead": None}
    return parse_mission({
        "fileversion": 1,
        "name": f"small-{n}-{w:g}x{h:g}-{climb:g}m",
        "domain": {"min": [0, 0, 0], "max": [w, h, climb + 10]},
        "density": {"default": 1.0},
        "agents": [{"id": i + 1, "start": [float(x), 0.0, 0.0]} for i, x in enumerate(np.linspace(0.3 * w, 0.7 * w, n))],
        "controller": {"variant": "mbc", "dimension": 3, "iterations": 300, "seed": seed, "grid_m": 1.0, **extra},
        "altitude": {"policy": "target", "target_m": climb},
        "safety": {"min_separation_m": 3.0, "geofence": {"min": [-5, -5, 0], "max": [w + 5, h + 5, climb + 10]},
                   "geofence_margin_m": 2},
    }, source="<small>")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agents", default="3,4,5")
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--smoothing", type=float, help="controller.smoothing (target mode) instead of the default")
    ap.add_argument("--no-lookahead", action="store_true", help="controller.lookahead: null")
    ap.add_argument("--name", default="small_missions")
    args = ap.parse_args()
    rows: list[dict[str, Any]] = []
    for n, (w, h), climb, seed in itertools.product([int(a) for a in args.agents.split(",")], SITES, CLIMBS,
                                                   [int(s) for s in args.seeds.split(",")]):
        m = mission(n, w, h, climb, seed, lookahead=not args.no_lookahead)
        tr = run_trace(m, smoothing=args.smoothing)
        jo = j_opt(tr_grid(m), n).value
        met = history_metrics(m, tr.history, tr.j, jo)
        row = {"agents": n, "site": f"{w}x{h}", "climb_m": climb, "seed": seed, "path_ratio": round(met["path_ratio"], 4),
               "j_ratio": round(met["j_ratio"], 5), "converged_5pct": met["converged_iteration_5pct"],
               "min_separation_m": round(met["min_separation_m"], 2), "wall_s": round(tr.wall_s, 3)}
        rows.append(row)
        print(row, flush=True)
    ratios = [r["path_ratio"] for r in rows]
    conv = [r["converged_5pct"] for r in rows if r["converged_5pct"] is not None]
    summary = {"members": len(rows), "path_ratio_median": statistics.median(ratios),
               "path_ratio_p90": float(np.percentile(ratios, 90)), "path_ratio_max": max(ratios),
               "converged_5pct_median": statistics.median(conv) if conv else None,
               "not_converged": len(rows) - len(conv),
               "by_agents": {str(n): statistics.median(r["path_ratio"] for r in rows if r["agents"] == n)
                             for n in sorted({r["agents"] for r in rows})},
               "by_climb": {str(c): statistics.median(r["path_ratio"] for r in rows if r["climb_m"] == c) for c in CLIMBS}}
    print(summary)
    summary["wall_s_total"] = round(sum(r["wall_s"] for r in rows), 2)
    print(write(args.name, {"smoothing": args.smoothing, "lookahead": not args.no_lookahead, "rows": rows, "summary": summary}))


def tr_grid(m: Any) -> Any:
    from mbc_gcs.engine import Engine

    return Engine(m).grid


if __name__ == "__main__":
    main()
