"""The scalability study's tables and figures (docs/scaling.md), from the sweeps' results.

Reads the output folders of `mbc-gcs sweep` for studies/scaling.yaml, scaling-large.yaml,
reach-100.yaml and scaling-flights.yaml (those that exist), prints the markdown tables, writes the
figures to docs/figures/scaling-*.png and the aggregated figures to bench/results/scaling.json.

    mbc-gcs sweep studies/scaling.yaml            # and the other three
    python bench/scaling.py [--sweeps sweeps] [--merge]   # then paste the tables into docs/scaling.md

Also prints J_opt against the hexagonal bound: for a uniform density on a convex polygon of at most
six sides (the 200 m square), no N points do better than N regular hexagons of area A / N (Fejes
Toth's moment theorem), whose mean squared distance is 5 / (18 sqrt 3) A / N. J_opt above it by
a small margin that falls with N (the boundary's share) says the restarts found the optimum's
neighbourhood; J_opt far above it would say they did not.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from _common import write  # noqa: E402

from mbc_gcs.sweep import DRY_RUN_SPEEDUP, load_rows  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
FIG = ROOT / "docs" / "figures"
VARIANTS = ("bc", "pbc", "mbc", "lloyd")
HEX = 5.0 / (18.0 * math.sqrt(3.0))  # mean squared distance of a regular hexagon of unit area
AREA_M2 = 200.0 * 200.0


def ok(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [r for r in rows if r.get("status") == "ok"]


def complete_seeds(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The large study is run a slice at a time (--only). Per team size: every seed where each
    controller and dimension has the same seeds, else seed 0 alone (which every controller has),
    so that a table never puts one seed beside several."""
    out = []
    for n in sorted({r["agents.count"] for r in rows}):
        mine = [r for r in rows if r["agents.count"] == n]
        seeds: dict[tuple[Any, Any], set[int]] = {}
        for r in mine:
            seeds.setdefault((r["controller.variant"], r["controller.dimension"]), set()).add(r["controller.seed"])
        cells = {(v, d) for v in VARIANTS for d in (2, 3)}
        same = set(seeds) == cells and len({frozenset(s) for s in seeds.values()}) == 1
        out += mine if same else [r for r in mine if r.get("controller.seed") == 0]
    return out


def med(vals: list[Any]) -> float | None:
    v = [float(x) for x in vals if isinstance(x, int | float) and not isinstance(x, bool)]
    return statistics.median(v) if v else None


def conv_med(rows: list[dict[str, Any]], key: str) -> str:
    """Median convergence iteration; runs that never got there count as beyond the end."""
    vals = [r.get(key) for r in rows]
    reached = sum(v is not None for v in vals)
    if reached * 2 <= len(vals):
        return f"({reached}/{len(vals)})" if reached else "-"
    big = 10**9
    m = statistics.median([v if v is not None else big for v in vals])
    return f"{m:.0f}" + ("" if reached == len(vals) else f" ({reached}/{len(vals)})")


def f4(x: float | None) -> str:
    return "-" if x is None else f"{x:.4f}"


def f2(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"


def by(rows: list[dict[str, Any]], **want: Any) -> list[dict[str, Any]]:
    return [r for r in rows if all(r.get(k) == v for k, v in want.items())]


def scaling_tables(rows: list[dict[str, Any]], out: dict[str, Any]) -> None:
    ns = sorted({r["agents.count"] for r in rows})
    agg: dict[str, Any] = {}
    for dim in (3, 2):
        print(f"\n### {dim}D: J/J_opt median (max over seeds), iterations to 5 % / 2 % (median), path / bound\n")
        print("| N | " + " | ".join(v.upper() if v != "lloyd" else "capped Lloyd" for v in VARIANTS) + " |")
        print("|---|" + "---|" * len(VARIANTS))
        for n in ns:
            cells = []
            for v in VARIANTS:
                g = by(rows, **{"agents.count": n, "controller.dimension": dim, "controller.variant": v})
                if not g:
                    cells.append("-")
                    continue
                jr = [r["j_ratio"] for r in g]
                cells.append(f"{f4(med(jr))} ({max(jr):.3f}) / {conv_med(g, 'converged_iteration_5pct')} / "
                             f"{conv_med(g, 'converged_iteration_2pct')} / {f2(med([r['path_ratio'] for r in g]))}")
                agg[f"{dim}d/{n}/{v}"] = {
                    "runs": len(g), "j_ratio_median": med(jr), "j_ratio_max": max(jr), "j_ratio_min": min(jr),
                    "conv5_reached": sum(r.get("converged_iteration_5pct") is not None for r in g),
                    "conv2_reached": sum(r.get("converged_iteration_2pct") is not None for r in g),
                    "conv5_median": med([r.get("converged_iteration_5pct") for r in g]),
                    "conv2_median": med([r.get("converged_iteration_2pct") for r in g]),
                    "path_ratio_median": med([r["path_ratio"] for r in g]),
                    "per_iteration_ms_median": med([r["per_iteration_ms"] for r in g]),
                    "k_effective": sorted({r.get("k_effective") for r in g}),
                    "j_opt": med([r["j_opt"] for r in g]), "j_opt_restarts": med([r["j_opt_restarts"] for r in g]),
                }
            print(f"| {n} | " + " | ".join(cells) + " |")
    print("\n### Compute: ms per iteration (median; the run's engine wall time / iterations), K of MBC\n")
    print("| N | grid [m] | " + " | ".join(f"{v} 3D" for v in VARIANTS) + " | MBC 2D | K (MBC) |")
    print("|---|---|" + "---|" * (len(VARIANTS) + 2))
    for n in ns:
        g3 = {v: by(rows, **{"agents.count": n, "controller.dimension": 3, "controller.variant": v}) for v in VARIANTS}
        g2 = by(rows, **{"agents.count": n, "controller.dimension": 2, "controller.variant": "mbc"})
        grid = g3["mbc"][0]["controller.grid_m"] if g3["mbc"] else "-"
        ks = sorted({r.get("k_effective") for r in g3["mbc"]})
        print(f"| {n} | {grid} | " + " | ".join(f2(med([r["per_iteration_ms"] for r in g3[v]])) for v in VARIANTS)
              + f" | {f2(med([r['per_iteration_ms'] for r in g2]))} | {', '.join(map(str, ks))} |")
    print("\n### J_opt against the hexagonal bound (3D rows; the same grid as the runs)\n")
    print("| N | restarts | J_opt [m^2] | hexagonal bound [m^2] | ratio |")
    print("|---|---|---|---|---|")
    hexes = {}
    for n in ns:
        g = by(rows, **{"agents.count": n, "controller.dimension": 3})
        if not g:
            continue
        jo = min(r["j_opt"] for r in g)  # each run polishes its own end too: the best any run found
        bound = HEX * AREA_M2 / n
        hexes[str(n)] = {"j_opt": jo, "hex_bound": bound, "ratio": jo / bound}
        print(f"| {n} | {med([r['j_opt_restarts'] for r in g]):.0f} | {jo:.3f} | {bound:.3f} | {jo / bound:.4f} |")
    out["scaling"] = agg
    out["hex"] = hexes


def plots(agg: dict[str, Any], tag: str) -> list[Path]:
    """The two figures, from the aggregated figures (``scaling_tables``' "d/N/variant" entries)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def cell(dim: int, n: int, v: str) -> dict[str, Any] | None:
        return agg.get(f"{dim}d/{n}/{v}")

    ns = sorted({int(k.split("/")[1]) for k in agg})
    made = []
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    for ax, dim in zip(axes, (3, 2), strict=True):
        for v in VARIANTS:
            xs, ms, lo, hi = [], [], [], []
            for n in ns:
                c = cell(dim, n, v)
                if c:  # the excess over the optimum (log axis)
                    xs.append(n)
                    ms.append(max(c["j_ratio_median"] - 1.0, 1e-5))
                    lo.append(max(c["j_ratio_min"] - 1.0, 1e-5))
                    hi.append(max(c["j_ratio_max"] - 1.0, 1e-5))
            if xs:
                line = ax.plot(xs, ms, marker="o", label=v.upper() if v != "lloyd" else "capped Lloyd")[0]
                ax.fill_between(xs, lo, hi, color=line.get_color(), alpha=0.15)
        ax.axhline(0.02, color="k", lw=0.8, ls="--")
        ax.axhline(0.05, color="k", lw=0.8, ls=":")
        ax.text(ns[0] if ns else 4, 0.021, "2 %", fontsize=8)
        ax.text(ns[0] if ns else 4, 0.052, "5 %", fontsize=8)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("agents N")
        ax.set_title(f"{dim}D, 500 iterations (median; band: min-max over seeds)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("J / J_opt - 1 (floored at 1e-5)")
    axes[0].legend()
    fig.tight_layout()
    p = FIG / f"scaling-{tag}jratio.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    made.append(p)

    fig, ax = plt.subplots(figsize=(6, 4.2))
    for v in VARIANTS:
        pts = [(n, c["per_iteration_ms_median"]) for n in ns if (c := cell(3, n, v)) and c.get("per_iteration_ms_median")]
        if pts:
            ax.plot([n for n, _ in pts], [m for _, m in pts], marker="o", label=v.upper() if v != "lloyd" else "capped Lloyd")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("agents N")
    ax.set_ylabel("ms per iteration (3D)")
    ax.set_title("grid 2 m; 1 m from 100 agents; 0.5 m at 1,024", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    p = FIG / f"scaling-{tag}compute.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    made.append(p)
    return made


def with_set(rows: list[dict[str, Any]], folder: Path) -> list[dict[str, Any]]:
    """The rows with the study's fixed values (its ``set``, from the copy the sweep keeps in its
    folder) as columns where a row has none: a value that is no grid axis is not in the rows."""
    import yaml

    study = folder / "study.yaml"
    fixed = (yaml.safe_load(study.read_text()) or {}).get("set", {}) if study.exists() else {}
    return [{**fixed, **r} for r in rows]


def config(r: dict[str, Any]) -> tuple[Any, Any, Any]:
    """A reach study's controller setting: variant, codes (the default when not an axis), annealing."""
    return r["controller.variant"], r.get("controller.perturbation", "foldover"), r.get("controller.anneal")


def reach_table(rows: list[dict[str, Any]], out: dict[str, Any], name: str) -> None:
    n, its = rows[0]["agents"], rows[0]["iterations"]
    print(f"\n### {n:,} agents, 3D, {its:,} iterations: what reaches J/J_opt <= 1.02\n")
    print(f"| controller | step gain | J/J_opt at {its:,} (median, max) | iterations to 5 % | to 2 % (median, reached) | to 1 % "
          "| path / bound | ms per iteration |")
    print("|---|---|---|---|---|---|---|---|")
    agg = {}
    configs = []
    for r in rows:
        c = config(r)
        if c not in configs:
            configs.append(c)
    for var, pert, ann in configs:
        first = next(r for r in rows if config(r) == (var, pert, ann))
        # above 511 agents the codes give way to random signs unless max_hadamard_k lets them grow
        codes = pert if rows[0]["agents"] <= 511 else (
            "random signs, K = 20" if first.get("signs") == "rademacher" else f"{first.get('signs')}, K = {first.get('k_effective'):,}")
        label = "capped Lloyd" if var == "lloyd" else f"MBC, {codes}" + (", no annealing" if ann in (None, "null") else "")
        for gain in sorted({r["controller.gains.step_gain"] for r in rows}):
            g = [r for r in rows if config(r) == (var, pert, ann)
                 and r["controller.gains.step_gain"] == gain]
            if not g:
                continue
            jr = [r["j_ratio"] for r in g]
            print(f"| {label} | {gain:g} | {f4(med(jr))}, {max(jr):.4f} | {conv_med(g, 'converged_iteration_5pct')} | "
                  f"{conv_med(g, 'converged_iteration_2pct')} | {conv_med(g, 'converged_iteration_1pct')} | "
                  f"{f2(med([r['path_ratio'] for r in g]))} | {f2(med([r['per_iteration_ms'] for r in g]))} |")
            agg[f"{label}/{gain:g}"] = {"runs": len(g), "j_ratio_median": med(jr), "j_ratio_max": max(jr),
                                         "conv2": [r.get("converged_iteration_2pct") for r in g],
                                         "conv5": [r.get("converged_iteration_5pct") for r in g],
                                         "path_ratio_median": med([r["path_ratio"] for r in g])}
    out[name.replace("-", "_")] = agg


def speedup(r: dict[str, Any]) -> float:
    """The speed-up a dry run reached: the simulator's clock stands still (sim_lost_s) while the
    machine cannot keep up, so mission_s simulated seconds took (mission_s + lost) / asked."""
    asked = float(r.get("sim.speedup") or DRY_RUN_SPEEDUP)
    mission, lost = float(r.get("mission_s") or 0.0), float(r.get("sim_lost_s") or 0.0)
    return asked * mission / (mission + lost) if mission + lost > 0 else 0.0


def flights_table(rows: list[dict[str, Any]], out: dict[str, Any]) -> None:
    print("\n### Dry-run flights (3D MBC, 500 iterations, simulated PX4 vehicles over MAVLink), per run\n")
    print("| N | packet loss | seed | J/J_opt (telemetry) | 5 % at | 2 % at | path / bound | min separation [m] | "
          "violations (sep., obst., fence) | landed | wall [s] | speed-up reached (of the one asked) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    agg = []
    for r in sorted(rows, key=lambda r: (r["agents.count"], r["sim.packet_loss"], r["controller.seed"])):
        if r.get("status") != "ok":
            print(f"| {r['agents.count']} | {r['sim.packet_loss']:.0%} | {r['controller.seed']} | failed: {r.get('error')} |")
            continue
        viol = f"{r.get('separation_violations')}, {r.get('obstacle_violations')}, {r.get('geofence_violations')}"
        print(f"| {r['agents.count']} | {r['sim.packet_loss']:.0%} | {r['controller.seed']} | {f4(r.get('j_ratio'))} | "
              f"{r.get('converged_iteration_5pct') or '-'} | {r.get('converged_iteration_2pct') or '-'} | {f2(r.get('path_ratio'))} | "
              f"{f2(r.get('min_separation_m'))} | {viol} | {r.get('landed_all')} | {r.get('run_wall_s', 0):.0f} | "
              f"{speedup(r):.1f} |")
        agg.append({k: r.get(k) for k in ("agents.count", "sim.packet_loss", "controller.seed", "j_ratio", "converged_iteration_5pct",
                                          "converged_iteration_2pct", "path_ratio", "min_separation_m", "separation_violations",
                                          "obstacle_violations", "geofence_violations", "landed_all", "run_wall_s", "sim_lost_s",
                                          "mission_s", "exit_code")} | {"speedup_reached": speedup(r)})
    out["flights"] = agg


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sweeps", default=str(ROOT / "sweeps"), help="folder holding the studies' output folders")
    ap.add_argument("--merge", action="store_true",
                    help="keep bench/results/scaling.json's figures for what the sweeps here do not hold (a study run a "
                         "slice at a time, here or elsewhere): the tables print the sweeps here, the figures and the JSON "
                         "hold both")
    args = ap.parse_args()
    base = Path(args.sweeps)
    out: dict[str, Any] = {}
    FIG.mkdir(parents=True, exist_ok=True)
    small = ok(load_rows(base / "scaling")) if (base / "scaling").exists() else []
    large = complete_seeds(ok(load_rows(base / "scaling-large"))) if (base / "scaling-large").exists() else []
    both = small + large
    if both:
        scaling_tables(both, out)
    for name in ("reach-100", "reach-1024", "reach-1024-codes"):
        if (base / name).exists() and ok(load_rows(base / name)):
            reach_table(with_set(ok(load_rows(base / name)), base / name), out, name)
    if (base / "scaling-flights").exists():
        flights_table(load_rows(base / "scaling-flights"), out)
    if args.merge:
        kept = json.loads((ROOT / "bench" / "results" / "scaling.json").read_text())
        for section, figures in kept.items():
            if section == "machine":
                continue
            if isinstance(figures, dict):
                out[section] = {**figures, **out.get(section, {})}
            else:
                out.setdefault(section, figures)
    if out.get("scaling"):
        for p in plots(out["scaling"], ""):
            print(f"\nwrote {p.relative_to(ROOT)}")
    print(f"\nwrote {write('scaling', out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
