"""The ledger's reads of its trials for analysis: defined here once, with the corrections rule.

The corrections rule -- a trial's effective outcome is its logged ``success`` unless a
``relabel`` correction names another (the latest relabel, by correction id, wins), and a trial
with an ``exclude`` correction is left out -- is the view ``trials_effective``
(`mpreg.ledger.schema.EFFECTIVE_VIEW_SQL`), stored in every ledger file so that SQL users
(Datasette, ``sqlite3``) read the same thing. Every reader of effective outcomes in mpreg
reads that view: `trials`, `summary`, and, for speed at 10^6 trials, `cells` and `metric_rows`
aggregate the raw ``trials`` table and fold in the few corrected trials read through the view
(the view's correlated subqueries then run for those rows only).

Analysis (``mpreg.analysis``) receives data from here -- count cells, correction rows, metric
arrays, trial labels -- never SQL text: the trials an analysis covers travel as a `Selection`
(a locked protocol's id, declared cells and lock time, or every trial but rehearsals), which
this module turns into SQL per backend (SQLite 0/1 and PostgreSQL booleans read alike).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

from sqlalchemy import case, column, func, select, table, true
from sqlalchemy.engine import Connection

from mpreg.ledger import schema as S
from mpreg.ledger.chain import GENESIS
from mpreg.ledger.vocabulary import METRICS

ANALYSED = "analysed"  # a trial's scope label when the analysis covers it
REHEARSAL_RUNNER = "rehearsal"  # the runner of a trial run on the AUBO simulator
SOURCE_SUFFIX = "(trial-level; corrections applied)"
# every scope label `_label_sql` gives, the covered one first
LABELS = (ANALYSED, "rehearsal", "undeclared_cell", "other_protocol", "before_lock", "unattached")


@dataclass(frozen=True)
class Selection:
    """Which trials an analysis covers: a locked protocol's (``protocol_id`` with its declared
    ``settings`` and ``conditions`` and its ``locked_at`` time), or, with ``protocol_id``
    None, every trial but the rehearsals (see `mpreg.analysis.scope` for the rule's reasons)."""

    protocol_id: int | None = None
    settings: tuple[str, ...] = ()
    conditions: tuple[str, ...] = ()
    locked_at: str = ""


EVERY_TRIAL = Selection()  # every trial but the rehearsals


# ------------------------------------------------------------------ SQL text (private)
def _lit(value: Any) -> str:
    """A SQL string literal (the values come from the ledger's own rows)."""
    return "'" + str(value).replace("'", "''") + "'"


def _label_sql(sel: Selection, dialect: str, codes: bool = False) -> str:
    """The SQL expression (over an unqualified ``trials`` row) naming each trial's scope label:
    ``'analysed'`` or the reason it is left out (``codes``: its index in `LABELS` instead,
    which a scan packs without comparing strings)."""

    def out(label: str) -> str:
        return str(LABELS.index(label)) if codes else _lit(label)

    rehearsal = f"WHEN runner = {_lit(REHEARSAL_RUNNER)} THEN {out('rehearsal')}"
    if sel.protocol_id is None:
        return f"CASE {rehearsal} ELSE {out(ANALYSED)} END"
    pid = int(sel.protocol_id)
    # Timestamps are fixed-format text: compare them byte for byte on every backend.
    recorded = 'recorded_at COLLATE "C"' if dialect == "postgresql" else "recorded_at"
    in_settings = ", ".join(_lit(s) for s in sel.settings) or "NULL"
    in_conditions = ", ".join(_lit(c) for c in sel.conditions) or "NULL"
    attached = (
        f"(protocol_id = {pid} OR slot_id IN (SELECT id FROM slots WHERE protocol_id = {pid}))"
    )
    return (
        f"CASE {rehearsal}"
        f" WHEN {attached} THEN CASE WHEN setting IN ({in_settings})"
        f" AND condition IN ({in_conditions}) THEN {out(ANALYSED)}"
        f" ELSE {out('undeclared_cell')} END"
        f" WHEN protocol_id IS NOT NULL THEN {out('other_protocol')}"
        f" WHEN {recorded} < {_lit(sel.locked_at)} THEN {out('before_lock')}"
        f" ELSE {out('unattached')} END"
    )


def _where_sql(sel: Selection | None, dialect: str) -> str | None:
    """A predicate on ``trials`` rows selecting the covered ones (None: every trial)."""
    return None if sel is None else f"({_label_sql(sel, dialect)}) = '{ANALYSED}'"


def scope_where(ledger: Any, sel: Selection | None) -> str:
    """The covered trials' SQL predicate over an unqualified row, for SQL users of the ledger
    (Datasette's canned queries): ``1 = 1`` for every trial."""
    return _where_sql(sel, ledger.engine.dialect.name) or "1 = 1"


def _scalar(conn: Any, sql: str) -> int:
    return int(conn.exec_driver_sql(sql).scalar() or 0)


# ------------------------------------------------------------------------ scope reads
class ScopeCounts(NamedTuple):
    """What `mpreg.analysis.scope.trial_scope` reports, from one pass over ``trials``."""

    recorded: int  # trials in the ledger
    labels: dict[str, int]  # trials per scope label (`ANALYSED` or why a trial is left out)
    gone: int  # covered trials that an ``exclude`` correction removes
    metrics: dict[str, int]  # non-null values per metric column over the covered trials


def scope_counts(ledger: Any, sel: Selection) -> ScopeCounts:
    """Trials per scope label and the covered trials' metric counts (one GROUP BY, which
    `trial_rows` then need not repeat), and the covered trials an exclusion removes."""
    label = _label_sql(sel, ledger.engine.dialect.name)
    metric_counts = "".join(f", COUNT({m})" for m in METRICS)
    with ledger.engine.connect() as conn:
        rows = conn.exec_driver_sql(
            f"SELECT {label} AS scope, COUNT(*){metric_counts} FROM trials GROUP BY 1"
        ).fetchall()
        gone = _scalar(
            conn,
            "SELECT COUNT(*) FROM trials WHERE id IN (SELECT trial_id FROM corrections "
            f"WHERE action = 'exclude') AND ({label}) = '{ANALYSED}'",
        )
    labels = {str(r[0]): int(r[1]) for r in rows}
    covered = [r for r in rows if r[0] == ANALYSED]
    metrics = {m: int(covered[0][2 + i] or 0) if covered else 0 for i, m in enumerate(METRICS)}
    return ScopeCounts(sum(labels.values()), labels, gone, metrics)


def trial_labels(ledger: Any, sel: Selection | None) -> dict[int, str]:
    """trial id -> ``'analysed'`` or the reason it is left out, for every trial in the ledger
    (None: every trial is analysed, rehearsals too)."""
    expr = f"'{ANALYSED}'" if sel is None else _label_sql(sel, ledger.engine.dialect.name)
    with ledger.engine.connect() as conn:
        return {int(i): str(s) for i, s in conn.exec_driver_sql(f"SELECT id, {expr} FROM trials")}


# ------------------------------------------------------------------------ count cells
CELL_KEY = ("setting", "condition", "checkpoint_id")


def cells(ledger: Any, sel: Selection | None = None) -> list[dict[str, Any]]:
    """Setting x condition x checkpoint counts over the covered trials, corrections applied:
    ``setting, condition, checkpoint_id, recorded, aborts, trials, successes, excluded,
    relabelled`` and ``n_<metric>`` (each metric column's non-null values), all ints but the
    names, sorted by setting, condition, checkpoint id: from one pass over the trials
    (`mpreg.ledger.readout_scan`)."""
    return trial_rows(ledger, sel).cells()


def trial_rows(ledger: Any, sel: Selection | None = None, metrics: Sequence[str] | None = None):
    """The covered trials as arrays (`mpreg.ledger.readout_scan.TrialRows`), with the metric
    columns ``metrics`` (default: those holding a value in a covered trial): the cells
    (``.cells()``), the metric arrays (``.metric_view(...)``) and the scope's counts
    (``.scope_counts()``, as `scope_counts` gives them) of one read."""
    from mpreg.ledger.readout_scan import load

    code = None if sel is None else _label_sql(sel, ledger.engine.dialect.name, codes=True)
    return load(ledger, code, LABELS, metrics)


def corrections(ledger: Any, sel: Selection | None = None) -> list[dict[str, Any]]:
    """The ledger's corrections, oldest first; only those of covered trials with ``sel``."""
    with ledger.engine.connect() as conn:
        rows = [
            dict(r._mapping)
            for r in conn.execute(select(S.corrections).order_by(S.corrections.c.id))
        ]
        where = _where_sql(sel, ledger.engine.dialect.name)
        if where is None or not rows:
            return rows
        keep = {
            int(i)
            for (i,) in conn.exec_driver_sql(
                f"SELECT id FROM trials WHERE {where} AND id IN (SELECT trial_id FROM corrections)"
            )
        }
    return [c for c in rows if int(c["trial_id"]) in keep]


# ----------------------------------------------------------------------- metric arrays
def metric_rows(
    ledger: Any,
    sel: Selection | None,
    settings: Sequence[str],
    metrics: Sequence[str] | None = None,
    conditions: Sequence[str] | None = None,
):
    """Kept covered trials' metrics as arrays: ``(setting codes, effective success 0/1,
    values[n, k], metrics)`` (None when no metric or setting), trials of other settings and
    trials without any of ``metrics`` (default: the metric columns holding a value) left out.

    Setting codes index ``settings``. With ``conditions``, two columns follow the metrics in
    ``values``: the trial's checkpoint id and its condition's index in ``conditions``
    (``len(conditions)`` for another). Uncorrected trials first, in rowid order, then the
    corrected ones by id (`trial_rows`, one read)."""
    if not settings or (metrics is not None and not list(metrics)):
        return None
    rows = trial_rows(ledger, sel, metrics)  # None: the columns holding a value (one count)
    if not rows.metrics:
        return None
    return rows.metric_view(settings, list(rows.metrics), conditions)


# -------------------------------------------------------------------------- trial rows
def _effective_view():
    cols = [c.name for c in S.trials.columns] + ["excluded", "effective_success"]
    return table(S.EFFECTIVE_VIEW, *[column(c) for c in cols])


def trials(
    ledger: Any,
    setting: str | None = None,
    condition: str | None = None,
    runner: str | None = None,
    protocol_id: int | None = None,
    include_excluded: bool = True,
    limit: int | None = None,
) -> list[dict[str, Any]]:
    """Trials with corrections applied (``excluded``, ``effective_success``), by id."""
    from mpreg.ledger.records import to_int

    view = _effective_view()
    stmt = select(view, S.checkpoints.c.sha256.label("checkpoint_sha256")).join(
        S.checkpoints, S.checkpoints.c.id == view.c.checkpoint_id
    )
    if setting:
        stmt = stmt.where(view.c.setting == setting)
    if condition:
        stmt = stmt.where(view.c.condition == condition)
    if runner:
        stmt = stmt.where(view.c.runner == runner)
    if protocol_id is not None:
        stmt = stmt.where(view.c.protocol_id == protocol_id)
    if not include_excluded:
        stmt = stmt.where(view.c.excluded == 0)
    stmt = stmt.order_by(view.c.id)
    if limit:
        stmt = stmt.limit(to_int(limit, "limit", 0, S.INT64_MAX))
    with ledger.engine.connect() as conn:
        rows = conn.execute(stmt).fetchall()
    out = []
    for r in rows:
        d = dict(r._mapping)
        for k in ("success", "aborted", "excluded", "effective_success"):
            d[k] = bool(d[k])
        out.append(d)
    return out


def summary(ledger: Any) -> list[dict[str, Any]]:
    """Per-setting counts (corrections applied), aggregated in SQL, Table I order."""
    from mpreg.ledger.vocabulary import order_settings

    v = _effective_view()
    kept = case((v.c.excluded == 0, 1), else_=0)
    won = case(((v.c.excluded == 0) & (v.c.effective_success == true()), 1), else_=0)
    stmt = select(
        v.c.setting,
        func.count().label("recorded"),
        func.sum(kept).label("trials"),
        func.sum(won).label("successes"),
        func.sum(case((v.c.aborted == true(), 1), else_=0)).label("aborts"),
    ).group_by(v.c.setting)
    with ledger.engine.connect() as conn:
        rows = {r.setting: dict(r._mapping) for r in conn.execute(stmt)}
    out = []
    for name in order_settings(list(rows)):
        r = rows[name]
        n, k = int(r["trials"] or 0), int(r["successes"] or 0)
        out.append(
            {
                "setting": name,
                "successes": k,
                "trials": n,
                "rate": (k / n) if n else None,
                "aborts": int(r["aborts"] or 0),
                "excluded": int(r["recorded"]) - n,
            }
        )
    return out


def summary_mix(ledger: Any) -> dict[str, int]:
    """What ``summary`` counts that is not study evidence: rehearsal trials, trials in no
    slot (off-schedule), and trials in a slot (scheduled)."""
    t = S.trials.c
    stmt = select(
        func.sum(case((t.runner == REHEARSAL_RUNNER, 1), else_=0)),
        func.sum(case((t.slot_id.is_(None), 1), else_=0)),
        func.sum(case((t.slot_id.is_not(None), 1), else_=0)),
    )
    with ledger.engine.connect() as conn:
        r, off, on = conn.execute(stmt).one()
    return {"rehearsal": int(r or 0), "off_schedule": int(off or 0), "scheduled": int(on or 0)}


def count(ledger: Any) -> int:
    """Number of trials recorded (corrections do not change it)."""
    with ledger.engine.connect() as conn:
        return int(conn.execute(select(func.count()).select_from(S.trials)).scalar_one())


# ------------------------------------------------------------------- the chains' heads
def head(ledger: Any) -> tuple[int, str]:
    """Trial count and head hash (the genesis hash for an empty ledger)."""
    return chain_head(ledger, S.trials)


def corrections_head(ledger: Any) -> tuple[int, str]:
    """Correction count and the head of the corrections' chain (genesis when none)."""
    return chain_head(ledger, S.corrections)


def quoted_head(ledger: Any) -> str:
    """What to quote: ``COUNT:HASH`` of the trials, plus ``+COUNT:HASH`` of the
    corrections when there are any (``verify --expect`` accepts both forms)."""
    return quoted(ledger.head(), ledger.corrections_head())


def heads(ledger: Any) -> dict[str, tuple[int, str]]:
    """Count and head hash of every chain, in ``verify.CHAINS`` order: ``trials``,
    ``corrections``, ``checkpoints``, ``protocols`` (the genesis hash for an empty one)."""
    from mpreg.ledger.verify import CHAINS

    with ledger.engine.connect() as conn:
        return {k: chain_head(ledger, S.metadata.tables[k], conn) for k in CHAINS}


def head_lines(ledger: Any, heads: Mapping[str, tuple[int, str]] | None = None) -> list[str]:
    """What to quote for every chain (``heads``: what ``heads()`` returned, else read
    now): ``quoted_head()`` first (as ``mpreg ledger head`` always prints it), then one
    ``KIND COUNT:HASH`` line per chain. ``verify(expect=...)`` accepts the list, or any
    of its lines."""
    heads = ledger.heads() if heads is None else heads
    first = quoted(heads["trials"], heads["corrections"])
    return [first, *(f"{k} {n}:{h}" for k, (n, h) in heads.items())]


def chain_head(ledger: Any, tbl: Any, conn: Connection | None = None) -> tuple[int, str]:
    """Row count and head hash of one chained table (the genesis hash when empty)."""
    if conn is None:
        with ledger.engine.connect() as c:
            return chain_head(ledger, tbl, c)
    row = conn.execute(select(tbl.c.id, tbl.c.hash).order_by(tbl.c.id.desc()).limit(1)).first()
    n = conn.execute(select(func.count()).select_from(tbl)).scalar_one()
    return int(n), (row[1] if row else GENESIS)


def quoted(trials: tuple[int, str], corrections: tuple[int, str]) -> str:
    """``COUNT:HASH`` of the trials, ``+COUNT:HASH`` of the corrections when there are any."""
    (n, h), (c, ch) = trials, corrections
    return f"{n}:{h}" + (f"+{c}:{ch}" if c else "")


# ---------------------------------------------------------------------- the source line
def source_line(shown: str) -> str:
    """The report's source line for a ledger shown as ``shown`` (its masked URL)."""
    return f"ledger {shown} {SOURCE_SUFFIX}"
