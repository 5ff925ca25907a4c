"""The plan against the flight under the vehicles' speed limits (issue 17): `mbc-gcs plan` and
`mbc-gcs fly --dry-run` of the same missions the way a user runs them, the flight with the
ramped set-points (the default) and with the target alone (`--no-feedforward`). Records when
each first gets within 5 % of J_opt, the ratio flight / plan, J/J_opt, the path ratio, the
speed limits used and the wall time.

    python bench/caps.py [--missions 9agents 4agents] [--name NAME]

Writes bench/results/<NAME>.json (default caps).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
KEYS = ("converged_iteration_5pct", "j_ratio", "path_ratio", "min_separation_m", "speed_limits", "step_caps_m")


def _run(args: list[str], out: Path) -> dict[str, object]:
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, "-m", "mbc_gcs", *args], capture_output=True, text=True, cwd=ROOT, timeout=1800)
    wall = time.monotonic() - t0
    found = sorted(out.rglob("summary.json"))
    if p.returncode != 0 or not found:
        return {"exit": p.returncode, "error": (p.stderr or p.stdout)[-2000:]}
    s = json.loads(found[-1].read_text())
    return {"wall_s": round(wall, 1), **{k: s.get(k) for k in KEYS}}


def one(name: str) -> dict[str, object]:
    mission = str(ROOT / "missions" / f"{name}.yaml")
    row: dict[str, object] = {"mission": name}
    with tempfile.TemporaryDirectory() as tmp:
        row["plan"] = _run(["plan", mission, "--out", f"{tmp}/plan", "--no-plots"], Path(tmp) / "plan")
        row["flight"] = _run(["fly", "--dry-run", mission, "--no-tui", "--logs", f"{tmp}/ff"], Path(tmp) / "ff")
        row["flight_no_feedforward"] = _run(["fly", "--dry-run", mission, "--no-tui", "--no-feedforward", "--logs", f"{tmp}/nf"],
                                            Path(tmp) / "nf")
    pc = row["plan"].get("converged_iteration_5pct")  # type: ignore[attr-defined]
    for key in ("flight", "flight_no_feedforward"):
        fc = row[key].get("converged_iteration_5pct")  # type: ignore[attr-defined]
        row[f"{key}_over_plan"] = round(fc / pc, 3) if isinstance(fc, int) and isinstance(pc, int) and pc else None
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--missions", nargs="+", default=["9agents", "4agents"])
    ap.add_argument("--name", default="caps")
    args = ap.parse_args()
    rows = []
    for name in args.missions:
        row = one(name)
        print(json.dumps(row), flush=True)
        rows.append(row)
    write(args.name, {"runs": rows})


if __name__ == "__main__":
    main()
