"""Progress of `mpreg run` on stderr: trials done and trials per minute, and, only when the
study is not blinded or the runner asked to be unblinded, successes per setting or code."""

from __future__ import annotations

import time
from typing import Any

from mpreg.runner.plan import TrialSpec
from mpreg.runner.session import ProgressLike, RunSummary


class RichProgress(ProgressLike):
    """Progress for `mpreg run` (a live bar in a terminal, plain lines in a log).

    ``show_outcomes`` adds the successes so far per key of the summary (settings, or blinding
    codes in a blinded study); off by default, since per arm they are an interim look.
    """

    def __init__(self, enabled: bool = True, show_outcomes: bool = False) -> None:
        self.enabled = enabled
        self.show_outcomes = show_outcomes
        self._progress = None
        self._task = None
        self._t0 = 0.0

    def start(self, total: int) -> None:
        if not self.enabled:
            return
        from rich.progress import BarColumn, MofNCompleteColumn, TextColumn

        from mpreg.runner.console_progress import progress_bar

        self._progress = progress_bar(
            TextColumn("[bold]trials"), BarColumn(), MofNCompleteColumn(),
            TextColumn("{task.fields[rate]}"), TextColumn("{task.fields[counts]}"),
        )  # fmt: skip
        self._task = self._progress.add_task("run", total=total, rate="", counts="")
        self._t0 = time.monotonic()
        self._progress.start()

    def advance(self, spec: TrialSpec, record: dict[str, Any], summary: RunSummary) -> None:
        if self._progress is None:
            return
        minutes = max(time.monotonic() - self._t0, 1e-9) / 60.0
        counts = ""
        if self.show_outcomes:
            counts = " ".join(f"{k} {summary.successes[k]}/{n}" for k, n in summary.trials.items())
        self._progress.update(
            self._task, advance=1, rate=f"{summary.logged / minutes:.1f}/min", counts=counts
        )

    def stop(self) -> None:
        if self._progress is not None:
            self._progress.stop()
