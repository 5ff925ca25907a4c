"""Terminal output shared by the commands: progress on long work, and numbers as tables show them.

The tables themselves live beside the code they report on (:func:`mbc_gcs.planner.metrics_table`,
:func:`mbc_gcs.replay.print_report`, :func:`mbc_gcs.flight.record.summary_lines`, ...).
"""

from __future__ import annotations

import sys
from typing import Any

__all__ = ("Progress", "fmt")


def fmt(v: Any, digits: int = 4) -> str:
    """A value for a table: None is 'not reached', floats to ``digits`` significant digits."""
    if v is None:
        return "not reached"
    if isinstance(v, float):
        return f"{v:.{digits}g}" if abs(v) < 1e4 else f"{v:.1f}"
    return str(v)


class Progress:
    """A rich progress bar on a terminal, plain lines at quarters otherwise."""

    def __init__(self) -> None:
        from rich.console import Console

        self.console = Console(stderr=True)
        self.live = self.console.is_terminal
        self._bars: dict[str, Any] = {}
        self._last: dict[str, int] = {}
        self._progress: Any = None
        if self.live:
            from rich.progress import BarColumn, TextColumn, TimeElapsedColumn
            from rich.progress import Progress as RichProgress

            self._progress = RichProgress(
                TextColumn("{task.description:<24}"),
                BarColumn(),
                TextColumn("{task.completed}/{task.total}"),
                TimeElapsedColumn(),
                console=self.console,
                transient=True,
            )

    def __enter__(self) -> Progress:
        if self._progress is not None:
            self._progress.__enter__()
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._progress is not None:
            self._progress.__exit__(*exc)

    def __call__(self, label: str, done: int, total: int) -> None:
        if self._progress is not None:
            if label not in self._bars:
                self._bars[label] = self._progress.add_task(label, total=total)
            self._progress.update(self._bars[label], completed=done)
            return
        quarter = (4 * done) // total
        if quarter > self._last.get(label, 0):
            self._last[label] = quarter
            print(f"{label}: {done}/{total}", file=sys.stderr, flush=True)
