"""PNG plots of a planned run: convergence, 3D trajectories, top view with Voronoi cells, paths.

matplotlib with the Agg backend (no screen needed). Each function writes one file and returns
its path.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from .planner import PlanResult

__all__ = ("plot_all", "plot_convergence", "plot_paths", "plot_topview", "plot_trajectories")


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: Path) -> Path:
    """Lay out, write and close a figure; returns ``path``."""
    fig.tight_layout()
    fig.savefig(path)
    _plt().close(fig)
    return path


def plot_convergence(result: PlanResult, path: Path) -> Path:
    """J / J_opt against the iteration (log scale), with the Lloyd reference and 5 % / 1 % lines."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=110)
    jo = result.jopt.value
    ax.semilogy(result.run.j / jo, label=f"{result.run.variant.upper()} (K = {result.run.k_effective})")
    if result.reference is not None and result.reference is not result.run:
        ax.semilogy(result.reference.j / jo, "--", label="Lloyd, same caps (reference)")
    for tol, style in ((0.05, ":"), (0.01, "-.")):
        ax.axhline(1 + tol, color="grey", linestyle=style, linewidth=0.8, label=f"J_opt + {tol:.0%}")
    ax.set_xlabel("iteration t")
    ax.set_ylabel("J / J_opt")
    ax.set_title(f"{result.mission.display_name}: convergence")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return save_figure(fig, path)


def _box_edges(lo: list[float], hi: list[float]) -> list[tuple[list[float], list[float], list[float]]]:
    xs = [lo[0], hi[0]]
    ys = [lo[1], hi[1]]
    zs = [lo[2], hi[2]]
    edges = []
    for y in ys:
        for z in zs:
            edges.append((xs, [y, y], [z, z]))
    for x in xs:
        for z in zs:
            edges.append(([x, x], ys, [z, z]))
    for x in xs:
        for y in ys:
            edges.append(([x, x], [y, y], zs))
    return edges


def plot_trajectories(result: PlanResult, path: Path) -> Path:
    """3D trajectories with starts, ends and obstacles."""
    plt = _plt()
    fig = plt.figure(figsize=(7, 6), dpi=110)
    ax = fig.add_subplot(111, projection="3d")
    h = result.run.history
    for i in range(h.shape[1]):
        ax.plot(h[:, i, 0], h[:, i, 1], h[:, i, 2], linewidth=0.9)
    ax.scatter(h[0, :, 0], h[0, :, 1], h[0, :, 2], marker="o", s=12, color="k", label="start")
    ax.scatter(h[-1, :, 0], h[-1, :, 1], h[-1, :, 2], marker="^", s=24, color="r", label="end")
    for o in result.mission.obstacles:
        for ex, ey, ez in _box_edges(o.min, o.max):
            ax.plot(ex, ey, ez, color="tab:blue", linewidth=0.8)
    d = result.mission.domain
    ax.set_xlim(d.min[0], d.max[0])
    ax.set_ylim(d.min[1], d.max[1])
    ax.set_zlim(d.min[2], d.max[2])
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")
    ax.set_zlabel("z up [m]")
    ax.set_title(f"{result.mission.display_name}: trajectories")
    ax.legend(fontsize=8, loc="upper left")
    return save_figure(fig, path)


def plot_topview(result: PlanResult, path: Path) -> Path:
    """Top view: final positions, their Voronoi cells (nearest-agent regions of the coverage
    grid's ground plane), trajectories, obstacles and areas of interest."""
    plt = _plt()
    from matplotlib.patches import Rectangle

    m = result.mission
    d = m.domain
    final = result.run.history[-1]
    # Voronoi cells on a fine raster of the ground plane (exact nearest-agent regions).
    nx = ny = 400
    gx = np.linspace(d.min[0], d.max[0], nx)
    gy = np.linspace(d.min[1], d.max[1], ny)
    xx, yy = np.meshgrid(gx, gy, indexing="xy")
    from scipy.spatial import cKDTree

    owner = cKDTree(final[:, :2]).query(np.stack([xx.ravel(), yy.ravel()], axis=1))[1].reshape(xx.shape)
    fig, ax = plt.subplots(figsize=(6.4, 6.2), dpi=110)
    ax.imshow(
        owner,
        origin="lower",
        extent=(d.min[0], d.max[0], d.min[1], d.max[1]),
        cmap="tab20",
        alpha=0.35,
        interpolation="nearest",
    )
    ax.contour(gx, gy, owner, levels=np.arange(final.shape[0]) + 0.5, colors="k", linewidths=0.6)
    h = result.run.history
    for i in range(h.shape[1]):
        ax.plot(h[:, i, 0], h[:, i, 1], linewidth=0.6, color="grey", alpha=0.7)
    ax.scatter(h[0, :, 0], h[0, :, 1], s=10, color="k", label="start")
    ax.scatter(final[:, 0], final[:, 1], s=30, color="r", marker="^", label="end", zorder=3)
    for o in m.obstacles:
        ax.add_patch(Rectangle((o.min[0], o.min[1]), o.max[0] - o.min[0], o.max[1] - o.min[1],
                               facecolor="tab:blue", alpha=0.5, label=None))
    for b in m.density.boxes:
        ax.add_patch(Rectangle((b.min[0], b.min[1]), b.max[0] - b.min[0], b.max[1] - b.min[1],
                               fill=False, edgecolor="tab:orange", linestyle="--"))
    for cap in m.altitude.aoi_caps:
        ax.add_patch(Rectangle((cap.min[0], cap.min[1]), cap.max[0] - cap.min[0], cap.max[1] - cap.min[1],
                               fill=False, edgecolor="tab:green", linestyle="--"))
    ax.set_xlim(d.min[0], d.max[0])
    ax.set_ylim(d.min[1], d.max[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")
    ratio = result.metrics.get("j_ratio")
    ax.set_title(f"{m.display_name}: top view, Voronoi cells (J/J_opt = {ratio:.4f})")
    ax.legend(fontsize=8, loc="upper right")
    return save_figure(fig, path)


def plot_paths(result: PlanResult, path: Path) -> Path:
    """Histogram of the distance flown per agent, with the mean and the straight-line bound."""
    plt = _plt()
    from .metrics import path_lengths

    lengths = path_lengths(result.run.history)
    fig, ax = plt.subplots(figsize=(6, 4), dpi=110)
    ax.hist(lengths, bins=max(5, min(30, len(lengths))), color="tab:blue", alpha=0.8)
    ax.axvline(lengths.mean(), color="k", label=f"mean {lengths.mean():.1f} m")
    bound = result.metrics["path_lower_bound_m"]
    ax.axvline(bound, color="tab:green", linestyle="--", label=f"straight-line bound {bound:.1f} m")
    ax.set_xlabel("distance flown per agent [m]")
    ax.set_ylabel("agents")
    ax.set_title(f"{result.mission.display_name}: path lengths")
    ax.legend(fontsize=8)
    return save_figure(fig, path)


def plot_all(result: PlanResult, out_dir: Path) -> list[Path]:
    """Write every plot of a plan into ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    return [
        plot_convergence(result, out_dir / "convergence.png"),
        plot_trajectories(result, out_dir / "trajectories.png"),
        plot_topview(result, out_dir / "topview.png"),
        plot_paths(result, out_dir / "paths.png"),
    ]
