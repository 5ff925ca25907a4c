"""The live dashboard of ``mbc-gcs fly``: a rich rendering of the flight's status snapshots.

:func:`render` is pure (a status dict in, a rich renderable out); :class:`Dashboard` holds a
``rich.live.Live`` on a terminal and is fed by the flight's ``monitor`` callback. Log lines go
through the live console so they scroll above the table instead of tearing it.
"""

from __future__ import annotations

import logging
from typing import Any

from rich.console import Console, Group
from rich.live import Live
from rich.logging import RichHandler
from rich.table import Table
from rich.text import Text

__all__ = ("Dashboard", "render")

_STATE_STYLE = {
    "offboard": "green", "airborne": "cyan", "armed": "cyan", "healthy": "white", "discovered": "dim",
    "unknown": "dim", "landing": "yellow", "landed": "white", "failsafe": "bold red", "lost": "bold red",
}


def _num(x: Any, fmt: str = "{:.1f}") -> str:
    return "-" if x is None else fmt.format(x)


def _vec(v: list[float] | None) -> str:
    return "-" if v is None else " ".join(f"{c:6.1f}" for c in v)


def render(status: dict[str, Any]) -> Group:
    """The dashboard for one status snapshot (see ``_Flight.status``)."""
    it, total = status.get("iteration", 0), status.get("total", 0)
    frac = it / total if total else 0.0
    bar = "#" * int(frac * 30)
    head = Text.assemble(
        (f"{status.get('mission', '')}", "bold"),
        f"  {status.get('phase', '')}{'  broadcast mode' if status.get('mode') == 'broadcast' else ''}  t {status.get('t', 0):.1f} s  ",
        f"iteration {it}/{total} [{bar:<30}]  ",
        f"J {_num(status.get('j'))} m^2  J/J_opt {_num(status.get('j_ratio'), '{:.3f}')}  ",
        f"min separation {_num(status.get('min_separation_m'))} m  active {status.get('active', 0)}",
    )
    if status.get("wait_left_s") is not None:
        head.append(f"\npreflight: waiting for the vehicles, {status['wait_left_s']:.0f} s left", style="bold yellow")
    if status.get("rejected_other"):
        head.append(f"  rejected from unknown senders: {status['rejected_other']}", style="red")
    table = Table(expand=False, header_style="bold", pad_edge=False)
    for col, just in (("id", "right"), ("backend", "left"), ("state", "left"), ("mode", "left"), ("armed", "center"),
                      ("position ENU [m]", "right"), ("target ENU [m]", "right"), ("tracking [m]", "right"),
                      ("battery", "right"), ("link age [s]", "right"), ("rejected", "right")):
        table.add_column(col, justify=just)  # type: ignore[arg-type]
    for row in status.get("vehicles", []):
        state = row.get("state") or "-"
        style = _STATE_STYLE.get(state, "")
        trk = _num(row.get("tracking_m"), "{:.2f}") + (" LAG" if row.get("lagging") else "")
        age = row.get("link_age_s")
        rej = row.get("rejected") or 0
        if row.get("waiting"):
            state = f"{state}: waiting for {row['waiting']}"
        table.add_row(
            str(row.get("id")), row.get("backend") or "-", Text(state, style=style), row.get("mode") or "-",
            {True: "yes", False: "no"}.get(row.get("armed"), "-"),
            _vec(row.get("pos_enu")), _vec(row.get("target_enu")),
            Text(trk, style="bold yellow" if row.get("lagging") else ""),
            _num(row.get("battery_pct"), "{:.0f} %"),
            Text(_num(age, "{:.1f}"), style="red" if age is not None and age > 1.0 else ""),
            Text(str(rej), style="red" if rej else "dim"),
        )
    events = [f"{e.get('t', 0):8.1f}  {e.get('event')}  " + " ".join(f"{k}={v}" for k, v in e.items() if k not in ("t", "event"))
              for e in status.get("events", []) if e.get("event") != "state"]
    return Group(head, table, Text("\n".join(events[-4:]), style="dim"))


class Dashboard:
    """A live dashboard on ``console`` (a terminal); use as a context manager, feed :meth:`update`."""

    def __init__(self, console: Console | None = None) -> None:
        self.console = console or Console()
        self.live = Live(console=self.console, refresh_per_second=4, transient=False, redirect_stderr=False)
        self._saved: list[logging.Handler] = []

    def __enter__(self) -> Dashboard:
        self.live.__enter__()
        root = logging.getLogger()
        self._saved = list(root.handlers)
        level = root.level
        for h in self._saved:
            root.removeHandler(h)
        handler = RichHandler(console=self.live.console, show_path=False, show_time=False)
        handler.setLevel(level)
        root.addHandler(handler)
        return self

    def __exit__(self, *exc: object) -> None:
        root = logging.getLogger()
        for h in list(root.handlers):
            root.removeHandler(h)
        for h in self._saved:
            root.addHandler(h)
        self.live.__exit__(None, None, None)

    def update(self, status: dict[str, Any]) -> None:
        self.live.update(render(status))
