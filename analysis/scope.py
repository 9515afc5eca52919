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
under every scope. The rule is one SQL ``CASE`` expression over the ``trials`` table, so the
report's aggregates (SQL, any size) and the verdict's and check's trial lists (Python) sort
trials by the same text.

A trial in scope that an ``exclude`` correction removes is counted apart
(``excluded_by_correction``): ``analysed`` is the trials in scope after exclusions, the sum of
the report's and the verdict's per-setting ``trials``, so that recorded = analysed +
excluded_by_correction + every left-out count. (The per-trial label stays ``'analysed'`` for
such a trial: the label says which scope it is in; corrections are applied after it.)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from mpreg.ledger.errors import MpregError

ANALYSED = "analysed"
REASONS: dict[str, str] = {
    "rehearsal": "run on the AUBO simulator (rehearsal), never study evidence",
    "undeclared_cell": "attached to the protocol but in a setting or condition it does not declare",
    "other_protocol": "logged under another locked protocol version",
    "before_lock": "recorded before the protocol was locked, without a protocol or slot",
    "unattached": "recorded after the lock without the protocol's id or one of its slots",
}


# The "all" scope: every trial but the rehearsals (the first branch of `scope_case_sql`).
REHEARSAL_WHEN = "WHEN runner = 'rehearsal' THEN 'rehearsal'"
ALL_CASE_SQL = f"CASE {REHEARSAL_WHEN} ELSE '{ANALYSED}' END"


def _lit(value: str) -> str:
    """A SQL string literal (the values come from the ledger's own protocol rows)."""
    return "'" + str(value).replace("'", "''") + "'"


def scope_case_sql(
    protocol_id: int,
    settings: tuple[str, ...],
    conditions: tuple[str, ...],
    locked_at: str,
    dialect: str = "sqlite",
) -> str:
    """The SQL expression (over an unqualified ``trials`` row) that names each trial's scope:
    ``'analysed'`` or one of `REASONS`' keys."""
    pid = int(protocol_id)
    # Timestamps are fixed-format text: compare them byte for byte on every backend.
    recorded = 'recorded_at COLLATE "C"' if dialect == "postgresql" else "recorded_at"
    in_settings = ", ".join(_lit(s) for s in settings) or "NULL"
    in_conditions = ", ".join(_lit(c) for c in conditions) or "NULL"
    attached = (
        f"(protocol_id = {pid} OR slot_id IN (SELECT id FROM slots WHERE protocol_id = {pid}))"
    )
    return (
        f"CASE {REHEARSAL_WHEN}"
        f" WHEN {attached} THEN CASE WHEN setting IN ({in_settings})"
        f" AND condition IN ({in_conditions}) THEN '{ANALYSED}' ELSE 'undeclared_cell' END"
        " WHEN protocol_id IS NOT NULL THEN 'other_protocol'"
        f" WHEN {recorded} < {_lit(locked_at)} THEN 'before_lock'"
        " ELSE 'unattached' END"
    )


@dataclass(frozen=True)
class Scope:
    """The trials an analysis covers, and what it leaves out (counts per reason)."""

    mode: str  # "protocol": the locked protocol's trials; "all": every trial but rehearsals
    recorded: int  # trials in the ledger
    analysed: int  # trials in scope after exclusions by correction
    left_out: dict[str, int] = field(default_factory=dict)  # reason -> trials (non-zero only)
    protocol: dict[str, Any] | None = None  # id, title, version, sha256 (mode "protocol")
    case_sql: str | None = None  # the CASE expression (None: every trial, rehearsals too)
    excluded_by_correction: int = 0  # trials in scope that an exclude correction removes

    @property
    def where_sql(self) -> str | None:
        """A predicate on ``trials`` rows selecting the analysed ones (None: all of them)."""
        return None if self.case_sql is None else f"({self.case_sql}) = '{ANALYSED}'"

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


def _excluded_in_scope(conn: Any, case_sql: str) -> int:
    """How many trials in scope (``case_sql`` labels them analysed) an exclude correction
    removes: the same rule the report's cells and the verdict's counts apply."""
    sql = (
        "SELECT COUNT(*) FROM trials WHERE id IN (SELECT trial_id FROM corrections "
        f"WHERE action = 'exclude') AND ({case_sql}) = '{ANALYSED}'"
    )
    return int(conn.exec_driver_sql(sql).scalar() or 0)


def trial_scope(ledger: Any, protocol_id: int | None = None, all_trials: bool = False) -> Scope:
    """The analysed trials of this ledger: its locked protocol's (the one in force, or
    ``protocol_id``), or every trial but the rehearsals when it has none or ``all_trials`` is
    given."""
    rows = ledger.protocols()
    with ledger.engine.connect() as conn:
        recorded = int(conn.exec_driver_sql("SELECT COUNT(*) FROM trials").scalar() or 0)
        if all_trials or not rows:
            if protocol_id is not None and not all_trials:
                raise MpregError(f"no locked protocol with id {protocol_id}")
            rehearsals = int(
                conn.exec_driver_sql(
                    "SELECT COUNT(*) FROM trials WHERE runner = 'rehearsal'"
                ).scalar()
                or 0
            )
            left = {"rehearsal": rehearsals} if rehearsals else {}
            gone = _excluded_in_scope(conn, ALL_CASE_SQL)
            in_scope = recorded - rehearsals
            return Scope("all", recorded, in_scope - gone, left, None, ALL_CASE_SQL, gone)
        from mpreg.ledger.protocol import locked_protocol

        lp = locked_protocol(ledger, protocol_id)
        p = lp.protocol
        case = protocol_case_sql(ledger, lp)
        counts = {
            str(k): int(n)
            for k, n in conn.exec_driver_sql(
                f"SELECT {case} AS scope, COUNT(*) FROM trials GROUP BY 1"
            )
        }
        gone = _excluded_in_scope(conn, case)
    analysed = counts.pop(ANALYSED, 0) - gone
    info = {"id": lp.id, "title": p.title, "version": p.version, "sha256": lp.sha256}
    if p.identity.registration:  # only when stated: reports of other protocols unchanged
        info["registration"] = p.identity.registration
    return Scope("protocol", recorded, analysed, counts, info, case, gone)


def protocol_case_sql(ledger: Any, lp: Any) -> str:
    """`scope_case_sql` for a `LockedProtocol` of this ledger (its backend's dialect)."""
    p = lp.protocol
    return scope_case_sql(
        lp.id, p.setting_names, p.condition_names, lp.locked_at, ledger.engine.dialect.name
    )


def labels(ledger: Any, case_sql: str | None) -> dict[int, str]:
    """trial id -> ``'analysed'`` or the reason it is left out, for every trial in the ledger
    (``case_sql`` from `protocol_case_sql`; None: every trial is analysed)."""
    expr = f"'{ANALYSED}'" if case_sql is None else case_sql
    with ledger.engine.connect() as conn:
        return {int(i): str(s) for i, s in conn.exec_driver_sql(f"SELECT id, {expr} FROM trials")}


def scope_of_trials(ledger: Any, scope: Scope) -> dict[int, str]:
    """trial id -> ``'analysed'`` or the reason it is left out (every trial in the ledger)."""
    return labels(ledger, scope.case_sql)
