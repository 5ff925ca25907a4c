"""A study's results for people: summary.md (medians and spreads per group) and plots (each key
metric against each numeric axis, one line per value of the categorical axes).

Axes whose field ends in ``seed`` are replicates: they are what a group's spread is taken over.
Pure but for writing the files.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from .study import Study

__all__ = ("groups", "plot_study", "summary_md")


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _replicate(axis: str) -> bool:
    return axis.rsplit(".", 1)[-1] == "seed"


def _metrics(rows: list[dict[str, Any]]) -> list[str]:
    from .sweep import KEY_METRICS

    return [m for m in KEY_METRICS if any(_is_number(r.get(m)) or isinstance(r.get(m), bool) for r in rows)]


def groups(study: Study, rows: list[dict[str, Any]]) -> tuple[list[str], dict[tuple[Any, ...], list[dict[str, Any]]]]:
    """The rows grouped by every axis but the replicates: (group axes, {values: rows})."""
    keys = [a for a in study.axes if not _replicate(a)]
    out: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for r in rows:
        out.setdefault(tuple(r.get(a) for a in keys), []).append(r)
    return keys, out


def _stat(vals: list[Any]) -> str:
    if vals and all(isinstance(v, bool) for v in vals):
        return f"{sum(vals)}/{len(vals)}"
    nums = [float(v) for v in vals if _is_number(v)]
    if not nums:
        return "-"
    med = float(np.median(nums))
    if len(nums) == 1:
        return _fmt(med)
    lo, hi = np.percentile(nums, [25, 75])
    return f"{_fmt(med)} ({_fmt(float(lo))}-{_fmt(float(hi))})"


def _fmt(x: float) -> str:
    if x == int(x) and abs(x) < 1e6:
        return str(int(x))
    return f"{x:.4g}" if abs(x) < 10 else f"{x:.1f}"


def summary_md(study: Study, rows: list[dict[str, Any]]) -> str:
    spec = study.spec
    keys, grouped = groups(study, rows)
    metrics = _metrics(rows)
    ok = [r for r in rows if r.get("status") == "ok"]
    reps = [a for a in study.axes if _replicate(a)]
    lines = [f"# Study {spec.name}", ""]
    if spec.description:
        lines += [spec.description, ""]
    lines += [f"{len(rows)} runs ({len(ok)} ok, {len(rows) - len(ok)} failed) of `{spec.runs}` on `{spec.base}`; "
              f"grid: {', '.join(study.axes) or '(none)'}; fixed: "
              + (", ".join(f"{k} = {v}" for k, v in spec.set.items()) or "(none)") + ".", ""]
    lines += ["Each cell: the median over " + (", ".join(reps) if reps else "the group's runs")
              + " and, in brackets, the 25th-75th percentiles; yes/no metrics: how many of the runs.", ""]
    head = [*keys, "runs", "failed", *metrics]
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "---|" * len(head))
    for values, rs in grouped.items():
        good = [r for r in rs if r.get("status") == "ok"]
        cells = [str(v) for v in values] + [str(len(rs)), str(len(rs) - len(good))]
        cells += [_stat([r.get(m) for r in good if r.get(m) is not None]) for m in metrics]
        lines.append("| " + " | ".join(cells) + " |")
    failed = [r for r in rows if r.get("status") != "ok"]
    if failed:
        lines += ["", "## Failed runs", ""]
        for r in failed[:50]:
            what = ", ".join(f"{a} = {r.get(a)}" for a in study.axes)
            lines.append(f"- run {r.get('run')} ({what}): {r.get('error')}")
        if len(failed) > 50:
            lines.append(f"- and {len(failed) - 50} more (results.csv)")
    return "\n".join(lines) + "\n"


def plot_study(study: Study, rows: list[dict[str, Any]], out: Path) -> list[Path]:
    """One figure per numeric axis: every key metric against it, a line per categorical value."""
    ok = [r for r in rows if r.get("status") == "ok"]
    axes = [a for a in study.axes if not _replicate(a)]
    numeric = [a for a in axes if len({r.get(a) for r in ok}) > 1 and all(_is_number(r.get(a)) for r in ok)]
    categorical = [a for a in axes if a not in numeric]
    metrics = [m for m in _metrics(ok) if any(_is_number(r.get(m)) for r in ok)]
    if not ok or not numeric or not metrics:
        return []
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    written = []
    for x in numeric:
        cols = min(3, len(metrics))
        nrows = math.ceil(len(metrics) / cols)
        fig, grid = plt.subplots(nrows, cols, figsize=(5.0 * cols, 3.6 * nrows), squeeze=False)
        labels = sorted({tuple(r.get(a) for a in categorical) for r in ok}, key=str)
        for k, metric in enumerate(metrics):
            ax = grid[k // cols][k % cols]
            for lab in labels:
                pts: dict[float, list[float]] = {}
                for r in ok:
                    if tuple(r.get(a) for a in categorical) == lab and _is_number(r.get(metric)):
                        pts.setdefault(float(r[x]), []).append(float(r[metric]))
                if not pts:
                    continue
                xs = sorted(pts)
                med = [float(np.median(pts[v])) for v in xs]
                lo = [float(np.percentile(pts[v], 25)) for v in xs]
                hi = [float(np.percentile(pts[v], 75)) for v in xs]
                name = ", ".join(f"{a.rsplit('.', 1)[-1]}={v}" for a, v in zip(categorical, lab)) or "all"
                line = ax.plot(xs, med, marker="o", label=name)[0]
                ax.fill_between(xs, lo, hi, color=line.get_color(), alpha=0.15)
            vals = [float(r[x]) for r in ok]
            if min(vals) > 0 and max(vals) / min(vals) >= 10:
                ax.set_xscale("log")
            ax.set_xlabel(x)
            ax.set_ylabel(metric)
            ax.grid(True, alpha=0.3)
        for k in range(len(metrics), nrows * cols):
            grid[k // cols][k % cols].axis("off")
        handles, names = grid[0][0].get_legend_handles_labels()
        if len(names) > 1:
            fig.legend(handles, names, loc="lower center", ncol=min(6, len(names)), fontsize=8, frameon=False)
        fig.suptitle(f"{study.spec.name}: median and 25-75 % over the other axes, against {x}", fontsize=10)
        fig.tight_layout(rect=(0, 0.06 if len(names) > 1 else 0, 1, 0.96))
        path = out / f"{x.replace('.', '_')}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written
