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
from mpreg.ledger.vocabulary import INTERRUPTED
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
        "abort_reason": INTERRUPTED, "ended_at": now,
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


class _Session:
    """One `run_plan` call's claims, writes and signal handling (its state between trials)."""

    def __init__(self, ledger: Ledger, plan: Plan, executor: Executor, summary: RunSummary,
                 me: Claimant, prepare: Callable[[TrialSpec], None] | None) -> None:  # fmt: skip
        self.ledger, self.plan, self.executor, self.summary = ledger, plan, executor, summary
        self.me, self.prepare = me, prepare
        self.hits, self.writing, self.term = 0, False, False

    def write(self, op: Callable[[], Any]) -> Any:
        """A ledger write that SIGTERM does not cut in half (see ``stop_if_terminated``)."""
        self.writing = True
        try:
            return op()
        finally:
            self.writing = False

    def stop_if_terminated(self) -> None:
        """Leave now if a stop arrived during a write."""
        if self.term:
            raise _Terminate

    def claim(self, spec: TrialSpec, start: bool) -> bool:
        """Claim the spec's slot (an ad-hoc spec has none); False: another runner has it."""
        if spec.slot_id is None:
            return True
        ok = self.write(lambda: self.ledger.claim_slot(spec.slot_id, self.me, start=start,
                                                       reclaim=self.plan.reclaim))  # fmt: skip
        self.summary.skipped += not ok
        return ok

    def hand_out(self, spec: TrialSpec) -> bool:
        """The executor's submit hook: prepare, then claim and mark the slot started."""
        if self.prepare is not None:
            self.prepare(spec)
        ok = self.claim(spec, start=True)
        self.stop_if_terminated()
        return ok

    def record_interrupted(self, spec: TrialSpec, runner: str) -> None:
        """Log an interrupted slot's trial (rule ``record``) after a claim without a start."""
        if not self.claim(spec, start=False):
            self.stop_if_terminated()
            return
        rec = _interruption_record(spec, runner)
        if self.write(lambda: _append_slot_trial(self.ledger, rec)) is None:
            self.summary.skipped += 1
        else:
            self.summary.interrupted_recorded += 1
        self.stop_if_terminated()

    def log(self, spec: TrialSpec, record: dict[str, Any]) -> bool:
        """Append a returned trial and count it; False when its slot was logged already."""
        summary = self.summary
        added = self.write(lambda: _append_slot_trial(self.ledger, record))
        if added is None:
            summary.skipped += 1
            return False
        summary.logged += 1
        summary.trial_ids.append(added["id"])
        key = spec.blind_code if self.plan.blinded and spec.blind_code else spec.setting
        summary.trials[key] += 1
        summary.successes[key] += int(bool(record["success"]))
        return True

    def on_sigint(self, _sig: int, _frame: Any) -> None:
        """The first Ctrl-C: finish what is in flight; a second: leave at once."""
        self.hits += 1
        if self.hits == 1:
            self.executor.stop()
            self.summary.stopped_early = True
        else:  # a second Ctrl-C: leave at once, as SIGTERM does (never mid-write)
            self.summary.second_interrupt = True
            self.stop_now()

    def on_sigterm(self, _sig: int, _frame: Any) -> None:
        """SIGTERM: stop at once (after the write in progress)."""
        self.executor.stop()
        self.summary.stopped_early = self.summary.terminated = True
        self.stop_now()

    def stop_now(self) -> None:
        """Unwind now, or right after the write in progress."""
        if self.writing:
            self.term = True
        else:
            raise _Terminate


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
    ses = _Session(ledger, plan, executor, summary, plan.claimant or Claimant.current(),
                   prepare or getattr(fn, "prepare", None))  # fmt: skip
    previous = signal.signal(signal.SIGINT, ses.on_sigint)
    previous_term = signal.signal(signal.SIGTERM, ses.on_sigterm)
    finished = False
    progress.start(len(plan.specs))
    try:
        try:
            for spec in plan.interrupted:
                ses.record_interrupted(spec, runner)
            for spec, record in executor.run(plan.specs, fn, submit_hook=ses.hand_out):
                if trial_note:
                    record = {**record, "note": with_note(record.get("note"), trial_note)}
                if ses.log(spec, record):
                    progress.advance(spec, record, summary)
                    if on_logged:
                        on_logged(spec, record)
                ses.stop_if_terminated()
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
