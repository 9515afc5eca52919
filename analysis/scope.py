"""Which trials an analysis covers: defined here once, for `report`, `replicate verdict` and
`replicate check`.

On a ledger with a locked protocol, the *analysed* trials are the protocol's: attached to it
(logged with its id, or in one of its schedule's slots), not rehearsals on the AUBO simulator,
and in a setting and condition it declares. Every other trial is left out, for one reason
(first that applies, in this order):

- ``rehearsal``: run on the AUBO simulator (``runner = 'rehearsal'``), never study evidence
  (left out in every scope, "all" included);
- ``undeclared_cell``: attached, but in a setting or condition the protocol does not declare;
- ``other_protocol``: logged under another locked protocol (an earlier or later version);
- ``before_lock``: recorded before the protocol was locked, without a protocol or slot;
- ``unattached``: recorded after the lock without the protocol's id or one of its slots.

Without a locked protocol, or when asked for all trials (``--all-trials``), every trial is
analysed except the rehearsals, which are never study evidence and are left out (and counted)
under every scope. The ledger room turns the rule into one SQL ``CASE`` expression over the
``trials`` table (`mpreg.ledger.readout`, from the `Selection` a `Scope` carries), so the
report's aggregates (any size) and the verdict's and check's trial lists sort trials by the
same text; nothing here reads the tables.

A trial in scope that an ``exclude`` correction removes is counted apart
(``excluded_by_correction``): ``analysed`` is the trials in scope after exclusions, the sum of
the report's and the verdict's per-setting ``trials``, so that recorded = analysed +
excluded_by_correction + every left-out count. (The per-trial label stays ``'analysed'`` for
such a trial: the label says which scope it is in; corrections are applied after it.)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from mpreg.ledger import readout
from mpreg.ledger.errors import MpregError
from mpreg.ledger.readout import ANALYSED, EVERY_TRIAL, Selection

REASONS: dict[str, str] = {
    "rehearsal": "run on the AUBO simulator (rehearsal), never study evidence",
    "undeclared_cell": "attached to the protocol but in a setting or condition it does not declare",
    "other_protocol": "logged under another locked protocol version",
    "before_lock": "recorded before the protocol was locked, without a protocol or slot",
    "unattached": "recorded after the lock without the protocol's id or one of its slots",
}


@dataclass(frozen=True)
class Scope:
    """The trials an analysis covers, and what it leaves out (counts per reason)."""

    mode: str  # "protocol": the locked protocol's trials; "all": every trial but rehearsals
    recorded: int  # trials in the ledger
    analysed: int  # trials in scope after exclusions by correction
    left_out: dict[str, int] = field(default_factory=dict)  # reason -> trials (non-zero only)
    protocol: dict[str, Any] | None = None  # id, title, version, sha256 (mode "protocol")
    selection: Selection | None = None  # the rule's input (None: every trial, rehearsals too)
    excluded_by_correction: int = 0  # trials in scope that an exclude correction removes
    # non-null values per metric column over the trials in scope (exclusions included)
    metric_counts: dict[str, int] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """The scope as the report's and the verdict's JSON give it."""
        return {
            "trials": self.mode,
            "protocol": self.protocol,
            "recorded": self.recorded,
            "analysed": self.analysed,
            "excluded_by_correction": self.excluded_by_correction,
            "left_out": [
                {"reason": k, "trials": self.left_out[k], "why": REASONS[k]}
                for k in REASONS
                if self.left_out.get(k)
            ],
        }

    def describe(self, hint: str | None = None) -> list[str]:
        """One line on what is analysed, then one per reason something was left out."""
        return describe(self.to_dict(), hint)


ALL_TRIALS_HINT = "--all-trials analyses every trial but rehearsals"


def describe(scope: dict[str, Any], hint: str | None = None) -> list[str]:
    """Lines for a scope dict (as `Scope.to_dict` gives it), for Markdown, HTML and tables;
    ``hint`` (e.g. `ALL_TRIALS_HINT`) is added to the first line of a protocol scope."""
    p = scope.get("protocol")
    excluded = int(scope.get("excluded_by_correction") or 0)
    if scope["trials"] == "protocol" and p:
        head = (
            f"Analysed: the {scope['analysed']} trials of locked protocol {p['id']} "
            f"({p['title']} v{p['version']}, sha256 {p['sha256'][:12]}) out of "
            f"{scope['recorded']} in the ledger"
        )
        if not scope["left_out"] and not excluded:
            head += "; none left out"
        lines = [head + (f" ({hint})." if hint else ".")]
        if p.get("registration"):
            lines.append(f"Preregistered at {p['registration']}.")
    elif scope["left_out"] or excluded:
        but = " and ".join(
            w
            for w, n in (("rehearsals", scope["left_out"]), ("exclusions by correction", excluded))
            if n
        )
        lines = [
            f"Analysed: every trial in the ledger except {but} ({scope['analysed']} of "
            f"{scope['recorded']})."
        ]
    else:
        lines = [f"Analysed: every trial in the ledger ({scope['recorded']})."]
    for r in scope["left_out"]:
        lines.append(f"Left out: {r['trials']} trial(s) {r['why']} ({r['reason']}).")
    if excluded:
        lines.append(
            f"Excluded by correction: {excluded} trial(s) in scope, removed by an exclude "
            "correction (listed under corrections)."
        )
    return lines


def trial_scope(
    ledger: Any, protocol_id: int | None = None, all_trials: bool = False, counts: Any = None
) -> Scope:
    """The analysed trials of this ledger: its locked protocol's (the one in force, or
    ``protocol_id``), or every trial but the rehearsals when it has none or ``all_trials`` is
    given. ``counts``: a function of the `Selection` giving its `readout.ScopeCounts`
    (default `readout.scope_counts`; the report passes the pass that also reads its cells)."""
    count = counts or (lambda sel: readout.scope_counts(ledger, sel))
    if all_trials or not ledger.protocols():
        if protocol_id is not None and not all_trials:
            raise MpregError(f"no locked protocol with id {protocol_id}")
        recorded, labels, gone, metrics = count(EVERY_TRIAL)
        left = {k: n for k, n in labels.items() if k != ANALYSED}
        return Scope("all", recorded, recorded - sum(left.values()) - gone, left, None,
                     EVERY_TRIAL, gone, metrics)  # fmt: skip
    from mpreg.ledger.protocol import locked_protocol

    lp = locked_protocol(ledger, protocol_id)
    p = lp.protocol
    selection = protocol_selection(lp)
    recorded, labels, gone, metrics = count(selection)
    labels = dict(labels)
    analysed = labels.pop(ANALYSED, 0) - gone
    info = {"id": lp.id, "title": p.title, "version": p.version, "sha256": lp.sha256}
    if p.identity.registration:  # only when stated: reports of other protocols unchanged
        info["registration"] = p.identity.registration
    return Scope("protocol", recorded, analysed, labels, info, selection, gone, metrics)


def protocol_selection(lp: Any) -> Selection:
    """The trials a `LockedProtocol` covers, as the ledger room reads them."""
    p = lp.protocol
    return Selection(int(lp.id), tuple(p.setting_names), tuple(p.condition_names), lp.locked_at)


def labels(ledger: Any, selection: Selection | None) -> dict[int, str]:
    """trial id -> ``'analysed'`` or the reason it is left out, for every trial in the ledger
    (``selection`` from `protocol_selection`; None: every trial is analysed)."""
    return readout.trial_labels(ledger, selection)


def scope_of_trials(ledger: Any, scope: Scope) -> dict[int, str]:
    """trial id -> ``'analysed'`` or the reason it is left out (every trial in the ledger)."""
    return labels(ledger, scope.selection)
