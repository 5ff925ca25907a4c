"""``mbc-gcs compare``: the thesis's Tables 4.2 and 4.3 reproduced side by side, and the variants
compared on any mission (``compare --mission``).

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

__all__ = ("THESIS", "VARIANTS", "fig_mission_compare", "fig_thesis_compare", "run_compare", "run_mission_compare", "thesis_mission")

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
    from .style import save

    save(fig_thesis_compare(rows), path)


def fig_thesis_compare(rows: list[dict[str, Any]]) -> Any:
    """Wall time, convergence and path against the thesis's, per case."""
    import numpy as np

    from . import style
    from .style import tag

    plt = style.plt()
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.2), dpi=110)
    labels = [f"{r['dimension']}D N={r['agents']}" for r in rows]
    xs = np.arange(len(rows))
    w = 0.38

    def bars(ax: Any, values: list[float], offset: float, kind: str, label: str, seen: set[str], color: str) -> None:
        for b in ax.bar(xs + offset, values, w, color=color):
            tag(b, kind, label, seen)

    th = [r["thesis"] or {} for r in rows]
    panels = (("time_s", "wall_s", "wall time [s] (log)", "thesis (MATLAB)", "mbc-gcs"),
              ("convergence", "convergence_5pct", "convergence [iterations]", "thesis", "mbc-gcs (within 5 %)"),
              ("path_m", "mean_path_m", "mean path per agent [m]", "thesis", "mbc-gcs"))
    for ax, (tk, ok, ylabel, tl, ol) in zip(axes, panels):
        seen: set[str] = set()
        bars(ax, [t.get(tk, np.nan) for t in th], -w / 2, "thesis", tl, seen, "tab:gray")
        bars(ax, [r[ok] for r in rows], w / 2, "ours", ol, seen, "tab:blue")
        if tk == "convergence":
            tag(ax.scatter(xs + w / 2, [r["lloyd_convergence_5pct"] for r in rows], color="k", marker="_", s=200, zorder=3),
                "lloyd", "Lloyd, same caps", seen)
        if tk == "time_s":
            ax.set_yscale("log")
        ax.set_ylabel(ylabel)
        ax.set_xlabel("case (dimension, agents)")
        ax.set_xticks(xs)
        ax.set_xticklabels(labels, rotation=30, fontsize=8)
        style.legend(ax)
        ax.grid(True, axis="y", alpha=0.3)
    fig.suptitle("Thesis Tables 4.2 / 4.3 vs mbc-gcs (medians over seeds)")
    return fig


# -- any mission: the variants side by side ---------------------------------------------------
VARIANTS = ("bc", "pbc", "mbc", "lloyd")


def run_mission_compare(
    mission: Mission,
    variants: Sequence[str],
    seeds: int,
    out: Path,
    progress: Callable[[str, int, int], None] | None = None,
) -> tuple[str, list[Path], list[dict[str, Any]]]:
    """Plan ``mission`` with every variant over seeds 0..seeds-1, each with its own defaults for
    the fields the file leaves out; one J_opt for the whole table (the best of the restarted
    Lloyd runs and every run's end). Writes ``compare.md``, ``compare.json`` and ``compare.png``
    (J/J_opt - 1 over iterations: median and range per variant) to ``out``.

    Returns the markdown table, the files written and the rows.
    """
    import numpy as np

    from .engine import build_grid
    from .metrics import j_opt
    from .mission import derive
    from .planner import history_metrics, run_trace, tuning

    grid = build_grid(mission)
    traces: dict[str, list[Any]] = {}
    missions: dict[str, Mission] = {}
    total = len(variants) * seeds
    done = 0
    for v in variants:
        mv = derive(mission, {"controller.variant": v})
        missions[v] = mv
        traces[v] = []
        for seed in range(seeds):
            traces[v].append(run_trace(mv, seed=seed, grid=grid, label=v))
            done += 1
            if progress:
                progress("compare", done, total)
    nc = grid.n
    finals = [tr.history[-1][:, :nc] for v in variants for tr in traces[v]]
    jo = j_opt(grid, mission.n_agents, extra_starts=finals).value
    rows: list[dict[str, Any]] = []
    for v in variants:
        mv = missions[v]
        iters = mv.controller.iterations
        runs = []
        for seed, tr in enumerate(traces[v]):
            met = history_metrics(mv, tr.history, tr.j, jo)
            runs.append({"seed": seed, **met, "safety_holds": tr.held, "per_iteration_ms": 1e3 * tr.wall_s / iters,
                         "k_effective": tr.k_effective, "warnings": tr.warnings})
        ratios = [r["j_ratio"] for r in runs]
        rows.append({
            "variant": v, "seeds": seeds, "iterations": iters,
            "j_ratio": _median(ratios, 0.0), "j_ratio_min": min(ratios), "j_ratio_max": max(ratios),
            "convergence_5pct": _median([r["converged_iteration_5pct"] for r in runs], iters + 1),
            "convergence_1pct": _median([r["converged_iteration_1pct"] for r in runs], iters + 1),
            "reached_5pct": sum(r["converged_iteration_5pct"] is not None for r in runs),
            "mean_path_m": _median([r["mean_path_m"] for r in runs], 0.0),
            "path_ratio": _median([r["path_ratio"] or 0.0 for r in runs], 0.0),
            "safety_holds": _median([r["safety_holds"] for r in runs], 0.0),
            "violations": sum(r["separation_violations"] + r["obstacle_violations"] + r["geofence_violations"] for r in runs),
            "per_iteration_ms": _median([r["per_iteration_ms"] for r in runs], 0.0),
            "k_effective": runs[0]["k_effective"],
            "warnings": sum(len(r["warnings"]) for r in runs),
            "tuning": tuning(mv),
            "runs": runs,
            "j_ratio_series": [[float(x) for x in np.asarray(tr.j) / jo] for tr in traces[v]],
        })
    md = _mission_markdown(mission, rows, jo)
    out.mkdir(parents=True, exist_ok=True)
    files = [out / "compare.md", out / "compare.json", out / "compare.png"]
    files[0].write_text(md + "\n")
    files[1].write_text(json.dumps({"mission": mission.display_name, "mission_file": mission.source, "j_opt": jo,
                                    "rows": rows}, indent=1) + "\n")
    from .style import save

    save(fig_mission_compare(mission, rows), files[2])
    return md, files, rows


def _tuning_text(t: dict[str, Any], variant: str = "mbc") -> str:
    parts = []
    keys: tuple[tuple[str, str], ...] = (("deadband_m", "dead-band"), ("smoothing", "s"), ("gains.step_gain", "step_gain"),
                                         ("gains.c0", "c0"), ("anneal", "anneal"), ("lookahead", "lookahead"))
    if variant == "lloyd":  # Lloyd has no probe, no smoothing and no annealing
        keys = (("deadband_m", "dead-band"), ("gains.step_gain", "step_gain"), ("lookahead", "lookahead"))
    for key, short in keys:
        v = t[key]["value"]
        text = "off" if v is None else ("on" if isinstance(v, dict) else f"{v:g}")
        parts.append(f"{short} {text}" + ("*" if t[key]["from"] == "mission" else ""))
    return ", ".join(parts)


_NAMES = {"bc": "BC", "pbc": "PBC", "mbc": "MBC", "lloyd": "Lloyd"}


def _mission_markdown(mission: Mission, rows: list[dict[str, Any]], jo: float) -> str:
    lines = [
        f"{mission.display_name}: {mission.n_agents} agents, {rows[0]['iterations'] if rows else 0} iterations, "
        f"J_opt = {jo:.5g} m^2",
        "",
        "| variant | seeds | J / J_opt median [min - max] | within 5 % at [it] (seeds that got there) | within 1 % at [it] "
        "| mean path [m] | path / bound | safety holds | violations | per iteration [ms] | settings |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        big = r["iterations"] + 1

        def it(v: float, big: int = big) -> str:
            return "not reached" if v >= big else f"{v:.0f}"

        lines.append(
            f"| {_NAMES.get(r['variant'], r['variant'])} | {r['seeds']} "
            f"| {r['j_ratio']:.4f} [{r['j_ratio_min']:.4f} - {r['j_ratio_max']:.4f}] "
            f"| {it(r['convergence_5pct'])} ({r['reached_5pct']}/{r['seeds']}) | {it(r['convergence_1pct'])} "
            f"| {r['mean_path_m']:.1f} | {r['path_ratio']:.3f} | {r['safety_holds']:.0f} | {r['violations']} "
            f"| {r['per_iteration_ms']:.2f} | {_tuning_text(r['tuning'], r['variant'])} |"
        )
    lines.append("")
    lines.append(
        "Medians over seeds 0..n-1. Convergence: first iteration after which J stays within 5 % (1 %) of J_opt, the "
        "median counting seeds that never got there as not reached. Path / bound: mean distance flown over the mean "
        "straight line under the best start-to-end assignment. Safety holds: (iteration, agent) events where the "
        "safety filter held an agent. Settings: each variant's own defaults (docs/algorithm.md, 'Per-variant "
        "defaults'); * marks a value the mission file sets, used for every variant."
    )
    if any(r["warnings"] for r in rows):
        lines.append("")
        lines.append("Warnings (a configuration that cannot move): " + ", ".join(
            f"{_NAMES.get(r['variant'], r['variant'])} {r['warnings']}" for r in rows if r["warnings"]) + " (see compare.json).")
    return "\n".join(lines)


def fig_mission_compare(mission: Mission, rows: list[dict[str, Any]]) -> Any:
    """J / J_opt - 1 against the iteration per variant: the median over seeds and the range."""
    import numpy as np

    from . import style
    from .style import tag

    plt = style.plt()
    fig, ax = plt.subplots(figsize=(8, 4.8), dpi=110)
    seen: set[str] = set()
    for r in rows:
        series = np.array(r["j_ratio_series"], dtype=float)
        color = style.VARIANT_COLORS.get(r["variant"])
        x = np.arange(series.shape[1])
        band = ax.fill_between(x, style.excess(series.min(axis=0)), style.excess(series.max(axis=0)), color=color, alpha=0.18,
                               linewidth=0)
        tag(band, f"{r['variant']} range", f"{_NAMES.get(r['variant'], r['variant'])}: range over {r['seeds']} seeds", seen)
        (ln,) = ax.plot(x, style.excess(np.median(series, axis=0)), color=color, linewidth=1.5)
        tag(ln, f"{r['variant']} median", f"{_NAMES.get(r['variant'], r['variant'])}: median (final {r['j_ratio']:.4f})", seen)
    style.convergence_axis(ax, seen, "iteration t")
    ax.set_title(f"{mission.display_name}: {mission.n_agents} agents, variants compared (each with its own defaults)")
    style.legend(ax, loc="upper right", ncol=2)
    return fig
