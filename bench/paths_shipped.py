"""Benchmark: what the lookahead and target-mode smoothing do to the shipped MBC missions
(issue 17, "Paths").

This plans every shipped mission whose controller is MBC (`run_trace`, perfect tracking, the
mission's own engine and safety filter, its own seed and iterations) with the lookahead on
(MBC's default) and off, and with each smoothing factor (target mode), and reports per mission
the first iteration after which J stays within 5 % of J_opt, J/J_opt at the end, the path ratio
and the plan's wall time.

    python bench/paths_shipped.py [--lookahead on,off] [--smoothing 0] [--name paths_shipped]

Writes bench/results/<NAME>.json.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write  # noqa: E402

from mbc_gcs.engine import Engine  # noqa: E402
from mbc_gcs.metrics import j_opt  # noqa: E402
from mbc_gcs.mission import derive, load_mission  # noqa: E402
from mbc_gcs.planner import history_metrics, run_trace  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--lookahead", default="on,off", help="arms: on (the default lookahead), off (null), comma-separated")
    ap.add_argument("--smoothing", default="0", help="smoothing factors (target mode), comma-separated")
    ap.add_argument("--name", default="paths_shipped")
    args = ap.parse_args()
    factors = [float(s) for s in args.smoothing.split(",")]
    arms = args.lookahead.split(",")
    rows: list[dict[str, Any]] = []
    for path in sorted((ROOT / "missions").glob("*.yaml")):
        base = load_mission(path)
        if base.controller.variant != "mbc":
            continue
        jo = j_opt(Engine(base).grid, len(base.agent_list())).value
        for arm in arms:
            for s in factors:
                changes: dict[str, Any] = {"controller.smoothing": s, "controller.smoothing_mode": "target"}
                if arm == "off":
                    changes["controller.lookahead"] = None
                m = derive(base, changes)
                tr = run_trace(m)
                met = history_metrics(m, tr.history, tr.j, jo)
                row = {"mission": path.name, "lookahead": arm, "smoothing": s, "converged_5pct": met["converged_iteration_5pct"],
                       "j_ratio": round(met["j_ratio"], 5), "path_ratio": round(met["path_ratio"], 4),
                       "violations": met["separation_violations"] + met["obstacle_violations"] + met["geofence_violations"],
                       "wall_s": round(tr.wall_s, 3)}
                rows.append(row)
                print(row, flush=True)
    print(write(args.name, {"arms": arms, "factors": factors, "rows": rows}))


if __name__ == "__main__":
    main()
