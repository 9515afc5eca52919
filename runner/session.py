"""A run session: execute a plan, log each trial durably as it ends, survive Ctrl-C and kills.

Slots are marked started before their rollout; a trial is appended (one transaction) as soon
as it ends, in plan order. A rerun after a kill picks up exactly the slots with no trial. The
first Ctrl-C lets the trials in flight finish and be logged, then stops; a second one stops
at once, leaving the current slot to the protocol's interruption rule on the next run.
"""

from __future__ import annotations

import signal
import socket
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

from mpreg.ledger.errors import LedgerError
from mpreg.ledger.store import Ledger
from mpreg.runner.executors import Executor, TrialFn
from mpreg.runner.plan import Plan, TrialSpec


@dataclass
class RunSummary:
    """What a session did."""

    logged: int = 0
    interrupted_recorded: int = 0
    stopped_early: bool = False
    successes: Counter = field(default_factory=Counter)
    trials: Counter = field(default_factory=Counter)
    trial_ids: list[int] = field(default_factory=list)


def _interruption_record(spec: TrialSpec, runner: str) -> dict[str, Any]:
    now = datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")
    return {
        "setting": spec.setting, "condition": spec.condition, "seed": spec.seed,
        "checkpoint_id": spec.checkpoint_id, "runner": runner, "success": False, "abort": True,
        "abort_reason": "interrupted", "ended_at": now,
        "note": "trial interrupted before it was logged; recorded per the protocol's rule",
        "protocol_id": spec.protocol_id, "slot_id": spec.slot_id, "run_params": spec.run_params,
    }  # fmt: skip


class ProgressLike:
    """What the session reports progress to (the CLI passes a rich progress bar)."""

    def start(self, total: int) -> None: ...

    def advance(self, spec: TrialSpec, record: dict[str, Any], summary: RunSummary) -> None: ...

    def stop(self) -> None: ...


def run_plan(
    ledger: Ledger,
    plan: Plan,
    executor: Executor,
    fn: TrialFn,
    progress: ProgressLike | None = None,
    runner: str = "sim",
    on_logged: Callable[[TrialSpec, dict[str, Any]], None] | None = None,
) -> RunSummary:
    """Execute a plan's specs and append each trial to the ledger as it ends."""
    summary = RunSummary()
    progress = progress or ProgressLike()
    host = socket.gethostname()
    for spec in plan.interrupted:
        ledger.append_trial(_interruption_record(spec, runner))
        summary.interrupted_recorded += 1

    def mark(spec: TrialSpec) -> None:
        if spec.slot_id is not None:
            ledger.mark_started([spec.slot_id], host=host)

    hits = {"n": 0}

    def on_sigint(_sig, _frame) -> None:
        hits["n"] += 1
        if hits["n"] == 1:
            executor.stop()
            summary.stopped_early = True
        else:
            raise KeyboardInterrupt

    previous = signal.signal(signal.SIGINT, on_sigint)
    progress.start(len(plan.specs))
    try:
        for spec, record in executor.run(plan.specs, fn, submit_hook=mark):
            try:
                added = ledger.append_trial(record)
            except LedgerError as exc:
                if spec.slot_id is not None and "slot_id" in str(exc).lower():
                    continue  # another runner logged this slot first: never twice
                raise
            summary.logged += 1
            summary.trial_ids.append(added["id"])
            key = spec.blind_code if plan.blinded and spec.blind_code else spec.setting
            summary.trials[key] += 1
            summary.successes[key] += int(bool(record["success"]))
            progress.advance(spec, record, summary)
            if on_logged:
                on_logged(spec, record)
    finally:
        signal.signal(signal.SIGINT, previous)
        progress.stop()
        executor.close()
    return summary
