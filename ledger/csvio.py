"""CSV import and export of trials: export writes exactly the columns import reads."""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from mpreg.ledger.errors import LedgerError
from mpreg.ledger.store import Ledger
from mpreg.ledger.vocabulary import METRICS

REQUIRED_COLUMNS = ("setting", "condition", "seed", "checkpoint", "success", "abort")
OPTIONAL_COLUMNS = (
    "abort_reason", "runner", "operator", "started_at", "ended_at", "note", "phase_reached",
    *METRICS,
)  # fmt: skip
EXPORT_COLUMNS = REQUIRED_COLUMNS + OPTIONAL_COLUMNS


def read_csv_table(
    path: str | Path,
    required: Sequence[str],
    allowed: Sequence[str] | None = None,
    comments: bool = False,
    hint: str = "",
) -> list[tuple[int, dict[str, str]]]:
    """Rows of a UTF-8 CSV with a checked header, each with its line number.

    Refused with one clear message: a missing or non-UTF-8 file, no header, duplicate,
    missing or (when ``allowed`` is given) unknown columns, a row longer than the header,
    no rows. ``comments`` skips ``#`` lines and blank lines.
    """
    path = Path(path)
    if not path.is_file():
        raise LedgerError(f"no such file: {path}")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise LedgerError(f"{path} is not a UTF-8 CSV file") from None
    numbered = list(enumerate(text.splitlines(), start=1))
    if comments:
        numbered = [(n, ln) for n, ln in numbered if ln.strip() and not ln.lstrip().startswith("#")]
    if not numbered:
        raise LedgerError(f"{path} is empty")
    reader = csv.reader(ln for _, ln in numbered)
    header = [h.strip() for h in next(reader)]
    dups = sorted({h for h in header if header.count(h) > 1})
    if dups:
        raise LedgerError(f"{path}: duplicate column(s): {', '.join(dups)}")
    missing = [c for c in required if c not in header]
    if missing:
        raise LedgerError(f"{path}: missing column(s): {', '.join(missing)}{hint}")
    if allowed is not None:
        extra = [c for c in header if c not in allowed]
        if extra:
            raise LedgerError(f"{path}: unknown column(s): {', '.join(extra)}")
    rows = []
    for (line_no, _), fields in zip(numbered[1:], reader, strict=False):
        if len(fields) > len(header):
            raise LedgerError(f"{path} line {line_no}: more fields than columns")
        rows.append((line_no, dict(zip(header, fields + [""] * (len(header) - len(fields)),
                                       strict=True))))  # fmt: skip
    if not rows:
        raise LedgerError(f"{path} has a header but no rows")
    return rows


def read_trial_csv(path: str | Path) -> list[dict[str, Any]]:
    """Read a trial CSV, checking its header; rows are validated by the ledger on import."""
    table = read_csv_table(path, REQUIRED_COLUMNS, EXPORT_COLUMNS)
    return [{k: (v if v != "" else None) for k, v in row.items()} for _, row in table]


def import_csv(ledger: Ledger, path: str | Path) -> list[dict[str, Any]]:
    """Import a trial CSV as a whole: every row is appended, or none is."""
    rows = read_trial_csv(path)
    for r in rows:
        r.setdefault("runner", "import")
        if r.get("runner") is None:
            r["runner"] = "import"
    try:
        return ledger.append_trials(rows)
    except LedgerError as exc:
        msg = str(exc)
        if msg.startswith("row "):
            n, rest = msg[4:].split(":", 1)
            msg = f"line {int(n) + 1}:{rest}"
        raise LedgerError(f"{Path(path).name}: {msg}; nothing imported") from None


def export_rows(ledger: Ledger) -> list[dict[str, Any]]:
    """Trials as originally recorded, in the import columns (corrections are not folded in)."""
    out = []
    for t in ledger.trials():
        row = {c: t.get(c) for c in EXPORT_COLUMNS}
        row["checkpoint"] = t["checkpoint_sha256"]
        row["abort"] = t["aborted"]
        out.append(row)
    return out


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def write_export(
    rows: Sequence[dict[str, Any]],
    fmt: str,
    out: io.TextIOBase | None = None,
    path: str | Path | None = None,
) -> None:
    """Write exported trials as csv or json to a stream, or parquet to a file."""
    if fmt == "parquet":
        if path is None:
            raise LedgerError("parquet export needs --out FILE")
        try:
            import pandas as pd
            import pyarrow  # noqa: F401
        except ModuleNotFoundError:
            raise LedgerError(
                "parquet export needs pyarrow: pip install 'mpreg[parquet]'"
            ) from None
        pd.DataFrame(list(rows), columns=list(EXPORT_COLUMNS)).to_parquet(path, index=False)
        return
    if fmt not in ("csv", "json"):
        raise LedgerError(f"unknown export format {fmt!r} (csv, json, parquet)")
    stream = open(path, "w", newline="", encoding="utf-8") if path else out
    try:
        if fmt == "json":
            stream.write(json.dumps(list(rows), indent=2) + "\n")
        else:
            w = csv.writer(stream, lineterminator="\n")
            w.writerow(EXPORT_COLUMNS)
            for r in rows:
                w.writerow([_cell(r.get(c)) for c in EXPORT_COLUMNS])
    finally:
        if path:
            stream.close()
