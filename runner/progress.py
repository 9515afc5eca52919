"""A rich progress bar on stderr: trials done, trials per minute, successes per setting."""

from __future__ import annotations

import time
from typing import Any

from mpreg.runner.plan import TrialSpec
from mpreg.runner.session import ProgressLike, RunSummary


class RichProgress(ProgressLike):
    """Progress for `mpreg run`; shows blinding codes instead of settings when blinded."""

    def __init__(self, enabled: bool = True) -> None:
        self.enabled = enabled
        self._progress = None
        self._task = None
        self._t0 = 0.0

    def start(self, total: int) -> None:
        if not self.enabled:
            return
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

        self._progress = Progress(
            TextColumn("[bold]trials"), BarColumn(), MofNCompleteColumn(),
            TextColumn("{task.fields[rate]}"), TextColumn("{task.fields[counts]}"),
            console=Console(stderr=True), transient=False,
        )  # fmt: skip
        self._task = self._progress.add_task("run", total=total, rate="", counts="")
        self._t0 = time.monotonic()
        self._progress.start()

    def advance(self, spec: TrialSpec, record: dict[str, Any], summary: RunSummary) -> None:
        if self._progress is None:
            return
        minutes = max(time.monotonic() - self._t0, 1e-9) / 60.0
        counts = " ".join(f"{k} {summary.successes[k]}/{n}" for k, n in summary.trials.items())
        self._progress.update(
            self._task, advance=1, rate=f"{summary.logged / minutes:.1f}/min", counts=counts
        )

    def stop(self) -> None:
        if self._progress is not None:
            self._progress.stop()
