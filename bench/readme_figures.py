"""The figures the README and docs/missions.md show, regenerated from the current code.

    python bench/readme_figures.py

Runs `mbc-gcs plan missions/tower.yaml` and `mbc-gcs compare --mission missions/tower.yaml
--variants bc pbc mbc lloyd --seeds 3` into a temporary folder and copies the figures to docs/figures/
(and the comparison table to docs/figures/tower-compare.md).
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "docs" / "figures"


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        t = Path(tmp)
        cli = [sys.executable, "-m", "mbc_gcs"]
        subprocess.run([*cli, "plan", "missions/tower.yaml", "--out", str(t / "plan")], check=True, cwd=ROOT,
                       stdout=subprocess.DEVNULL)
        subprocess.run([*cli, "compare", "--mission", "missions/tower.yaml", "--variants", "bc", "pbc", "mbc", "lloyd",
                        "--seeds", "3", "--out", str(t / "cmp")], check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
        for name in ("topview.png", "convergence.png"):
            shutil.copy(t / "plan" / name, OUT / f"tower-{name}")
        shutil.copy(t / "cmp" / "compare.png", OUT / "tower-compare.png")
        shutil.copy(t / "cmp" / "compare.md", OUT / "tower-compare.md")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
