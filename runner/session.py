"""A run session: execute a plan, log each trial durably as it ends, survive Ctrl-C and kills.

Before a slot's trial is handed out, its checkpoint is checked and loaded here (the trial
function's ``prepare``), then the slot is claimed and marked started in one transaction
(``Ledger.claim_slot``); a slot another runner holds or has logged is skipped, so any number
of runners on one schedule finish it together, each slot run once. A trial is appended (one
transaction) as soon as it ends, in plan order. A rerun after a kill picks up exactly the
slots with no trial and no live claim. The first Ctrl-C lets the trials in flight finish and
be logged, then stops; a second one, or SIGTERM, stops at once and ends the workers, leaving
the slots in flight to the protocol's interruption rule on the next run.
"""

from __future__ import annotations

import signal
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from mpreg.ledger.claims import Claimant
from mpreg.ledger.clock import utcnow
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
    skipped: int = 0  # slots another runner claimed or logged first
    terminated: bool = False  # stopped by SIGTERM: the trials in flight were abandoned
    second_interrupt: bool = False  # stopped by a second Ctrl-C: likewise abandoned


def stop_notice(summary: RunSummary) -> tuple[int, str] | None:
    """How a session stopped by a signal ends its command: (exit status, message), the same
    for `mpreg run` and `mpreg rehearse`; None when it was not stopped."""
    if summary.terminated:
        return 143, "stopped by SIGTERM; the trials in flight were abandoned"
    if summary.second_interrupt:
        return 130, (
            f"stopped by a second Ctrl-C after logging {summary.logged} trial(s); "
            "the trials in flight were abandoned, not logged"
        )
    if summary.stopped_early:
        return 130, "stopped by Ctrl-C after logging the trials in flight"
    return None


class _Terminate(BaseException):
    """Raised by the SIGTERM handler to leave whatever the session is waiting on."""


class SessionInterrupted(KeyboardInterrupt):
    """A second Ctrl-C stopped the session: raised by `run_plan` once it has cleaned up (no
    write cut in half, the workers ended), with the ``summary`` of what it logged."""

    def __init__(self, summary: RunSummary) -> None:
        super().__init__("stopped by a second Ctrl-C")
        self.summary = summary


def _append_slot_trial(ledger: Ledger, record: dict[str, Any]) -> dict[str, Any] | None:
    """Append a record; None when its slot already has a trial (another runner logged it)."""
    try:
        return ledger.append_trial(record)
    except Exception:
        sid = record.get("slot_id")
        if sid is not None and ledger.slot_trial(int(sid)) is not None:
            return None  # never twice: the trial already logged for this slot stands
        raise


def _interruption_record(spec: TrialSpec, runner: str) -> dict[str, Any]:
    now = utcnow()
    return {
        "setting": spec.setting, "condition": spec.condition, "seed": spec.seed,
        "checkpoint_id": spec.checkpoint_id, "runner": runner, "success": False, "abort": True,
        "abort_reason": "interrupted", "ended_at": now,
        "note": "trial interrupted before it was logged; recorded per the protocol's rule",
        "protocol_id": spec.protocol_id, "slot_id": spec.slot_id, "run_params": spec.run_params,
    }  # fmt: skip


def with_note(note: str | None, extra: str) -> str:
    """A trial's note with ``extra`` appended (its own line)."""
    return f"{note}\n{extra}" if note else extra


def unblinding_note(claimant: Claimant, at: str) -> str:
    """What an unblinded run records in each trial it logs: who looked, from where, when."""
    return (  # `replicate check` finds these by their first word (conformance.UNBLINDED_MARK)
        "unblinded: this trial's outcome was shown per blinding code as it was logged "
        f"(mpreg run --unblind; host {claimant.host}, pid {claimant.pid}, session "
        f"{claimant.token[:12]}, started {at})"
    )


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
    prepare: Callable[[TrialSpec], None] | None = None,
    trial_note: str | None = None,
) -> RunSummary:
    """Execute a plan's specs and append each trial to the ledger as it ends.

    ``prepare(spec)`` (default: ``fn.prepare`` if the trial function has one) runs before the
    slot is claimed and marked started; an error there leaves the slot untouched.
    ``trial_note`` is added to the note of every trial this session logs (in the trial's hash:
    e.g. that its outcome was shown per arm while the study was blinded, `mpreg run --unblind`).
    """
    summary = RunSummary()
    progress = progress or ProgressLike()
    me = plan.claimant or Claimant.current()
    prepare = prepare or getattr(fn, "prepare", None)
    state = {"hits": 0, "writing": False, "term": False}

    def write(op: Callable[[], Any]) -> Any:
        """A ledger write that SIGTERM does not cut in half (see ``stop_if_terminated``)."""
        state["writing"] = True
        try:
            return op()
        finally:
            state["writing"] = False

    def stop_if_terminated() -> None:
        if state["term"]:
            raise _Terminate

    def claim(spec: TrialSpec, start: bool) -> bool:
        if spec.slot_id is None:
            return True
        ok = write(lambda: ledger.claim_slot(spec.slot_id, me, start=start, reclaim=plan.reclaim))
        summary.skipped += not ok
        return ok

    def hand_out(spec: TrialSpec) -> bool:
        if prepare is not None:
            prepare(spec)
        ok = claim(spec, start=True)
        stop_if_terminated()
        return ok

    def on_sigint(_sig, _frame) -> None:
        state["hits"] += 1
        if state["hits"] == 1:
            executor.stop()
            summary.stopped_early = True
        else:  # a second Ctrl-C: leave at once, as SIGTERM does (never mid-write)
            summary.second_interrupt = True
            stop_now()

    def on_sigterm(_sig, _frame) -> None:
        executor.stop()
        summary.stopped_early = summary.terminated = True
        stop_now()

    def stop_now() -> None:
        if state["writing"]:
            state["term"] = True
        else:
            raise _Terminate

    previous = signal.signal(signal.SIGINT, on_sigint)
    previous_term = signal.signal(signal.SIGTERM, on_sigterm)
    finished = False
    progress.start(len(plan.specs))
    try:
        try:
            for spec in plan.interrupted:
                if not claim(spec, start=False):
                    stop_if_terminated()
                    continue
                rec = _interruption_record(spec, runner)
                if write(lambda rec=rec: _append_slot_trial(ledger, rec)) is None:
                    summary.skipped += 1
                else:
                    summary.interrupted_recorded += 1
                stop_if_terminated()
            for spec, record in executor.run(plan.specs, fn, submit_hook=hand_out):
                if trial_note:
                    record = {**record, "note": with_note(record.get("note"), trial_note)}
                added = write(lambda record=record: _append_slot_trial(ledger, record))
                if added is None:
                    summary.skipped += 1
                    stop_if_terminated()
                    continue
                summary.logged += 1
                summary.trial_ids.append(added["id"])
                key = spec.blind_code if plan.blinded and spec.blind_code else spec.setting
                summary.trials[key] += 1
                summary.successes[key] += int(bool(record["success"]))
                progress.advance(spec, record, summary)
                if on_logged:
                    on_logged(spec, record)
                stop_if_terminated()
            finished = True
        except _Terminate:
            pass  # SIGTERM / a second Ctrl-C: stop here, with `finished` still False
    finally:
        signal.signal(signal.SIGINT, previous)
        signal.signal(signal.SIGTERM, previous_term)
        progress.stop()
        if finished and not summary.terminated:
            executor.close()
        else:  # SIGTERM, a second Ctrl-C or an error: end the workers, do not wait for them
            executor.terminate()
    if summary.second_interrupt and not summary.terminated:
        raise SessionInterrupted(summary)  # callers stop as on any KeyboardInterrupt
    return summary
