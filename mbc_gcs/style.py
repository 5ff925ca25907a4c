"""One style for every figure (plan, replay, compare): colours, the site drawn in top views,
the convergence axis, and legends that name every kind of element drawn.

Each drawing helper tags what it draws with a ``gid`` naming its kind ("obstacle", "start", ...)
and labels only the first element of a kind, so a legend lists each kind once;
:func:`unlabelled_kinds` (used by the tests) finds drawn elements whose kind the legend misses.
matplotlib with the Agg backend (no screen needed).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from .mission import Mission

__all__ = (
    "TOLERANCES", "VARIANT_COLORS", "agent_colors", "convergence_axis", "draw_site", "handles", "legend", "plt", "save",
    "tag", "unlabelled_kinds",
)

VARIANT_COLORS = {"bc": "tab:purple", "pbc": "tab:orange", "mbc": "tab:blue", "lloyd": "tab:green"}
"""One colour per controller, the same in every figure."""
TOLERANCES = ((0.05, "tab:red", "--", "J_opt + 5 %"), (0.01, "tab:green", "-.", "J_opt + 1 %"))
"""The convergence lines: (tolerance, colour, line style, label)."""
SITE: dict[str, dict[str, Any]] = {
    "domain": {"edgecolor": "black", "facecolor": "none", "linewidth": 1.2, "linestyle": "-"},
    "geofence": {"edgecolor": "tab:red", "facecolor": "none", "linewidth": 1.0, "linestyle": ":"},
    "obstacle": {"edgecolor": "dimgray", "facecolor": "gray", "alpha": 0.6, "hatch": "//"},
    "density box": {"edgecolor": "tab:orange", "facecolor": "tab:orange", "alpha": 0.15, "linestyle": "--"},
    "altitude cap": {"edgecolor": "tab:green", "facecolor": "none", "linewidth": 1.2, "linestyle": "--"},
}
"""How the site's parts look in a top view."""
SITE_LABELS = {"domain": "field (domain)", "geofence": "geofence", "obstacle": "obstacle",
               "density box": "weighted area (density box)", "altitude cap": "area with an altitude cap"}


def plt() -> Any:
    """matplotlib.pyplot on the Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as pyplot

    return pyplot


def save(fig: Any, path: Path) -> Path:
    """Lay out, write and close a figure; returns ``path``."""
    fig.tight_layout()
    fig.savefig(path)
    plt().close(fig)
    return path


def agent_colors(n: int) -> list[Any]:
    """A colour per agent (tab10 up to 10 agents, tab20 up to 20, then a continuous map)."""
    p = plt()
    if n <= 10:
        cmap = p.get_cmap("tab10")
        return [cmap(k) for k in range(n)]
    if n <= 20:
        cmap = p.get_cmap("tab20")
        return [cmap(k) for k in range(n)]
    cmap = p.get_cmap("turbo")
    return [cmap(k / max(1, n - 1)) for k in range(n)]


def tag(artist: Any, kind: str, label: str | None, seen: set[str]) -> Any:
    """Mark ``artist`` as one element of ``kind``; the first of a kind carries ``label``."""
    artist.set_gid(kind)
    if kind not in seen and label is not None:
        artist.set_label(label)
        seen.add(kind)
    else:
        artist.set_label("_" + kind)
    return artist


def _rect(ax: Any, lo: Sequence[float], hi: Sequence[float], kind: str, seen: set[str]) -> None:
    from matplotlib.patches import Rectangle

    r = Rectangle((lo[0], lo[1]), hi[0] - lo[0], hi[1] - lo[1], zorder=1.5, **SITE[kind])
    ax.add_patch(r)
    tag(r, kind, SITE_LABELS[kind], seen)


def draw_site(ax: Any, mission: Mission, seen: set[str]) -> None:
    """The field (domain), geofence, obstacles, weighted areas and altitude-cap areas in a top view."""
    d = mission.domain
    _rect(ax, d.min, d.max, "domain", seen)
    fence = mission.geofence_box()
    if list(fence.min) != list(d.min) or list(fence.max) != list(d.max):
        _rect(ax, fence.min, fence.max, "geofence", seen)
    for o in mission.obstacles:
        _rect(ax, o.min, o.max, "obstacle", seen)
    for b in mission.density.boxes:
        _rect(ax, b.min, b.max, "density box", seen)
    for cap in mission.altitude.aoi_caps:
        _rect(ax, cap.min, cap.max, "altitude cap", seen)
    lo = np.minimum(d.min, fence.min)
    hi = np.maximum(d.max, fence.max)
    pad = 0.03 * float(max(hi[0] - lo[0], hi[1] - lo[1]))
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")


def convergence_axis(ax: Any, seen: set[str], x_label: str = "iteration") -> None:
    """A log axis of J / J_opt - 1 with the 5 % and 1 % lines (values below 1e-5 drawn at 1e-5)."""
    ax.set_yscale("log")
    for tol, color, style, label in TOLERANCES:
        tag(ax.axhline(tol, color=color, linestyle=style, linewidth=1.0), f"tolerance {tol}", label, seen)
    ax.set_ylabel("J / J_opt - 1 (log)")
    ax.set_xlabel(x_label)
    ax.grid(True, which="major", alpha=0.3)


def excess(ratio: Any) -> Any:
    """J / J_opt - 1 for a log axis (at least 1e-5: J_opt is itself an estimate)."""
    return np.maximum(np.asarray(ratio, dtype=float) - 1.0, 1e-5)


def legend(ax: Any, **kw: Any) -> Any:
    """The axes' legend (small type, outside clutter)."""
    kw.setdefault("fontsize", 7)
    return ax.legend(**kw)


def handles(ax: Any) -> list[Any]:
    """The axes' labelled lines, collections and patches for a legend, without images and
    contour sets (they have no legend handle; :func:`mbc_gcs.plots.draw_cells` gives proxies)."""
    from matplotlib.contour import ContourSet

    out = []
    for a in list(ax.lines) + list(ax.collections) + list(ax.patches):
        if isinstance(a, ContourSet) or a.get_label().startswith("_"):
            continue
        out.append(a)
    return out


def unlabelled_kinds(ax: Any) -> set[str]:
    """Kinds of elements drawn on ``ax`` whose kind has no legend entry, plus ``"<untagged>"``
    when something was drawn without a kind (for tests)."""
    leg = ax.get_legend()
    named = {t.get_text() for t in leg.get_texts()} if leg is not None else set()
    artists = list(ax.lines) + list(ax.collections) + list(ax.patches) + list(ax.images)
    labelled: dict[str, bool] = {}
    missing: set[str] = set()
    for a in artists:
        kind = a.get_gid()
        if kind is None:
            missing.add("<untagged>")
            continue
        lab = a.get_label()
        labelled[kind] = labelled.get(kind, False) or (not lab.startswith("_") and lab in named)
    missing |= {k for k, ok in labelled.items() if not ok}
    return missing
