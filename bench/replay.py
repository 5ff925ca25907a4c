"""Benchmark: `mbc-gcs replay` on a 9-agent, 500-iteration log (goal: the report in <= 5 s).

Flies `missions/9agents.yaml` as a dry run first (about 35 s) unless --log names an existing log
directory, then times, each in a fresh process (imports included, as a user would run it):
the report (`mbc-gcs replay LOGDIR`: read the log, rebuild the metrics, scan the tlog, three
plots, report.json), `--no-plots`, `--verify` and `--refly`. Three runs each; the median counts.

    python bench/replay.py [--log LOGDIR]

Writes bench/results/replay.json.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--log", help="an existing log directory (default: fly the 9-agent dry run first)")
    ap.add_argument("--runs", type=int, default=3)
    args = ap.parse_args()
    tmp = tempfile.mkdtemp()
    if args.log:
        logdir = Path(args.log)
    else:
        subprocess.run([sys.executable, "-m", "mbc_gcs", "fly", "--dry-run", str(ROOT / "missions/9agents.yaml"), "--no-tui",
                        "--logs", tmp], check=True, capture_output=True, cwd=ROOT)
        (logdir,) = list(Path(tmp).iterdir())
    lines = (logdir / "iterations.jsonl").read_text().splitlines()
    info = {"log": logdir.name, "iterations": sum(1 for line in lines if '"iteration"' in line),
            "agents": len(json.loads(lines[1])["measured_enu"]), "tlog_mb": round((logdir / "flight.tlog").stat().st_size / 1e6, 2)}
    print(info, flush=True)
    cases = {"report": [], "report --no-plots": ["--no-plots"], "verify": ["--verify"], "refly": ["--refly"]}
    rows = {}
    for name, extra in cases.items():
        times = []
        for _ in range(args.runs):
            t0 = time.perf_counter()
            proc = subprocess.run([sys.executable, "-m", "mbc_gcs", "replay", str(logdir), "--out", str(Path(tmp) / "rep"), *extra],
                                  capture_output=True, text=True, cwd=ROOT)
            times.append(time.perf_counter() - t0)
            if proc.returncode != 0:
                raise SystemExit(f"{name} failed: {proc.stderr[-500:]}")
        rows[name] = {"median_s": round(statistics.median(times), 3), "runs_s": [round(t, 3) for t in times]}
        print(name, rows[name], flush=True)
    print(write("replay", {**info, "cases": rows}))


if __name__ == "__main__":
    main()
