"""One pass over the covered trials, as arrays: the count cells and the metric arrays of
`mpreg.ledger.readout` both come from it, so a report reads a 10^6-trial ledger once.

Each covered trial not named by a correction is one row of ``trials`` (a sequential scan,
rowid order), its cell and outcome packed into one integer in SQL (checkpoint id, setting
code, condition code, success, abort) beside the requested metric columns, fetched in chunks
through the DB-API cursor (no per-row ORM work, no sorter); the corrected trials -- few -- come
by id through ``trials_effective``, with their exclusion and effective outcome (the
corrections rule lives in that view, `mpreg.ledger.schema.EFFECTIVE_VIEW_SQL`, only).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from mpreg.ledger import schema as S
from mpreg.ledger.readout import ScopeCounts, _lit
from mpreg.ledger.vocabulary import METRICS

_CHUNK = 200_000  # rows per fetch: the DB-API tuples of one chunk at a time
_EXACT = 2**53  # a float64 holds every integer below this exactly


@dataclass(frozen=True)
class TrialRows:
    """The covered trials as arrays (one entry per trial; uncorrected trials in table-scan
    (rowid) order, then the corrected ones by id): codes index ``settings`` and
    ``conditions``; ``success`` is the logged outcome, ``effective`` the outcome after
    corrections, ``excluded`` whether an exclude correction removes the trial;
    ``values[:, j]`` is metric ``metrics[j]`` (NaN for NULL); ``metric_counts`` counts
    non-null values per metric over every covered trial."""

    settings: tuple[str, ...]
    conditions: tuple[str, ...]
    metrics: tuple[str, ...]
    setting: Any
    condition: Any
    checkpoint: Any
    success: Any
    aborted: Any
    excluded: Any
    effective: Any
    values: Any
    metric_counts: dict[str, int]
    labels: dict[str, int]  # every trial in the ledger per scope label (non-zero only)
    gone: int  # covered trials that an exclude correction removes

    def scope_counts(self) -> ScopeCounts:
        """The pass's `mpreg.ledger.readout.ScopeCounts` (no second read)."""
        return ScopeCounts(sum(self.labels.values()), dict(self.labels), self.gone,
                           dict(self.metric_counts))  # fmt: skip

    def cells(self) -> list[dict[str, Any]]:
        """Setting x condition x checkpoint counts (`mpreg.ledger.readout.cells`'s rows),
        sorted by setting, condition, checkpoint id."""
        import numpy as np

        if self.setting.size == 0:
            return []
        ns, nc = len(self.settings), len(self.conditions)
        code = (self.checkpoint * ns + self.setting) * nc + self.condition
        keys, inv = np.unique(code, return_inverse=True)
        kept = ~self.excluded

        def per(mask) -> list[int]:
            return np.bincount(inv, weights=mask, minlength=keys.size).round().astype(
                np.int64).tolist()  # fmt: skip

        success, effective = self.success.astype(bool), self.effective.astype(bool)
        recorded = np.bincount(inv, minlength=keys.size).tolist()
        aborts = per(self.aborted.astype(bool))
        won = per(success)
        n_x = per(self.excluded)
        k_x = per(self.excluded & success)
        now = per(kept & effective)
        was = per(kept & success)
        n_r = per(kept & (effective != success))
        n_metric = {m: per(~np.isnan(self.values[:, j])) for j, m in enumerate(self.metrics)}
        out = []
        for i, key in enumerate(keys.tolist()):
            rest, c = divmod(key, nc)
            ckpt, s = divmod(rest, ns)
            cell = {
                "setting": self.settings[s], "condition": self.conditions[c],
                "checkpoint_id": int(ckpt), "recorded": recorded[i], "aborts": aborts[i],
                "trials": recorded[i] - n_x[i], "successes": won[i] - k_x[i] + now[i] - was[i],
                "excluded": n_x[i], "relabelled": n_r[i],
            }  # fmt: skip
            cell.update({f"n_{m}": (n_metric[m][i] if m in n_metric else 0) for m in METRICS})
            out.append(cell)
        return sorted(out, key=lambda r: (r["setting"], r["condition"], r["checkpoint_id"]))

    def metric_view(
        self,
        settings: Sequence[str],
        metrics: Sequence[str],
        conditions: Sequence[str] | None = None,
    ):
        """`mpreg.ledger.readout.metric_rows`'s arrays: ``(setting codes into settings,
        effective success 0/1, values[n, k], metrics)`` over kept trials of ``settings`` that
        hold any of ``metrics`` (each in ``self.metrics``); with ``conditions``, the
        checkpoint id and the condition's index in ``conditions`` (``len(conditions)`` for
        another) follow the metrics. None when no metric or setting is asked for."""
        import numpy as np

        metrics = list(metrics)
        if not metrics or not settings:
            return None
        cols = [self.metrics.index(m) for m in metrics]
        remap = np.array([list(settings).index(s) if s in settings else -1
                          for s in self.settings] or [-1], dtype=np.int64)  # fmt: skip
        values = self.values[:, cols]
        codes = remap[self.setting] if self.setting.size else self.setting
        keep = (~self.excluded) & (codes >= 0) & (~np.isnan(values)).any(axis=1)
        if conditions is not None:
            conds = list(conditions)
            cmap = np.array([conds.index(c) if c in conds else len(conds)
                             for c in self.conditions] or [len(conds)], dtype=float)  # fmt: skip
            extra = np.column_stack([self.checkpoint.astype(float),
                                     cmap[self.condition] if self.condition.size
                                     else self.condition.astype(float)])  # fmt: skip
            values = np.hstack([values, extra])
        return (codes[keep], self.effective[keep].astype(np.int64), values[keep], metrics)


def load(
    ledger: Any,
    code_sql: str | None,
    labels: Sequence[str],
    metrics: Sequence[str] | None = None,
) -> TrialRows:
    """The covered trials -- those whose scope label (``labels[code_sql]``, the SQL
    expression ``code_sql`` over a ``trials`` row giving the label's index; None: every trial
    is covered) is ``labels[0]`` -- with the metric columns ``metrics`` (default: those
    holding a value in a covered trial), and every trial's label counted on the way."""
    with ledger.engine.connect() as conn:
        return _load(conn, ledger.engine.dialect.name, code_sql, tuple(labels), metrics)


def _load(
    conn: Any,
    dialect: str,
    code_sql: str | None,
    labels: tuple[str, ...],
    metrics: Sequence[str] | None,
) -> TrialRows:
    import numpy as np

    scan = "trials NOT INDEXED" if dialect == "sqlite" else "trials"
    # Which metric columns to read: those asked for, else every one holding a value in any
    # trial (counted over the whole table, no scope predicate: cheaper, and a column that
    # only uncovered trials fill is read as NULLs); the covered trials' counts are then
    # taken from the values read.
    covered_counts: dict[str, int] | None = None  # None: from the values read, below
    if metrics is None:
        anywhere = _metric_counts(conn, scan, "")
        metrics = [m for m, n in anywhere.items() if n]
        if code_sql is None:  # every trial is covered
            covered_counts = anywhere
    else:
        where = f" WHERE ({code_sql}) = 0" if code_sql else ""
        covered_counts = _metric_counts(conn, scan, where)
    metrics = list(metrics)
    # every trial's names (the setting/condition index covers this: no table scan)
    pairs = conn.exec_driver_sql("SELECT DISTINCT setting, condition FROM trials").fetchall()
    settings = tuple(sorted({str(p[0]) for p in pairs}))
    conditions = tuple(sorted({str(p[1]) for p in pairs}))
    top = int(conn.exec_driver_sql("SELECT MAX(checkpoint_id) FROM trials").scalar() or 0)
    ns, nc, nl = max(1, len(settings)), max(1, len(conditions)), len(labels)
    packed = 0 <= top and (top + 1) * ns * nc * 4 * nl < _EXACT

    def code(expr: str, names: tuple[str, ...]) -> str:
        if not names:
            return "0"
        return f"CASE {expr} " + " ".join(
            f"WHEN {_lit(v)} THEN {i}" for i, v in enumerate(names)) + " END"  # fmt: skip

    flags = "(CASE WHEN success THEN 2 ELSE 0 END) + (CASE WHEN aborted THEN 1 ELSE 0 END)"
    s_code, c_code = code("setting", settings), code("condition", conditions)
    l_code = f"({code_sql})" if code_sql else "0"
    if packed:
        head = [f"(((checkpoint_id * {ns} + ({s_code})) * {nc} + ({c_code})) * 4 + {flags})"
                f" * {nl} + ({l_code})"]  # fmt: skip
    else:  # ids too large to pack exactly: the parts as separate columns
        head = ["checkpoint_id", s_code, c_code, flags, l_code]
    n_head, width = len(head), len(head) + len(metrics)
    any_corrected = bool(conn.exec_driver_sql("SELECT COUNT(*) FROM corrections").scalar())
    not_corrected = " WHERE id NOT IN (SELECT trial_id FROM corrections)" if any_corrected else ""
    cur = conn.connection.driver_connection.cursor()
    try:
        order = "" if dialect == "sqlite" else " ORDER BY id"  # SQLite's scan is rowid order
        cur.execute(f"SELECT {', '.join([*head, *metrics])} FROM {scan}{not_corrected}{order}")
        chunks, label_rows = [], []
        while rows := cur.fetchmany(_CHUNK):
            part = _float_rows(rows, width)
            label_rows.append(_label_of(part, packed, nl))
            chunks.append(part[label_rows[-1] == 0])  # covered rows only
        fixed = np.empty((0, width + 2))
        if any_corrected:
            cur.execute(
                f"SELECT {', '.join([*head, 'excluded', 'effective_success', *metrics])} "
                f"FROM {S.EFFECTIVE_VIEW} WHERE id IN (SELECT trial_id FROM corrections) "
                "ORDER BY id"
            )
            fixed = _float_rows(cur.fetchall(), width + 2)
    finally:
        cur.close()
    fixed_label = _label_of(fixed, packed, nl)
    every = np.concatenate([*label_rows, fixed_label]).astype(np.int64)
    label_counts = np.bincount(every, minlength=nl).tolist()
    fixed = fixed[fixed_label == 0]
    plain = np.vstack(chunks) if chunks else np.empty((0, width))
    head_all = np.vstack([plain[:, :n_head], fixed[:, :n_head]])
    values = np.vstack([plain[:, n_head:], fixed[:, n_head + 2 :]])
    excluded = np.concatenate([np.zeros(len(plain), bool), fixed[:, n_head] != 0])
    if packed:
        key = head_all[:, 0].astype(np.int64) // nl
        bits, cell = key % 4, key // 4
        rest, condition = np.divmod(cell, nc)
        checkpoint, setting = np.divmod(rest, ns)
    else:
        checkpoint, setting, condition, bits = (head_all[:, i].astype(np.int64) for i in range(4))
    success = (bits >> 1) & 1
    effective = np.concatenate([success[: len(plain)], fixed[:, n_head + 1].astype(np.int64)])
    metric_counts = {m: 0 for m in METRICS}  # every other column is NULL in every trial
    if covered_counts is not None:
        metric_counts.update(covered_counts)
    else:
        read = (~np.isnan(values)).sum(axis=0).tolist() if metrics else []
        metric_counts.update(zip(metrics, (int(n) for n in read), strict=True))
    return TrialRows(
        settings, conditions, tuple(metrics), setting, condition, checkpoint, success,
        bits & 1, excluded, effective, values, metric_counts,
        {lab: n for lab, n in zip(labels, label_counts, strict=True) if n},
        int(excluded.sum()),
    )  # fmt: skip


def _metric_counts(conn: Any, scan: str, where: str) -> dict[str, int]:
    """Non-null values per metric column over ``trials`` rows matching ``where`` (no GROUP
    BY: SQLite's sorter is the costly part of a grouped count)."""
    row = conn.exec_driver_sql(
        "SELECT " + ", ".join(f"COUNT({m})" for m in METRICS) + f" FROM {scan}{where}"
    ).first()
    return {m: int(n or 0) for m, n in zip(METRICS, row, strict=True)}


def _label_of(rows: Any, packed: bool, n_labels: int) -> Any:
    """Each fetched row's label code (0: covered)."""
    import numpy as np

    if packed:
        return rows[:, 0].astype(np.int64) % n_labels
    return rows[:, 4].astype(np.int64)


def _float_rows(rows: Sequence[Sequence[Any]], width: int):
    """DB-API rows as a float array (n, width): flattened through ``np.fromiter`` (a quarter
    faster than ``np.array`` over a million tuples); rows holding a NULL go through
    ``np.array``, which reads None as NaN."""
    import itertools

    import numpy as np

    if not rows:
        return np.empty((0, width))
    try:
        flat = np.fromiter(
            itertools.chain.from_iterable(rows), dtype=float, count=len(rows) * width
        )
    except TypeError:  # a None (SQL NULL) among the values
        return np.array(rows, dtype=float).reshape(-1, width)
    return flat.reshape(-1, width)
