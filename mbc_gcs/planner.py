"""Offline runs of a mission (``mbc-gcs plan``): the engine on perfect-tracking agents.

:func:`run_plan` flies the mission's controller for its iterations with every agent reaching its
commanded position exactly, runs the Lloyd reference under the same caps, finds J_opt, and
returns the history and the metrics (:class:`PlanResult`); :func:`summary` makes the
``summary.json`` mapping. No I/O here besides the J_opt cache.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import __version__
from .console import fmt
from .engine import Engine, altitude_targets, build_grid
from .limits import caps_summary, step_caps
from .metrics import (
    JOpt,
    converged_iteration,
    j_opt,
    path_lengths,
    path_lower_bound,
    separation_stats,
    violations,
)
from .mission import Mission, flown_lookahead

__all__ = ("PlanResult", "RunTrace", "final_j", "history_metrics", "metrics_table", "run_plan", "run_trace", "summary",
           "tuning")

FloatArray = NDArray[np.float64]
Progress = Callable[[str, int, int], None]


@dataclass
class RunTrace:
    """One controller run on perfect-tracking agents."""

    variant: str
    history: FloatArray
    """Positions [m, ENU] at the start, after the climb (dimension 2) and after every
    iteration, shape (T_climb + T + 1, N, 3)."""
    climb_steps: int
    """Iterations spent in the vertical climb before the coverage controller (dimension 2)."""
    j: FloatArray
    """J + altitude term at iterations 0..T of the controller [m^2], shape (T + 1,)."""
    j_coverage: FloatArray
    """Coverage J alone at iterations 0..T [m^2], shape (T + 1,)."""
    sigma: list[FloatArray]
    a: FloatArray
    c: FloatArray
    held: int
    """(iteration, agent) events where the safety filter held an agent."""
    wall_s: float
    """Wall time of the controller loop [s]."""
    k_effective: int
    signs: str = "rademacher"
    """The signs actually used (foldover, hadamard, rademacher; none for Lloyd)."""
    final_mass: FloatArray = field(default_factory=lambda: np.zeros(0))
    warnings: list[str] = field(default_factory=list)
    """Warnings the engine gave (a configuration that cannot move), with their iteration."""
    relocations: list[dict[str, Any]] = field(default_factory=list)
    """Relocations the engine made (:attr:`Engine.relocations`)."""
    warm_s: float = 0.0
    """Wall time of compiling (or loading from numba's cache) the engine's kernels before the
    loop [s], once per process."""


def _climb(mission: Mission, x: FloatArray) -> list[FloatArray]:
    """The vertical climb to the target altitude under the step caps (dimension 2's take-off)."""
    up, down = step_caps(mission).vertical_m
    out = []
    zt = altitude_targets(mission, [a.id for a in mission.agent_list()], x)
    while np.any(np.abs(zt - x[:, 2]) > 1e-9):
        x = x.copy()
        x[:, 2] += np.clip(zt - x[:, 2], -down, up)
        out.append(x)
    return out


def run_trace(
    mission: Mission,
    *,
    variant: str | None = None,
    seed: int | None = None,
    grid: Any = None,
    progress: Progress | None = None,
    label: str = "run",
    smoothing: float | None = None,
) -> RunTrace:
    """Run one controller over the mission's iterations with perfect tracking."""
    eng = Engine(mission, seed=seed, variant=variant, grid=grid, smoothing=smoothing)
    x = np.array([a.start for a in mission.agent_list()], dtype=float)
    hist = [x]
    climb: list[FloatArray] = []
    if mission.controller.dimension == 2:
        climb = _climb(mission, x)
        hist.extend(climb)
        if climb:
            x = climb[-1]
    iters = mission.controller.iterations
    js: list[float] = []
    jc: list[float] = []
    sig: list[FloatArray] = []
    a_s: list[float] = []
    c_s: list[float] = []
    held = 0
    warnings: list[str] = []
    mass = np.zeros(0)
    every = max(1, iters // 100)
    w0 = time.perf_counter()
    eng.warm()  # compiled (or loaded from numba's cache) before the clock starts
    warm = time.perf_counter() - w0
    t0 = time.perf_counter()
    for it in range(iters):
        r = eng.step(x)
        js.append(r.j_total)
        jc.append(r.j)
        sig.append(r.sigma)
        a_s.append(r.a)
        c_s.append(r.c)
        held += len(r.safety.held)
        warnings.extend(f"iteration {it}: {e}" for e in r.events if e.startswith("no motion"))
        x = r.targets
        hist.append(x)
        if progress and (it + 1) % every == 0:
            progress(label, it + 1, iters)
    wall = time.perf_counter() - t0
    # J after the last step
    jf, j_alt, mass = final_j(eng, x)
    js.append(jf + j_alt)
    jc.append(jf)
    return RunTrace(
        variant=eng.variant,
        history=np.array(hist),
        climb_steps=len(climb),
        j=np.array(js),
        j_coverage=np.array(jc),
        sigma=sig,
        a=np.array(a_s),
        c=np.array(c_s),
        held=held,
        wall_s=wall,
        k_effective=eng.k,
        signs=eng.signs,
        final_mass=mass,
        warnings=warnings,
        relocations=list(eng.relocations),
        warm_s=warm,
    )


@dataclass
class PlanResult:
    """A planned mission: the run, the Lloyd reference, J_opt and the metrics."""

    mission: Mission
    seed: int
    run: RunTrace
    reference: RunTrace | None
    jopt: JOpt
    metrics: dict[str, Any]


def run_plan(
    mission: Mission,
    *,
    seed: int | None = None,
    reference: bool = True,
    progress: Progress | None = None,
    use_cache: bool = True,
) -> PlanResult:
    """Plan a mission: the controller run, the capped Lloyd reference, J_opt and metrics."""
    seed = mission.controller.seed if seed is None else seed
    grid = build_grid(mission)
    run = run_trace(mission, seed=seed, grid=grid, progress=progress, label=mission.controller.variant)
    ref = None
    if reference and mission.controller.variant != "lloyd":
        ref = run_trace(mission, variant="lloyd", seed=seed, grid=grid, progress=progress, label="lloyd reference")
    elif mission.controller.variant == "lloyd":
        ref = run
    nc = grid.n
    finals = [run.history[-1][:, :nc]] + ([ref.history[-1][:, :nc]] if ref is not None else [])

    def jprog(done: int, total: int) -> None:
        if progress:
            progress("J_opt (restarted Lloyd)", done, total)

    jo = j_opt(grid, mission.n_agents, extra_starts=finals, use_cache=use_cache, progress=jprog)
    metrics = _metrics(mission, run, ref, jo.value)
    return PlanResult(mission=mission, seed=seed, run=run, reference=ref, jopt=jo, metrics=metrics)


def final_j(engine: Engine, x: FloatArray, active: NDArray[np.bool_] | None = None) -> tuple[float, float, FloatArray]:
    """Coverage J, the altitude term [m^2] and the normalised cell masses of the (active) agents
    at positions ``x`` (shape (N, 3))."""
    sel = np.ones(len(x), dtype=bool) if active is None else np.asarray(active, dtype=bool)
    xa = x[sel]
    full = engine.grid.full_pass(xa[:, : engine.nc])
    mass = full.mass / engine.grid.total_mass
    zt = engine.z_targets(x)[sel]
    j_alt = float(np.sum(mass * (xa[:, 2] - zt) ** 2)) if engine.planar else 0.0
    return full.j / engine.grid.total_mass, j_alt, mass


def history_metrics(mission: Mission, hist: FloatArray, j: Any, jopt_value: float) -> dict[str, Any]:
    """The metrics a run's positions and J series give (plan and flight alike).

    Args:
        hist: positions at every iteration [m, ENU], shape (T + 1, N, 3).
        j: J (with the altitude term) at iterations 0..T [m^2].
        jopt_value: J_opt [m^2].
    """
    paths = path_lengths(hist)
    bound = path_lower_bound(hist[0], hist[-1])
    fence = mission.geofence_box()
    min_sep, sep_events = separation_stats(hist, mission.safety.min_separation_m)
    obst, fence_out = violations(
        hist,
        [(np.array(o.min), np.array(o.max)) for o in mission.obstacles],
        np.array(fence.min),
        np.array(fence.max),
    )
    return {
        "j_final": float(j[-1]),
        "j_opt": float(jopt_value),
        "j_ratio": float(j[-1] / jopt_value),
        "converged_iteration_5pct": converged_iteration(j, jopt_value, 0.05),
        "converged_iteration_2pct": converged_iteration(j, jopt_value, 0.02),
        "converged_iteration_1pct": converged_iteration(j, jopt_value, 0.01),
        "mean_path_m": float(paths.mean()),
        "path_lower_bound_m": bound,
        "path_ratio": float(paths.mean() / bound) if bound > 0 else None,
        "min_separation_m": min_sep,
        "separation_violations": sep_events,
        "obstacle_violations": obst,
        "geofence_violations": fence_out,
    }


def _metrics(mission: Mission, run: RunTrace, ref: RunTrace | None, jopt_value: float) -> dict[str, Any]:
    iters = mission.controller.iterations
    m = run.final_mass
    base = history_metrics(mission, run.history, run.j, jopt_value)
    out: dict[str, Any] = {
        **{k: base[k] for k in ("j_final", "j_opt", "j_ratio",
                                "converged_iteration_5pct", "converged_iteration_2pct", "converged_iteration_1pct")},
        "lloyd_converged_iteration_5pct": converged_iteration(ref.j, jopt_value, 0.05) if ref else None,
        "lloyd_converged_iteration_1pct": converged_iteration(ref.j, jopt_value, 0.01) if ref else None,
        **{k: base[k] for k in ("mean_path_m", "path_lower_bound_m", "path_ratio")},
        "lloyd_path_ratio": None,
        "wall_s": run.wall_s,
        "per_iteration_ms": 1e3 * run.wall_s / iters,
        **{k: base[k] for k in ("min_separation_m", "separation_violations", "obstacle_violations", "geofence_violations")},
        "safety_holds": run.held,
        "mass_balance": float(np.std(m) / np.mean(m)) if m.size and np.mean(m) > 0 else None,
        "climb_iterations": run.climb_steps,
        "k_effective": run.k_effective,
        "signs": run.signs,
    }
    if ref is not None:
        rp = path_lengths(ref.history)
        rb = path_lower_bound(ref.history[0], ref.history[-1])
        out["lloyd_path_ratio"] = float(rp.mean() / rb) if rb > 0 else None
        out["lloyd_j_ratio"] = float(ref.j[-1] / jopt_value)
    return out


def summary(result: PlanResult) -> dict[str, Any]:
    """The ``summary.json`` mapping of a plan."""
    m = result.mission
    c = m.controller
    head: dict[str, Any] = {
        "mission": m.display_name,
        "mission_file": m.source,
        "mission_sha256": m.sha256,
        "variant": c.variant,
        "metric": m.metric,
        "dimension": c.dimension,
        "altitude_policy": m.altitude.policy,
        "agents": m.n_agents,
        "iterations": c.iterations,
        "seed": result.seed,
        "j_units": "m^2 (mass-normalised: mean squared coverage distance, plus altitude error)",
        "j_opt_restarts": result.jopt.restarts,
        "grid_m": c.grid_m,
        "version": __version__,
        "overrides": m.overrides,
        "tuning": tuning(m),
    }
    head.update(result.metrics)
    head.update(caps_summary(m))
    head["warnings"] = list(result.run.warnings)
    head["relocation"] = m.relocation
    head["relocations"] = list(result.run.relocations)
    ids = [a.id for a in m.agent_list()]
    head["final_positions_enu"] = {str(aid): [round(float(v), 4) for v in p] for aid, p in zip(ids, result.run.history[-1])}
    return head


TUNED = ("deadband_m", "smoothing", "anneal", "lookahead", "gains.step_gain", "gains.c0", "gains.A")
"""The controller fields whose defaults depend on the variant (mission.VARIANT_DEFAULTS)."""


def tuning(mission: Mission, mode: str | None = None) -> dict[str, Any]:
    """The per-variant controller settings a run used, and where each came from:
    ``{"deadband_m": {"value": 0.1, "from": "variant default"}, ...}`` (or ``"from": "mission"``);
    ``mode``: the mode flown (default ``controller.mode``; broadcast mode flies no lookahead)."""
    c = mission.controller
    out: dict[str, Any] = {}
    for key in TUNED:
        obj: Any = c
        for part in key.split("."):
            obj = getattr(obj, part)
        value = obj.model_dump() if hasattr(obj, "model_dump") else obj
        out[key] = {"value": value, "from": "variant default" if key in c.defaulted else "mission"}
    if flown_lookahead(mission, mode) is None and out["lookahead"]["value"] is not None:  # broadcast mode
        out["lookahead"] = {"value": None, "from": "broadcast mode"}
    return out


PLAN_TABLE = (
    ("J final / J_opt", "j_ratio", 5), ("J final [m^2]", "j_final", 6), ("J_opt [m^2]", "j_opt", 6),
    ("converged within 5 % at iteration", "converged_iteration_5pct", 4),
    ("converged within 1 % at iteration", "converged_iteration_1pct", 4),
    ("Lloyd (same caps) within 5 % at", "lloyd_converged_iteration_5pct", 4),
    ("mean path per agent [m]", "mean_path_m", 5), ("straight-line bound [m]", "path_lower_bound_m", 5),
    ("path / bound", "path_ratio", 5), ("wall time [s]", "wall_s", 3), ("per iteration [ms]", "per_iteration_ms", 3),
    ("min separation [m]", "min_separation_m", 4), ("separation violations", "separation_violations", 4),
    ("obstacle violations", "obstacle_violations", 4), ("geofence violations", "geofence_violations", 4),
)
"""The rows of the table ``plan`` prints: (label, summary key, significant digits)."""


def metrics_table(summary: dict[str, Any]) -> Any:
    """The plan's summary as a rich table (what ``mbc-gcs plan`` prints)."""
    from rich.table import Table

    t = Table(title=f"{summary['mission']}: {summary['variant'].upper()} {summary['dimension']}D, "
                    f"{summary['agents']} agents, {summary['iterations']} it., seed {summary['seed']}")
    t.add_column("metric")
    t.add_column("value", justify="right")
    rows = [(label, fmt(summary[key], digits)) for label, key, digits in PLAN_TABLE]
    if summary.get("climb_iterations"):
        rows.insert(3, ("climb before coverage [iterations]", fmt(summary["climb_iterations"])))
    la = summary.get("tuning", {}).get("lookahead")
    if la is not None:
        v = la["value"]
        text = "off (each step flown)" if v is None else f"{v['iterations']} it. ahead, every {v['every']}"
        rows.insert(next(k for k, (label, _) in enumerate(rows) if label == "path / bound") + 1, ("lookahead", text))
    from rich.markup import escape

    for k, v in rows:
        t.add_row(escape(k), v)
    return t
