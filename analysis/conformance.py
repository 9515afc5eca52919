"""Conformance of a ledger with its locked protocol: every deviation, its kind and its trials.

``check(ledger, protocol_id=None) -> list[Deviation]``. A *violation* invalidates the
preregistered analysis as it stands (``mpreg replicate check`` exits 1, ``verdict`` refuses
without ``--allow-deviations``); a *warning* is reported with the verdict but does not block
it. The kinds (documented in ``docs/protocol.md``):

chain, protocol_tampered, amendment, no_schedule, schedule_mismatch, missing_trials,
extra_trials, outside_schedule, slot_mismatch, out_of_order, pre_lock, superseded,
unattached, checkpoint_setting, checkpoint_weights, checkpoint_demos, checkpoint_config,
demos_unpinned, training_runs, training_mode, criteria, condition_magnitudes, observation,
interruption, inert_condition, correction_reason, exclusion, relabel, rehearsal.

A trial is *attached* to the protocol when its ``protocol_id`` is the protocol's or its
``slot_id`` is one of the protocol's slots; only attached trials are analysed.

Each kind has its own ``_check_<kind>(out, ctx)`` function reading a shared ``_Context``
(``conformance_context``: the protocol, its schedule, the trials sorted by attachment); the
checks of the protocol, schedule, trials and corrections are in ``conformance_trials``, those
of the checkpoints and training runs in ``conformance_checkpoints``; ``CHECKS`` lists them and
``check`` runs them all. A new rule is a new function added to ``CHECKS``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from mpreg.analysis.conformance_checkpoints import (
    _check_checkpoint_config,
    _check_checkpoint_demos,
    _check_checkpoint_setting,
    _check_checkpoint_weights,
    _check_demos_unpinned,
    _check_training_mode,
    _check_training_runs,
)
from mpreg.analysis.conformance_context import (
    INTERRUPTED,
    PLACEHOLDER_REASONS,
    VIOLATION,
    WARNING,
    Deviation,
    _Collector,
    _Context,
    is_placeholder_reason,
    violations,
)
from mpreg.analysis.conformance_trials import (
    UNBLINDED_MARK,
    _check_amendment,
    _check_chain,
    _check_condition_magnitudes,
    _check_correction_reason,
    _check_criteria,
    _check_exclusion,
    _check_extra_trials,
    _check_inert_condition,
    _check_interruption,
    _check_missing_trials,
    _check_observation,
    _check_out_of_order,
    _check_outside_schedule,
    _check_pre_lock,
    _check_protocol_tampered,
    _check_protocol_texts,
    _check_rehearsal,
    _check_relabel,
    _check_schedule,
    _check_slot_mismatch,
    _check_superseded,
    _check_unattached,
    _check_unblinded,
)
from mpreg.ledger.errors import MpregError

__all__ = [
    "CHECKS", "INTERRUPTED", "PLACEHOLDER_REASONS", "UNBLINDED_MARK", "VIOLATION", "WARNING",
    "Deviation", "check", "is_placeholder_reason", "summary", "violations",
]  # fmt: skip


def check(ledger: Any, protocol_id: int | None = None) -> list[Deviation]:
    """Every deviation of the ledger from the locked protocol (the one in force by default)."""
    from mpreg.ledger.protocol import locked_protocol

    out = _Collector()
    rows = ledger.protocols()
    if not rows:
        raise MpregError("no protocol is locked in this ledger (run `mpreg replicate init`)")
    row = (
        rows[-1]
        if protocol_id is None
        else next((r for r in rows if int(r["id"]) == protocol_id), None)
    )
    if row is None:
        raise MpregError(f"no locked protocol with id {protocol_id}")
    _check_chain(out, ledger)
    _check_protocol_texts(out, rows)
    try:
        lp = locked_protocol(ledger, int(row["id"]))
    except MpregError as exc:
        out.add("protocol_tampered", VIOLATION, f"protocol {row['id']} cannot be read: {exc}")
        return out.result()
    ctx = _Context(
        ledger=ledger,
        rows=rows,
        row=row,
        lp=lp,
        trials=ledger.trials(),
        slots=ledger.slots(int(row["id"])),
        checkpoints={int(c["id"]): c for c in ledger.checkpoints()},
    )
    _attach(ctx)
    for run_check in CHECKS:
        run_check(out, ctx)
    return out.result()


def _attach(ctx: _Context) -> None:
    """Sort the trials: attached to this protocol (analysed, or in an undeclared cell),
    rehearsals on the AUBO simulator, logged under another version, recorded before the lock
    without protocol/slot, or recorded after it without them. The rule is
    `mpreg.analysis.scope`'s, the one the report and the verdict analyse by."""
    from mpreg.analysis.scope import labels, protocol_selection

    bucket = {
        "analysed": ctx.attached,
        "undeclared_cell": ctx.attached,
        "rehearsal": ctx.rehearsal,
        "other_protocol": ctx.superseded,
        "before_lock": ctx.pre_lock_free,
        "unattached": ctx.unattached,
    }
    scope = labels(ctx.ledger, protocol_selection(ctx.lp))
    for t in ctx.trials:
        bucket[scope[int(t["id"])]].append(t)


# the stored texts' part of ``protocol_tampered`` run before the protocol is read).
CHECKS: tuple[Callable[[_Collector, _Context], None], ...] = (
    _check_protocol_tampered,
    _check_amendment,
    _check_schedule,
    _check_superseded,
    _check_unattached,
    _check_unblinded,
    _check_rehearsal,
    _check_pre_lock,
    _check_outside_schedule,
    _check_slot_mismatch,
    _check_checkpoint_setting,
    _check_criteria,
    _check_condition_magnitudes,
    _check_observation,
    _check_interruption,
    _check_missing_trials,
    _check_extra_trials,
    _check_out_of_order,
    _check_checkpoint_weights,
    _check_checkpoint_demos,
    _check_demos_unpinned,
    _check_checkpoint_config,
    _check_training_runs,
    _check_training_mode,
    _check_inert_condition,
    _check_correction_reason,
    _check_exclusion,
    _check_relabel,
)


def summary(devs: list[Deviation]) -> dict[str, int]:
    """Counts of violations and warnings."""
    v = sum(1 for d in devs if d.severity == VIOLATION)
    return {"violations": v, "warnings": len(devs) - v}
