"""Load success counts for the report: from a ledger (its cells as `mpreg.ledger.readout`
reads them), a counts CSV, or the paper's published counts; and validate them.

Everything downstream works from a ``Dataset``: per-setting totals in report order, optional
per-condition rows, and (ledger only) the setting x condition x checkpoint cells that the
logistic model uses, plus the corrections that were applied.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mpreg.ledger.errors import MpregError
from mpreg.ledger.vocabulary import order_settings, setting_label

COUNT_COLUMNS = ("setting", "successes", "trials")
PAPER_SOURCE = (
    "seed paper (Dissecting Motion-Prior Regularization for Data-Scarce Robotic Insertion), "
    "Fig. 2 and Section III.C: published pooled counts"
)
SYSTEM_NOTE = (
    "earlier archived system comparison (seed paper Section III.C), not a concurrent "
    "randomized factorial run: reported for context only and excluded from component "
    "attribution"
)


@dataclass
class Dataset:
    """Counts ready for analysis (all counts are ints, validated)."""

    kind: str  # "paper" | "counts" | "ledger"
    source: str
    settings: list[dict[str, Any]]  # setting, label, successes, trials (+ aborts, excluded)
    conditions: list[dict[str, Any]] = field(default_factory=list)
    cells: list[dict[str, Any]] = field(default_factory=list)  # ledger: + checkpoint_id
    corrections: list[dict[str, Any]] = field(default_factory=list)
    recorded: int | None = None
    excluded: int = 0
    system_comparison: list[dict[str, Any]] | None = None
    notes: list[str] = field(default_factory=list)
    ledger: Any = None  # the open Ledger (for trial-level metrics), ledger input only: close
    # it with ``close()`` or ``with from_ledger(url) as ds:``
    metric_counts: dict[str, int] = field(default_factory=dict)  # non-null values per metric
    scope: Any = None  # ledger input: the analysed trials (`mpreg.analysis.scope.Scope`)
    # the ledger as the report names it (masked URL); an archive's copy names its original
    ledger_display: str | None = None
    # ledger input: the analysed trials as arrays (`mpreg.ledger.readout_scan.TrialRows`),
    # read once for the cells above and the report's metric sections
    trial_rows: Any = None

    def close(self) -> None:
        """Release the ledger this Dataset reads (ledger input; nothing otherwise)."""
        if self.ledger is not None:
            self.ledger.close()

    def __enter__(self) -> Dataset:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ---------------------------------------------------------------- validation
def _as_count(value: Any, what: str, where: str) -> int:
    if isinstance(value, bool):
        raise MpregError(f"{where}: {what} must be a non-negative integer, got {value!r}")
    if isinstance(value, int):
        n = value
    elif isinstance(value, float) and value.is_integer():
        n = int(value)
    else:
        s = str(value).strip() if value is not None else ""
        if s == "":
            raise MpregError(f"{where}: {what} is empty")
        try:
            n = int(s)
        except ValueError:
            raise MpregError(f"{where}: {what} must be a non-negative integer, got {s!r}") from None
    if n < 0:
        raise MpregError(f"{where}: {what} must be a non-negative integer, got {n}")
    return n


def validate_rows(
    rows: Sequence[Mapping[str, Any]], with_condition: bool = False, what: str = "counts"
) -> list[dict[str, Any]]:
    """Check count rows (ints, 0 <= successes <= trials, trials > 0, no duplicates)."""
    if not rows:
        raise MpregError(f"{what}: no rows")
    seen: set[tuple[str, ...]] = set()
    out = []
    for i, r in enumerate(rows, start=1):
        where = str(r.get("_where") or f"{what} row {i}")
        setting = str(r.get("setting") or "").strip()
        if not setting:
            raise MpregError(f"{where}: setting is empty")
        key: tuple[str, ...] = (setting,)
        if with_condition:
            condition = str(r.get("condition") or "").strip()
            if not condition:
                raise MpregError(f"{where}: condition is empty")
            key = (setting, condition)
        if key in seen:
            label = " x ".join(key)
            raise MpregError(f"{where}: duplicate row for {label}")
        seen.add(key)
        k = _as_count(r.get("successes"), "successes", where)
        n = _as_count(r.get("trials"), "trials", where)
        if n == 0:
            raise MpregError(f"{where}: zero trials for {' x '.join(key)}")
        if k > n:
            raise MpregError(f"{where}: successes ({k}) exceed trials ({n}) for {' x '.join(key)}")
        row = {"setting": setting, "successes": k, "trials": n}
        if with_condition:
            row["condition"] = key[1]
        label = str(r.get("label") or "").strip()
        row["label"] = label or setting_label(setting)
        out.append(row)
    return out


def _totals(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per-setting sums of per-condition rows, in report order."""
    acc: dict[str, dict[str, Any]] = {}
    for r in rows:
        a = acc.setdefault(
            r["setting"],
            {"setting": r["setting"], "label": r["label"], "successes": 0, "trials": 0},
        )
        a["successes"] += r["successes"]
        a["trials"] += r["trials"]
    return [acc[s] for s in order_settings(list(acc))]


def _order_conditions(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    from mpreg.ledger.vocabulary import CONDITIONS

    settings = order_settings([r["setting"] for r in rows])
    conds = [c for c in CONDITIONS if any(r["condition"] == c for r in rows)]
    conds += [c for c in dict.fromkeys(r["condition"] for r in rows) if c not in conds]
    return sorted(rows, key=lambda r: (settings.index(r["setting"]), conds.index(r["condition"])))


# ------------------------------------------------------------------ CSV input
def read_counts_csv(path: str | Path) -> list[dict[str, Any]]:
    """Raw rows of a counts CSV (``#`` lines are comments); header checked, values not yet."""
    from mpreg.ledger.csvio import read_csv_table

    table = read_csv_table(
        path,
        COUNT_COLUMNS,
        comments=True,
        hint=" (need setting,successes,trials and optionally condition)",
    )
    name = Path(path).name
    return [{**row, "_where": f"{name} line {n}"} for n, row in table]


def from_counts_csv(path: str | Path) -> Dataset:
    """A Dataset from a counts CSV (``setting,successes,trials[,condition]``)."""
    raw = read_counts_csv(path)
    with_condition = "condition" in raw[0]
    rows = validate_rows(raw, with_condition=with_condition, what=str(path))
    sources = sorted({str(r.get("source")).strip() for r in raw if r.get("source")})
    source = f"counts file {path}" + (f" ({'; '.join(sources)})" if sources else "")
    if with_condition:
        conditions = _order_conditions(rows)
        return Dataset("counts", source, _totals(conditions), conditions=conditions)
    order = order_settings([r["setting"] for r in rows])
    by = {r["setting"]: r for r in rows}
    return Dataset("counts", source, [by[s] for s in order])


def from_paper() -> Dataset:
    """The seed paper's published counts (Fig. 2), with the system comparison alongside."""
    from mpreg.data import data_path

    ds = from_counts_csv(data_path("paper", "fig2_counts.csv"))
    ds.kind, ds.source = "paper", PAPER_SOURCE
    raw = read_counts_csv(data_path("paper", "system_comparison.csv"))
    ds.system_comparison = validate_rows(raw, what="system_comparison.csv")
    ds.notes.append(
        "Only pooled counts were published: no condition-level counts, no trial ledger and "
        "no training-seed (checkpoint) information."
    )
    return ds


# --------------------------------------------------------------- ledger input
def from_ledger(url: Any, all_trials: bool = False, shown: str | None = None) -> Dataset:
    """A Dataset from a ledger (a URL text or `mpreg.ledger.url.LedgerURL`): trial-level
    cells, corrections applied and listed; close it (``with``, or ``close()``).

    On a ledger with a locked protocol only the protocol's trials are analysed (see
    `mpreg.analysis.scope`; ``all_trials`` analyses every trial but rehearsals, which no
    scope analyses); ``Dataset.scope`` says what was left out and why. ``shown``: how the
    report names the ledger (an archive's private copy: the ledger it was exported from);
    default its masked URL.
    """
    from mpreg.ledger.store import Ledger

    ledger = Ledger.open(url, read_only=True)
    try:
        return _from_ledger(ledger, all_trials, shown)
    except BaseException:
        ledger.close()
        raise


def _from_ledger(ledger: Any, all_trials: bool, shown: str | None) -> Dataset:
    """`from_ledger` on an open ledger (the caller closes it if this raises)."""
    from mpreg.analysis.scope import trial_scope
    from mpreg.ledger import readout
    from mpreg.ledger.vocabulary import METRICS

    where = ledger.shown_url  # the URL as messages show it (masked)
    shown = where if shown is None else shown  # as the report names it
    read: dict[str, Any] = {}

    def counted(selection: Any) -> Any:  # the one read of the trials: scope, cells, metrics
        read["rows"] = readout.trial_rows(ledger, selection)
        return read["rows"].scope_counts()

    scope = trial_scope(ledger, all_trials=all_trials, counts=counted)
    rows = read["rows"]
    cells = rows.cells()
    recorded = sum(c["recorded"] for c in cells)
    if recorded == 0:
        if scope.recorded == 0:
            raise MpregError(f"ledger {where} has no trials")
        if scope.mode == "all":  # every trial is a rehearsal: never study evidence
            raise MpregError(
                f"ledger {where}: all {scope.recorded} of its trials are rehearsals (the "
                "real-robot path on the AUBO simulator), never study evidence"
            )
        why = "; ".join(f"{n} {k}" for k, n in scope.left_out.items())
        raise MpregError(
            f"ledger {where}: none of its {scope.recorded} trials belongs to locked "
            f"protocol {scope.protocol['id']} ({why}); --all-trials analyses every trial but "
            "rehearsals"
        )
    corrections = readout.corrections(ledger, scope.selection)
    excluded = sum(c["excluded"] for c in cells)
    by_cond: dict[tuple[str, str], dict[str, Any]] = {}
    for c in cells:
        r = by_cond.setdefault(
            (c["setting"], c["condition"]),
            {"setting": c["setting"], "condition": c["condition"], "label": None,
             "successes": 0, "trials": 0, "aborts": 0, "excluded": 0},
        )  # fmt: skip
        for k in ("successes", "trials", "aborts", "excluded"):
            r[k] += c[k]
    notes = []
    empty = [r for r in by_cond.values() if r["trials"] == 0]
    for r in empty:
        notes.append(
            f"{r['setting']} x {r['condition']}: every trial is excluded; left out of the analysis"
        )
    conditions = _order_conditions([r for r in by_cond.values() if r["trials"] > 0])
    for r in conditions:
        r["label"] = setting_label(r["setting"])
    if not conditions:
        raise MpregError(f"ledger {where}: every trial is excluded by a correction")
    totals = _totals(conditions)
    extra = {}
    for r in by_cond.values():
        e = extra.setdefault(r["setting"], {"aborts": 0, "excluded": 0})
        e["aborts"] += r["aborts"]
        e["excluded"] += r["excluded"]
    for t in totals:
        t.update(extra[t["setting"]])
    return Dataset(
        "ledger",
        readout.source_line(shown),
        totals,
        conditions=conditions,
        cells=[c for c in cells if c["trials"] > 0],
        corrections=corrections,
        recorded=recorded,
        excluded=excluded,
        notes=notes,
        ledger=ledger,
        metric_counts={m: rows.metric_counts.get(m, 0) for m in METRICS},
        trial_rows=rows,
        scope=scope,
        ledger_display=shown,
    )
