"""Progress on stderr that reads in a terminal and in a log alike (a leaf module: rich only).

In a terminal, ``progress_bar`` is rich's live bar. When stderr is not a terminal (`make demo
> log`, CI, nohup), a live bar cannot redraw, and rich would print one frame when it ends;
there ``progress_bar`` prints a plain line instead every ``MPREG_PROGRESS_EVERY_S`` seconds
(default 30) or every ``MPREG_PROGRESS_EVERY_PCT`` percent (default 10) of a task, and when
it completes. Used by training (`policy.train`), demonstrations (`sim.demos`) and `mpreg run`.
"""

from __future__ import annotations

import os
import time
from typing import Any

EVERY_S_ENV = "MPREG_PROGRESS_EVERY_S"
EVERY_PCT_ENV = "MPREG_PROGRESS_EVERY_PCT"
DEFAULT_EVERY_S = 30.0
DEFAULT_EVERY_PCT = 10.0


def _env_float(name: str, default: float) -> float:
    """A positive number from the environment; the default when unset or not one."""
    try:
        value = float(os.environ.get(name, ""))
    except ValueError:
        return default
    return value if value > 0 else default


def progress_bar(
    *columns: Any,
    console: Any = None,
    transient: bool = False,
    every_s: float | None = None,
    every_pct: float | None = None,
) -> Any:
    """A ``rich.progress.Progress`` on ``console`` (default: stderr): the live bar in a
    terminal, else one that prints a plain line per ``every_s`` seconds or ``every_pct``
    percent (defaults from the environment, see the module docstring)."""
    from rich.console import Console
    from rich.progress import Progress

    console = console if console is not None else Console(stderr=True)
    if console.is_terminal and not console.is_dumb_terminal:
        return Progress(*columns, console=console, transient=transient)
    return _plain_progress_class()(
        *columns,
        console=console,
        every_s=_env_float(EVERY_S_ENV, DEFAULT_EVERY_S) if every_s is None else every_s,
        every_pct=_env_float(EVERY_PCT_ENV, DEFAULT_EVERY_PCT) if every_pct is None else every_pct,
    )


_PLAIN: list[type] = []


def _plain_progress_class() -> type:
    """``PlainProgress``, defined on first use (so importing this module imports no rich)."""
    if _PLAIN:
        return _PLAIN[0]
    from rich.progress import BarColumn, Progress, TaskID, TaskProgressColumn
    from rich.text import Text

    class PlainProgress(Progress):
        """A Progress that never redraws: it writes a whole line now and then instead."""

        def __init__(self, *columns: Any, every_s: float, every_pct: float, **kw: Any) -> None:
            # transient: rich's one frame at stop is not wanted, the last line is ours
            super().__init__(*columns, auto_refresh=False, transient=True, **kw)
            self.every_s, self.every_pct = every_s, every_pct
            self._last: dict[TaskID, tuple[float, float]] = {}  # task -> (time, percent)
            self._finished: set[TaskID] = set()

        def start(self) -> None:  # no live display to start
            return None

        def stop(self) -> None:
            for task in self.tasks:  # say where an unfinished task stopped
                if task.id not in self._finished and task.id in self._last:
                    self._line(task.id, "stopped at ")

        def refresh(self) -> None:
            return None

        def update(self, task_id: TaskID, *args: Any, **kwargs: Any) -> None:
            super().update(task_id, *args, **kwargs)
            self._maybe_line(task_id)

        def advance(self, task_id: TaskID, advance: float = 1) -> None:
            super().advance(task_id, advance)
            self._maybe_line(task_id)

        def add_task(self, description: str, *args: Any, **kwargs: Any) -> TaskID:
            task_id = super().add_task(description, *args, **kwargs)
            self._line(task_id)
            return task_id

        def _percent(self, task_id: TaskID) -> float:
            task = self._tasks[task_id]
            return 100.0 * task.completed / task.total if task.total else 0.0

        def _maybe_line(self, task_id: TaskID) -> None:
            task = self._tasks[task_id]
            if task_id in self._finished:
                return
            if task.total is not None and task.completed >= task.total:
                self._finished.add(task_id)
                self._line(task_id)
                return
            t, pct = self._last.get(task_id, (time.monotonic(), 0.0))
            now, pct_now = time.monotonic(), self._percent(task_id)
            step = self.every_pct
            if now - t >= self.every_s or int(pct_now // step) > int(pct // step):
                self._line(task_id)

        def _line(self, task_id: TaskID, prefix: str = "") -> None:
            task = self._tasks[task_id]
            parts = []
            shown = any(isinstance(c, TaskProgressColumn) for c in self.columns)
            for col in self.columns:
                if isinstance(col, BarColumn):  # the bar as its percentage (once)
                    if task.total and not shown:
                        parts.append(f"{self._percent(task_id):3.0f}%")
                    continue
                out = col.format(task=task) if isinstance(col, str) else col(task)
                text = out.plain if isinstance(out, Text) else str(out)
                parts.append(text.strip())
            line = " ".join(p for p in parts if p)
            self.console.file.write(f"{prefix}{line}\n")
            self.console.file.flush()
            self._last[task_id] = (time.monotonic(), self._percent(task_id))

    _PLAIN.append(PlainProgress)
    return PlainProgress
