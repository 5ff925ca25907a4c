"""The figures the README and docs/missions.md show, regenerated from the current code.

    python bench/readme_figures.py

Runs `mbc-gcs plan missions/tower.yaml` and `mbc-gcs compare --mission missions/tower.yaml
--variants bc pbc mbc lloyd --seeds 5` into a temporary folder and copies the figures to docs/figures/
(and the comparison table to docs/figures/tower-compare.md). Then, for the non-convex missions of
docs/algorithm.md section 6, one top view per mission: MBC under the straight-line metric beside
MBC under the geodesic metric with relocation (docs/figures/<mission>-geodesic.png).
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
                        "--seeds", "5", "--out", str(t / "cmp")], check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
        for name in ("topview.png", "convergence.png"):
            shutil.copy(t / "plan" / name, OUT / f"tower-{name}")
        shutil.copy(t / "cmp" / "compare.png", OUT / "tower-compare.png")
        shutil.copy(t / "cmp" / "compare.md", OUT / "tower-compare.md")
    for name in ("wall-gap", "u-building", "l-street", "row"):
        family_figure(name)
    print(f"wrote {OUT}")


def family_figure(name: str) -> None:
    """Straight-line MBC beside geodesic MBC with relocation on one mission, seed 0, both
    measured by the geodesic J against the geodesic J_opt."""
    import numpy as np

    from mbc_gcs import style
    from mbc_gcs.engine import build_grid
    from mbc_gcs.mission import derive, load_mission
    from mbc_gcs.planner import run_plan
    from mbc_gcs.plots import draw_topview

    base = load_mission(ROOT / "missions" / f"{name}.yaml")
    geo = derive(base, {"controller.metric": "geodesic"})
    straight = derive(base, {"controller.metric": "euclidean"})
    g = run_plan(geo, seed=0, reference=False)
    s = run_plan(straight, seed=0, reference=False)
    grid = build_grid(geo)
    j_s = grid.value(s.run.history[-1][:, :2]) / grid.total_mass / g.jopt.value
    plt = style.plt()
    d = base.domain
    aspect = (d.max[1] - d.min[1]) / (d.max[0] - d.min[0])
    fig, axes = plt.subplots(1, 2, figsize=(13.0, float(np.clip(5.4 * aspect + 1.6, 3.4, 7.5))), dpi=110)
    seen: set[str] = set()
    # the straight-line run drawn with the geodesic cells too: J is measured that way in both panels
    s.mission = geo
    proxies = draw_topview(axes[0], s, seen)
    draw_topview(axes[1], g, seen)
    axes[0].set_title(f"straight-line MBC: J/J_opt {j_s:.3f} (geodesic)", fontsize=10)
    moves = len(g.run.relocations)
    axes[1].set_title(f"geodesic MBC, {moves} relocation{'s' if moves != 1 else ''}: J/J_opt {g.metrics['j_ratio']:.3f}",
                      fontsize=10)
    fig.suptitle(f"{base.display_name}: {base.description}", fontsize=10)
    axes[1].legend(handles=style.handles(axes[0]) + proxies, fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0),
                   borderaxespad=0)
    style.save(fig, OUT / f"{name}-geodesic.png")


if __name__ == "__main__":
    main()
