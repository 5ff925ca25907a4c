"""PNG figures of a planned run: convergence, 3D trajectories, altitude over time, top view with
Voronoi cells, path per agent.

Each ``fig_*`` function builds a matplotlib figure (tests inspect it); :func:`plot_all` writes
them. The look, the site drawing and the legends come from :mod:`mbc_gcs.style`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from . import style
from .style import tag

if TYPE_CHECKING:  # pragma: no cover
    from .mission import Mission
    from .planner import PlanResult

__all__ = ("FIGURES", "draw_cells", "fig_altitude", "fig_convergence", "fig_paths", "fig_topview", "fig_trajectories",
           "k_label", "plot_all")


def k_label(variant: str, k_effective: int, k_file: int, signs: str) -> str:
    """What the legend says about the virtual steps (foldover and hadamard replace the file's K)."""
    v = variant.upper()
    if variant == "lloyd":
        return "Lloyd (full information)"
    if variant in ("bc", "pbc"):
        return f"{v} (one probe per iteration)"
    if signs in ("foldover", "hadamard") and k_effective != k_file:
        return f"{v} (K = {k_effective} virtual steps: {signs} codes for this team; the file's K = {k_file} is not used)"
    return f"{v} (K = {k_effective} virtual steps)"


def fig_convergence(result: PlanResult) -> Any:
    """J / J_opt - 1 against the iteration (log), with the Lloyd reference and the 5 % / 1 % lines."""
    plt = style.plt()
    fig, ax = plt.subplots(figsize=(7.5, 4.4), dpi=110)
    seen: set[str] = set()
    jo = result.jopt.value
    run = result.run
    label = k_label(run.variant, run.k_effective, result.mission.controller.K, run.signs)
    (line,) = ax.plot(style.excess(run.j / jo), color=style.VARIANT_COLORS.get(run.variant), linewidth=1.4)
    tag(line, "run", label, seen)
    if result.reference is not None and result.reference is not run:
        (ref,) = ax.plot(style.excess(result.reference.j / jo), "--", color=style.VARIANT_COLORS["lloyd"], linewidth=1.0)
        tag(ref, "reference", "Lloyd, same caps (reference)", seen)
    style.convergence_axis(ax, seen, "iteration t")
    ratio = float(run.j[-1] / jo)
    ax.set_title(f"{result.mission.display_name}: convergence (final J/J_opt = {ratio:.4f}; J_opt = {jo:.4g} m^2)")
    style.legend(ax, loc="upper right")
    return fig


def _box_edges(lo: Sequence[float], hi: Sequence[float]) -> list[tuple[list[float], list[float], list[float]]]:
    xs, ys, zs = [lo[0], hi[0]], [lo[1], hi[1]], [lo[2], hi[2]]
    edges = [(xs, [y, y], [z, z]) for y in ys for z in zs]
    edges += [([x, x], ys, [z, z]) for x in xs for z in zs]
    edges += [([x, x], [y, y], zs) for x in xs for y in ys]
    return edges


def _agent_lines(n: int) -> bool:
    """Whether a legend entry per agent fits (otherwise ids are written beside the end points)."""
    return n <= 20


def fig_trajectories(result: PlanResult) -> Any:
    """3D trajectories at true scale (equal metres on every axis), with starts, ends and agent ids,
    obstacles and the field."""
    plt = style.plt()
    m = result.mission
    fig = plt.figure(figsize=(8, 6.5), dpi=110)
    ax = fig.add_subplot(111, projection="3d")
    seen: set[str] = set()
    h = result.run.history
    ids = [a.id for a in m.agent_list()]
    colors = style.agent_colors(len(ids))
    per_agent = _agent_lines(len(ids))
    for i, aid in enumerate(ids):
        (ln,) = ax.plot(h[:, i, 0], h[:, i, 1], h[:, i, 2], linewidth=0.9, color=colors[i])
        if per_agent:
            tag(ln, f"agent {aid}", f"agent {aid}", seen)
        else:
            tag(ln, "agent path", "agent paths (colour per id)", seen)
        ax.text(h[-1, i, 0], h[-1, i, 1], h[-1, i, 2], f" {aid}", fontsize=7, color=colors[i])
    tag(ax.scatter(h[0, :, 0], h[0, :, 1], h[0, :, 2], marker="o", s=12, color="k"), "start", "start", seen)
    tag(ax.scatter(h[-1, :, 0], h[-1, :, 1], h[-1, :, 2], marker="^", s=24, color="r"), "end", "end", seen)
    for o in m.obstacles:
        for ex, ey, ez in _box_edges(o.min, o.max):
            (ln,) = ax.plot(ex, ey, ez, color="dimgray", linewidth=0.8)
            tag(ln, "obstacle", "obstacle", seen)
    d = m.domain
    for ex, ey, ez in _box_edges(d.min, d.max):
        (ln,) = ax.plot(ex, ey, ez, color="black", linewidth=0.4, alpha=0.5)
        tag(ln, "domain", "field (domain)", seen)
    if m.altitude.policy == "target":
        z = m.altitude.target_m
        xs = [d.min[0], d.max[0], d.max[0], d.min[0], d.min[0]]
        ys = [d.min[1], d.min[1], d.max[1], d.max[1], d.min[1]]
        (ln,) = ax.plot(xs, ys, [z] * 5, color="tab:green", linestyle="--", linewidth=0.9)
        tag(ln, "target", f"target altitude ({z:g} m)", seen)
    ax.set_xlim(d.min[0], d.max[0])
    ax.set_ylim(d.min[1], d.max[1])
    ax.set_zlim(d.min[2], d.max[2])
    ax.set_box_aspect((d.max[0] - d.min[0], d.max[1] - d.min[1], d.max[2] - d.min[2]))
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")
    ax.set_zlabel("z up [m]")
    ax.set_title(f"{m.display_name}: trajectories (true scale; altitudes over time in altitude.png)")
    style.legend(ax, loc="upper left", ncol=2 if per_agent and len(ids) > 8 else 1)
    return fig


def fig_altitude(result: PlanResult) -> Any:
    """Each agent's altitude against the iteration, with the target altitude and the caps."""
    plt = style.plt()
    m = result.mission
    fig, ax = plt.subplots(figsize=(7.5, 4.4), dpi=110)
    seen: set[str] = set()
    h = result.run.history
    ids = [a.id for a in m.agent_list()]
    colors = style.agent_colors(len(ids))
    steps = np.arange(len(h)) - result.run.climb_steps
    for i, aid in enumerate(ids):
        (ln,) = ax.plot(steps, h[:, i, 2], color=colors[i], linewidth=1.0)
        if _agent_lines(len(ids)):
            tag(ln, f"agent {aid}", f"agent {aid}", seen)
        else:
            tag(ln, "agent path", "agents (colour per id)", seen)
    if m.altitude.policy == "target":
        tag(ax.axhline(m.altitude.target_m, color="k", linestyle="--", linewidth=0.9), "target", "target altitude", seen)
        for cap in m.altitude.aoi_caps:
            tag(ax.axhline(cap.cap_m, color="tab:green", linestyle=":", linewidth=0.9), "aoi cap",
                "altitude cap over an area", seen)
        for idc in m.altitude.id_caps:
            tag(ax.axhline(idc.cap_m, color="tab:purple", linestyle=":", linewidth=0.9), "id cap",
                "altitude cap for some ids", seen)
    else:
        for z in (m.domain.min[2], m.domain.max[2]):
            tag(ax.axhline(z, color="k", linestyle=":", linewidth=0.8), "domain", "domain floor / ceiling", seen)
    if result.run.climb_steps:
        tag(ax.axvline(0, color="grey", linewidth=0.8), "climb end", "end of the climb (dimension 2)", seen)
    ax.set_xlabel("iteration t" + (" (negative: the climb)" if result.run.climb_steps else ""))
    ax.set_ylabel("altitude z [m]")
    ax.grid(True, alpha=0.3)
    ax.set_title(f"{m.display_name}: altitude over time")
    style.legend(ax, loc="lower right", ncol=2 if len(ids) > 8 else 1)
    return fig


def draw_cells(ax: Any, mission: Mission, final_xy: Any, seen: set[str]) -> list[Any]:
    """The cells of ``final_xy`` (shape (N, 2)) over the domain's ground plane, shaded and
    outlined: Voronoi cells, or under the geodesic metric the cells J uses (each cell of the
    grid to its nearest agent along free paths; no cell on a building). Returns a legend
    proxy for the shading (an image has no legend entry)."""
    from matplotlib.patches import Patch
    from scipy.spatial import cKDTree

    d = mission.domain
    geodesic = mission.metric == "geodesic" and mission.altitude.policy == "target"  # a volume's cells are 3D
    if geodesic:
        from .engine import build_grid

        grid = build_grid(mission)
        gx, gy = grid.axes[0], grid.axes[1]
        own = grid.full_pass(np.asarray(final_xy, dtype=float)).owner.reshape(grid.shape).T.astype(float)
        own[(grid.weights.reshape(grid.shape).T <= 0)] = np.nan
        owner = np.ma.masked_invalid(own)
        label = "cell of an agent (geodesic)"
    else:
        nx = ny = 400
        gx = np.linspace(d.min[0], d.max[0], nx)
        gy = np.linspace(d.min[1], d.max[1], ny)
        xx, yy = np.meshgrid(gx, gy, indexing="xy")
        owner = cKDTree(final_xy).query(np.stack([xx.ravel(), yy.ravel()], axis=1))[1].reshape(xx.shape)
        label = "Voronoi cell of an agent"
    img = ax.imshow(owner, origin="lower", extent=(d.min[0], d.max[0], d.min[1], d.max[1]), cmap="tab20", alpha=0.3,
                    interpolation="nearest", zorder=0)
    tag(img, "cell", f"{label} (shaded)", seen)
    if len(final_xy) > 1:
        lines = _boundaries(np.ma.filled(np.ma.asarray(owner, dtype=float), np.nan), (d.min[0], d.max[0]), (d.min[1], d.max[1]))
        tag(ax.add_collection(lines), "cell boundary", "cell boundary", seen)
    return [Patch(facecolor="tab:blue", alpha=0.3, label=f"{label} (shaded)")]


def _boundaries(owner: Any, xr: tuple[float, float], yr: tuple[float, float]) -> Any:
    """The edges between pixels of ``owner`` (shape (ny, nx), NaN: no cell) that belong to
    different agents, as one line collection over the extent xr x yr."""
    from matplotlib.collections import LineCollection

    ny, nx = owner.shape
    xe = np.linspace(xr[0], xr[1], nx + 1)
    ye = np.linspace(yr[0], yr[1], ny + 1)
    a, b = owner[:, :-1], owner[:, 1:]
    jj, ii = np.nonzero((a != b) & np.isfinite(a) & np.isfinite(b))  # between columns ii and ii + 1
    vert = np.stack([np.stack([xe[ii + 1], ye[jj]], axis=1), np.stack([xe[ii + 1], ye[jj + 1]], axis=1)], axis=1)
    a, b = owner[:-1, :], owner[1:, :]
    jj, ii = np.nonzero((a != b) & np.isfinite(a) & np.isfinite(b))  # between rows jj and jj + 1
    horiz = np.stack([np.stack([xe[ii], ye[jj + 1]], axis=1), np.stack([xe[ii + 1], ye[jj + 1]], axis=1)], axis=1)
    return LineCollection(list(np.concatenate([vert, horiz])), colors="k", linewidths=0.6, zorder=0.5)


def draw_topview(ax: Any, result: PlanResult, seen: set[str]) -> list[Any]:
    """The top view into ``ax``: the site, the final cells, the trajectories, start and end
    (agent ids beside the end); returns the cells' legend proxies."""
    m = result.mission
    h = result.run.history
    ids = [a.id for a in m.agent_list()]
    final = h[-1]
    proxies = draw_cells(ax, m, final[:, :2], seen)
    style.draw_site(ax, m, seen)
    for i in range(h.shape[1]):
        (ln,) = ax.plot(h[:, i, 0], h[:, i, 1], linewidth=0.6, color="grey", alpha=0.8)
        tag(ln, "path", "trajectory", seen)
    tag(ax.scatter(h[0, :, 0], h[0, :, 1], s=10, color="k", zorder=3), "start", "start", seen)
    tag(ax.scatter(final[:, 0], final[:, 1], s=30, color="r", marker="^", zorder=3), "end", "end (agent id beside it)", seen)
    for i, aid in enumerate(ids):
        ax.annotate(str(aid), (final[i, 0], final[i, 1]), xytext=(3, 3), textcoords="offset points", fontsize=7)
    return proxies


def fig_topview(result: PlanResult) -> Any:
    """Top view: the site (field, geofence, obstacles, weighted and capped areas), the final
    positions with their ids and cells, the trajectories."""
    plt = style.plt()
    m = result.mission
    fence = m.geofence_box()
    aspect = (max(m.domain.max[1], fence.max[1]) - min(m.domain.min[1], fence.min[1])) / max(
        1e-9, max(m.domain.max[0], fence.max[0]) - min(m.domain.min[0], fence.min[0]))
    fig, ax = plt.subplots(figsize=(9.6, float(np.clip(6.2 * aspect + 1.0, 3.6, 8.0))), dpi=110)
    seen: set[str] = set()
    proxies = draw_topview(ax, result, seen)
    ratio = result.metrics.get("j_ratio")
    kind = "geodesic cells" if m.metric == "geodesic" else "Voronoi cells"
    ax.set_title(f"{m.display_name}: top view, {kind} (J/J_opt = {ratio:.4f})")
    ax.legend(handles=style.handles(ax) + proxies, fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    return fig


def fig_paths(result: PlanResult) -> Any:
    """Distance flown by each agent beside its own straight line from start to end."""
    plt = style.plt()
    m = result.mission
    h = result.run.history
    ids = [a.id for a in m.agent_list()]
    lengths = np.linalg.norm(np.diff(h, axis=0), axis=2).sum(axis=0)
    own = np.linalg.norm(h[-1] - h[0], axis=1)
    fig, ax = plt.subplots(figsize=(max(6.0, 0.35 * len(ids) + 2), 4.2), dpi=110)
    seen: set[str] = set()
    xs = np.arange(len(ids))
    colors = style.agent_colors(len(ids))
    bars = ax.bar(xs, lengths, color=colors, alpha=0.85)
    for b in bars:
        tag(b, "path", "distance flown", seen)
    (mk,) = ax.plot(xs, own, linestyle="none", marker="_", markersize=18, markeredgewidth=2, color="k")
    tag(mk, "own bound", "its straight line, start to end", seen)
    bound = result.metrics["path_lower_bound_m"]
    tag(ax.axhline(bound, color="tab:green", linestyle="--", linewidth=0.9), "team bound",
        f"team bound (mean straight line, best assignment) {bound:.1f} m", seen)
    ax.set_xticks(xs)
    ax.set_xticklabels([str(a) for a in ids], fontsize=7 if len(ids) > 20 else 9)
    ax.set_xlabel("agent id")
    ax.set_ylabel("distance [m]")
    ax.set_title(f"{m.display_name}: path per agent (mean {lengths.mean():.1f} m, {lengths.mean() / bound:.3f} x the team bound)"
                 if bound > 0 else f"{m.display_name}: path per agent")
    ax.set_ylim(0, 1.35 * float(max(lengths.max(), own.max(), bound)))
    style.legend(ax, loc="upper left", ncol=2)
    return fig


FIGURES = (
    ("convergence.png", fig_convergence),
    ("trajectories.png", fig_trajectories),
    ("altitude.png", fig_altitude),
    ("topview.png", fig_topview),
    ("paths.png", fig_paths),
)
"""Every figure of a plan: (file name, builder)."""


def plot_all(result: PlanResult, out_dir: Path) -> list[Path]:
    """Write every figure of a plan into ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    return [style.save(build(result), out_dir / name) for name, build in FIGURES]
