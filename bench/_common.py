"""Helpers shared by the benchmark scripts: machine description, overrides, JSON output."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parent / "results"


def machine() -> dict[str, Any]:
    """What the benchmark ran on."""
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import numpy

    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).parent).stdout.strip()
    except OSError:
        commit = ""
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": sys.version.split()[0],
        "numpy": numpy.__version__,
        "platform": platform.platform(),
        "commit": commit,
    }


def apply_overrides(raw: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply ``a.b.c=value`` overrides (values parsed as YAML) to raw mission data."""
    import yaml

    for item in overrides:
        key, _, value = item.partition("=")
        obj = raw
        parts = key.split(".")
        for p in parts[:-1]:
            obj = obj.setdefault(p, {})
        obj[parts[-1]] = yaml.safe_load(value)
    return raw


def spread_team(raw: dict[str, Any], n: int) -> dict[str, Any]:
    """The mission data ``raw`` (missions/9agents.yaml's) with ``n`` agents on a grid spread over
    the 200 m field's ground, separation shrunk to half their spacing where that is under 5 m
    (bench/compute.py's scaling rows)."""
    import math

    raw["agents"] = {"count": n, "layout": {"kind": "grid", "x": [5, 195], "y": [5, 195], "z": 0}}
    raw["safety"]["min_separation_m"] = min(5.0, 0.5 * 190 / max(1, math.ceil(math.sqrt(n)) - 1))
    return raw


def write(name: str, data: dict[str, Any]) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    data = {"machine": machine(), **data}
    path.write_text(json.dumps(data, indent=2) + "\n")
    return path


def deadlines(arrivals: list[Any], window: tuple[float, float], period_s: float) -> dict[str, Any]:
    """Set-point deadlines of one stream per vehicle over a window: a deadline is missed for every
    period a vehicle goes without a new set-point beyond half a period of grace (the window's
    edges count as gaps too; a vehicle with fewer than two set-points missed them all). Also the
    gaps between set-points (p50, p99, max) and the set-points per vehicle and second."""
    import numpy as np

    w0, w1 = window
    wall = w1 - w0
    gaps_all, counts, missed = [], [], 0
    for a in arrivals:
        t = np.array([x for x in a if w0 <= x <= w1])
        counts.append(len(t))
        if len(t) < 2:
            missed += int(wall / period_s)
            continue
        g = np.diff(np.concatenate([[w0], t, [w1]]))
        gaps_all.append(np.diff(t))
        missed += int(np.sum(np.maximum(0.0, np.ceil((g - 1.5 * period_s) / period_s))))
    gaps = np.concatenate(gaps_all) if gaps_all else np.array([np.nan])
    expected = len(arrivals) * wall / period_s
    return {"deadlines_met_pct": round(100.0 * (1.0 - missed / expected), 3), "missed": missed,
            "setpoints_per_vehicle_s": round(float(np.mean(counts)) / wall, 2),
            "gap_p50_ms": round(float(np.percentile(gaps, 50)) * 1e3, 2), "gap_p99_ms": round(float(np.percentile(gaps, 99)) * 1e3, 2),
            "gap_max_ms": round(float(np.max(gaps)) * 1e3, 2), "gaps": gaps}


def tracking_errors(run: Path) -> Any:
    """How far each vehicle was from its target one iteration after it was sent [m]: every
    agent at every pair of consecutive iterations of a flight log (iterations.jsonl) with the
    same vehicles in them, as one array (empty when there are none)."""
    import numpy as np

    recs = [json.loads(x) for x in (run / "iterations.jsonl").read_text().splitlines()]
    its = [r for r in recs if r.get("kind", "iteration") == "iteration"]
    err = [np.linalg.norm(np.array(b["measured_enu"]) - np.array(a["commanded_enu"]), axis=1)
           for a, b in zip(its[:-1], its[1:]) if len(a["commanded_enu"]) == len(b["measured_enu"])]
    return np.concatenate(err) if err else np.zeros(0)
