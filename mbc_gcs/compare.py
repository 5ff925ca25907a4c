"""``mbc-gcs compare``: the thesis's Tables 4.2 and 4.3 reproduced side by side.

The thesis setup: a 200 m box, agents start on the ground on a grid over x 75-125 m and
y 0-25 m, target altitude 200 m, 500 iterations. 2D is the thesis's baseline (climb first, then
planar MBC; its path includes the 200 m climb and its convergence counts from the end of the
climb); 3D climbs and covers at once.
"""

from __future__ import annotations

import json
import statistics
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from .mission import Mission, parse_mission
from .planner import run_plan

__all__ = ("THESIS", "run_compare", "thesis_mission")

THESIS: dict[tuple[int, int], dict[str, float]] = {
    # (N, dimension): wall time [s], convergence [iterations], mean path [m]  (Tables 4.2, 4.3)
    (4, 2): {"time_s": 1.9372, "convergence": 55, "path_m": 287.5983},
    (9, 2): {"time_s": 3.8622, "convergence": 100, "path_m": 287.0964},
    (16, 2): {"time_s": 14.4200, "convergence": 130, "path_m": 287.4820},
    (4, 3): {"time_s": 1088.0381, "convergence": 45, "path_m": 286.6854},
    (9, 3): {"time_s": 2046.0367, "convergence": 60, "path_m": 284.0383},
    (16, 3): {"time_s": 3762.6098, "convergence": 110, "path_m": 272.3628},
}
"""The thesis's figures (MATLAB, hardware unknown)."""


def thesis_mission(n: int, dimension: int, base: Mission | None = None) -> Mission:
    """The thesis setup for ``n`` agents in 2D or 3D, with the controller settings of ``base``
    (default: this project's defaults)."""
    raw: dict[str, Any] = {
        "fileversion": 1,
        "name": f"thesis-{n}agents-{dimension}d",
        "domain": {"min": [0, 0, 0], "max": [200, 200, 200]},
        "agents": {"count": n, "layout": {"kind": "grid", "x": [75, 125], "y": [0, 25], "z": 0}},
        "altitude": {"policy": "target", "target_m": 200},
        "safety": {"geofence": {"min": [-10, -10, 0], "max": [210, 210, 205]}, "geofence_margin_m": 5},
    }
    if base is not None:
        dumped = base.model_dump(by_alias=True, exclude={"source", "sha256"})
        raw["controller"] = dumped["controller"]
        alt = dumped["altitude"]
        alt.update({"policy": "target", "target_m": 200, "aoi_caps": [], "id_caps": []})
        raw["altitude"] = alt
        raw["safety"].update({k: v for k, v in dumped["safety"].items() if k != "geofence"})
    raw.setdefault("controller", {})
    raw["controller"] = dict(raw["controller"], dimension=dimension, iterations=500)
    return parse_mission(raw, source=f"<thesis {n} agents {dimension}D>")


def _median(values: Sequence[float | None], missing: float) -> float:
    return float(statistics.median([missing if v is None else v for v in values]))


def run_compare(
    agents: Sequence[int],
    seeds: int,
    out: Path,
    base: Mission | None = None,
    progress: Callable[[str, int, int], None] | None = None,
) -> tuple[str, list[Path]]:
    """Run every case, write ``compare.md``, ``compare.json`` and ``compare.png`` to ``out``.

    Returns the markdown table and the files written.
    """
    rows: list[dict[str, Any]] = []
    total = len(agents) * 2 * seeds
    done = 0
    for dim in (2, 3):
        for n in agents:
            mission = thesis_mission(n, dim, base)
            runs = []
            for seed in range(seeds):
                res = run_plan(mission, seed=seed)
                runs.append(res.metrics)
                done += 1
                if progress:
                    progress("compare", done, total)
            iters = mission.controller.iterations
            row = {
                "agents": n,
                "dimension": dim,
                "seeds": seeds,
                "wall_s": _median([r["wall_s"] for r in runs], 0.0),
                "convergence_5pct": _median([r["converged_iteration_5pct"] for r in runs], iters + 1),
                "convergence_1pct": _median([r["converged_iteration_1pct"] for r in runs], iters + 1),
                "lloyd_convergence_5pct": _median([r["lloyd_converged_iteration_5pct"] for r in runs], iters + 1),
                "mean_path_m": _median([r["mean_path_m"] for r in runs], 0.0),
                "path_ratio": _median([r["path_ratio"] for r in runs], 0.0),
                "j_ratio": _median([r["j_ratio"] for r in runs], 0.0),
                "local_minima": sum(1 for r in runs if r["j_ratio"] > 1.01),
                "climb_iterations": runs[0]["climb_iterations"],
                "violations": sum(
                    r["separation_violations"] + r["obstacle_violations"] + r["geofence_violations"] for r in runs
                ),
                "thesis": THESIS.get((n, dim)),
            }
            rows.append(row)
    md = _markdown(rows)
    out.mkdir(parents=True, exist_ok=True)
    files = [out / "compare.md", out / "compare.json", out / "compare.png"]
    files[0].write_text(md + "\n")
    files[1].write_text(json.dumps(rows, indent=2) + "\n")
    _plot(rows, files[2])
    return md, files


def _cell(v: float | None, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def _markdown(rows: list[dict[str, Any]]) -> str:
    lines = [
        "| D | N | thesis time [s] | ours [s] | speed-up | thesis conv. [it] | ours conv. 5 % [it] "
        "| Lloyd 5 % [it] | ours 1 % [it] | thesis path [m] | ours path [m] | path / bound | J / J_opt "
        "| local minima | violations |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        th = r["thesis"] or {}
        speed = th.get("time_s", 0) / r["wall_s"] if r["wall_s"] > 0 and th else None
        lines.append(
            f"| {r['dimension']}D | {r['agents']} | {_cell(th.get('time_s'), '.2f')} | {r['wall_s']:.3f} | "
            f"{_cell(speed, ',.0f')}x | {_cell(th.get('convergence'), '.0f')} | {r['convergence_5pct']:.0f} | "
            f"{r['lloyd_convergence_5pct']:.0f} | {r['convergence_1pct']:.0f} | {_cell(th.get('path_m'), '.1f')} | "
            f"{r['mean_path_m']:.1f} | {r['path_ratio']:.3f} | {r['j_ratio']:.4f} | "
            f"{r['local_minima']}/{r['seeds']} | {r['violations']} |"
        )
    lines.append("")
    lines.append(
        "Medians over seeds. 2D: climb first (not counted in its convergence; its "
        f"{rows[0]['climb_iterations'] if rows else 40} climb iterations are in the path), then planar MBC; "
        "3D: climb and cover at once, convergence counts the climb (J includes each agent's altitude "
        "error). Convergence: first iteration after which J stays within 5 % of J_opt. Local minima: "
        "seeds ending above 1.01 J_opt."
    )
    return "\n".join(lines)


def _plot(rows: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(1, 3, figsize=(13, 4), dpi=110)
    labels = [f"{r['dimension']}D N={r['agents']}" for r in rows]
    xs = np.arange(len(rows))
    w = 0.38
    th_t = [r["thesis"]["time_s"] if r["thesis"] else np.nan for r in rows]
    axes[0].bar(xs - w / 2, th_t, w, label="thesis (MATLAB)")
    axes[0].bar(xs + w / 2, [r["wall_s"] for r in rows], w, label="mbc-gcs")
    axes[0].set_yscale("log")
    axes[0].set_ylabel("wall time [s]")
    th_c = [r["thesis"]["convergence"] if r["thesis"] else np.nan for r in rows]
    axes[1].bar(xs - w / 2, th_c, w, label="thesis")
    axes[1].bar(xs + w / 2, [r["convergence_5pct"] for r in rows], w, label="mbc-gcs (5 %)")
    axes[1].scatter(xs + w / 2, [r["lloyd_convergence_5pct"] for r in rows], color="k", marker="_", s=200,
                    label="Lloyd, same caps", zorder=3)
    axes[1].set_ylabel("convergence [iterations]")
    th_p = [r["thesis"]["path_m"] if r["thesis"] else np.nan for r in rows]
    axes[2].bar(xs - w / 2, th_p, w, label="thesis")
    axes[2].bar(xs + w / 2, [r["mean_path_m"] for r in rows], w, label="mbc-gcs")
    axes[2].set_ylabel("mean path per agent [m]")
    for ax in axes:
        ax.set_xticks(xs)
        ax.set_xticklabels(labels, rotation=30, fontsize=8)
        ax.legend(fontsize=7)
        ax.grid(True, axis="y", alpha=0.3)
    fig.suptitle("Thesis Tables 4.2 / 4.3 vs mbc-gcs (medians over seeds)")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
