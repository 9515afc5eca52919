"""CSV import and export of trials: export writes exactly the columns import reads, and an
export imports back field for field (quoted newlines, quotes, commas and long text included)."""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, TextIO

from mpreg.ledger.errors import LedgerError
from mpreg.ledger.records import InvalidRecordError
from mpreg.ledger.schema import CSV_FIELD_MAX_CHARS
from mpreg.ledger.store import Ledger
from mpreg.ledger.vocabulary import METRICS

REQUIRED_COLUMNS = ("setting", "condition", "seed", "checkpoint", "success", "abort")
OPTIONAL_COLUMNS = (
    "abort_reason", "runner", "operator", "started_at", "ended_at", "note", "phase_reached",
    *METRICS,
)  # fmt: skip
EXPORT_COLUMNS = REQUIRED_COLUMNS + OPTIONAL_COLUMNS


def _quotes(line: str, quoted: bool) -> tuple[bool, bool]:
    """Whether a record is inside a quoted field after ``line`` (``quoted``: before it), and
    whether the field it is inside opened on this line. As the ``csv`` module reads: a quote
    opens a field only at the field's start; ``""`` inside a quoted field is a quote."""
    at_start, closed, opened = not quoted, False, False
    for ch in line:
        if quoted:
            if ch == '"':
                quoted, closed = False, True
            continue
        if ch == '"' and (at_start or closed):
            quoted, opened, closed, at_start = True, not closed or opened, False, False
            continue
        closed, opened, at_start = False, False, ch == ","
    return quoted, quoted and opened


def _skipped(line: str) -> bool:
    """A comment or blank line (when the table allows comments and no field is open)."""
    return not line.strip() or line.lstrip().startswith("#")


def _lines(stream: TextIO, numbers: list[int], comments: bool) -> Iterator[str]:
    """The stream's physical lines, numbering each one handed on in ``numbers``; with
    ``comments``, ``#`` lines and blank lines outside a quoted field are dropped."""
    quoted = False  # inside a quoted field that continues on the next line
    for n, line in enumerate(stream, start=1):
        if comments:
            if not quoted and _skipped(line):
                continue
            quoted = _quotes(line, quoted)[0]
        numbers.append(n)
        yield line


def _unclosed_quote_line(path: Path, start: int, comments: bool) -> int:
    """The line where the quoted field left open at the end of the file opens, scanning
    from the record that starts on line ``start``."""
    quoted, where = False, start
    with path.open(encoding="utf-8-sig", newline="") as stream:
        for n, line in enumerate(stream, start=1):
            if n < start or (comments and not quoted and _skipped(line)):
                continue
            quoted, opened = _quotes(line, quoted)
            if opened:
                where = n
    return where


def _csv_error(path: Path, exc: csv.Error, line: int) -> LedgerError:
    """The one-line message for a CSV syntax error at ``line`` (where the record starts, or
    where its unclosed quote opens)."""
    msg = str(exc)
    if "field larger than field limit" in msg:
        return LedgerError(
            f"{path} line {line}: a field is longer than {CSV_FIELD_MAX_CHARS} characters, "
            "the limit for one CSV field (or a quote is never closed)"
        )
    if "unexpected end of data" in msg:
        return LedgerError(
            f"{path} line {line}: a quoted field opens here and is never closed (the file ends "
            "inside it)"
        )
    if "expected after" in msg:
        return LedgerError(
            f"{path} line {line}: text after a closing quote (a quote inside a quoted field "
            'is written "")'
        )
    return LedgerError(f"{path} line {line}: not valid CSV ({msg})")


def read_csv_table(
    path: str | Path,
    required: Sequence[str],
    allowed: Sequence[str] | None = None,
    comments: bool = False,
    hint: str = "",
) -> list[tuple[int, dict[str, str]]]:
    """Rows of a UTF-8 CSV with a checked header, each with the line number it starts on.

    Parsed by the ``csv`` module on the open file, so a quoted field keeps its newlines, commas
    and quotes exactly. Refused with one clear message: a missing or non-UTF-8 file, no
    header, duplicate, missing or (when ``allowed`` is given) unknown columns, a row longer
    than the header, a quote never closed, a field over ``CSV_FIELD_MAX_CHARS``, no rows.
    ``comments`` skips ``#`` lines and blank lines (outside quoted fields); without it an
    empty line is still no record (skipped), and a line of only spaces is a row like any.
    """
    path = Path(path)
    if not path.is_file():
        raise LedgerError(f"no such file: {path}")
    csv.field_size_limit(CSV_FIELD_MAX_CHARS)
    numbers: list[int] = []  # physical line number of each line the reader has taken
    records: list[tuple[int, list[str]]] = []
    try:
        with path.open(encoding="utf-8-sig", newline="") as stream:
            reader = csv.reader(_lines(stream, numbers, comments), strict=True)
            while True:
                taken = reader.line_num
                try:
                    fields = next(reader)
                except StopIteration:
                    break
                except csv.Error as exc:
                    start = numbers[taken] if taken < len(numbers) else numbers[-1]
                    if "unexpected end of data" in str(exc):
                        start = _unclosed_quote_line(path, start, comments)
                    raise _csv_error(path, exc, start) from None
                records.append((numbers[taken], fields))
    except UnicodeDecodeError:
        raise LedgerError(f"{path} is not a UTF-8 CSV file") from None
    if not records:
        raise LedgerError(f"{path} is empty")
    header = [h.strip() for h in records[0][1]]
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
    for line_no, fields in records[1:]:
        if not fields:  # an empty line: no record (the csv module reads it as no fields)
            continue
        if len(fields) > len(header):
            raise LedgerError(f"{path} line {line_no}: more fields than columns")
        rows.append((line_no, dict(zip(header, fields + [""] * (len(header) - len(fields)),
                                       strict=True))))  # fmt: skip
    if not rows:
        raise LedgerError(f"{path} has a header but no rows")
    return rows


def _trial_rows(table: list[tuple[int, dict[str, str]]]) -> list[dict[str, Any]]:
    return [{k: (v if v != "" else None) for k, v in row.items()} for _, row in table]


def read_trial_csv(path: str | Path) -> list[dict[str, Any]]:
    """Read a trial CSV, checking its header; rows are validated by the ledger on import."""
    return _trial_rows(read_csv_table(path, REQUIRED_COLUMNS, EXPORT_COLUMNS))


def import_csv(
    ledger: Ledger, path: str | Path, allow_duplicates: bool = False
) -> list[dict[str, Any]]:
    """Import a trial CSV as a whole: every row is appended, or none is. A row the ledger
    already holds (``duplicate_rows``) refuses the import unless ``allow_duplicates``."""
    table = read_csv_table(path, REQUIRED_COLUMNS, EXPORT_COLUMNS)
    rows = _trial_rows(table)
    for r in rows:
        if r.get("runner") is None:
            r["runner"] = "import"
    if not allow_duplicates:
        refuse_duplicates(ledger, path, table, rows)
    try:
        return ledger.append_trials(rows)
    except InvalidRecordError as exc:
        msg = str(exc)
        if exc.row is not None and len(rows) > 1:
            msg = msg.removeprefix(f"row {exc.row}: ")
        line = table[exc.row - 1][0] if exc.row is not None else table[0][0]
        raise LedgerError(f"{Path(path).name}: line {line}: {msg}; nothing imported") from None
    except LedgerError as exc:
        raise LedgerError(f"{Path(path).name}: {exc}; nothing imported") from None


# what makes two trial rows the same trial (the import columns, as the ledger stores them)
_SAME_TRIAL = tuple(c for c in EXPORT_COLUMNS if c not in ("checkpoint", "abort")) + ("aborted",)


def duplicate_rows(ledger: Ledger, rows: Sequence[dict[str, Any]]) -> list[tuple[int, int]]:
    """(row index, trial id) for each row equal to a trial the ledger holds: every import
    column the same, as the ledger normalises them (a row it would refuse is left to the
    import to report); ``[]`` when none is."""
    trials = ledger.trials()
    if not trials:
        return []
    seen: dict[tuple, int] = {}
    for t in trials:
        seen.setdefault((t["checkpoint_sha256"], *(t.get(c) for c in _SAME_TRIAL)), int(t["id"]))
    vocab = ledger.vocabulary()
    sha = {int(c["id"]): c["sha256"] for c in ledger.checkpoints()}
    out = []
    for i, row in enumerate(rows):
        try:
            clean = ledger.validate_trial(row, vocab)
        except LedgerError:
            continue
        ref = str(clean.pop("_checkpoint_ref")).strip().lower()
        ckpt = sha.get(int(ref)) if ref.isdigit() else ref
        key = (ckpt, *(clean.get(c) for c in _SAME_TRIAL))
        if key in seen:
            out.append((i, seen[key]))
    return out


def refuse_duplicates(
    ledger: Ledger, path: str | Path, table: list[tuple[int, dict[str, str]]], rows: list
) -> None:
    """Raise LedgerError when any row is already in the ledger (an import run twice would
    double every count, and an append-only ledger undoes that one correction per trial)."""
    dups = duplicate_rows(ledger, rows)
    if dups:
        (i, tid), n = dups[0], len(dups)
        raise LedgerError(
            f"{Path(path).name}: {n} of {len(rows)} rows are already in the ledger (first: line "
            f"{table[i][0]} = trial {tid}); nothing imported (--allow-duplicates imports them "
            "again)"
        )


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
    """Write exported trials as csv or json to a stream, or (any format) to a file: the file
    is written whole or not at all (a temporary file beside it, flushed to disk, then renamed
    over it), and a failure (disk full, no access) names the file."""
    if fmt not in ("csv", "json", "parquet"):
        raise LedgerError(f"unknown export format {fmt!r} (csv, json, parquet)")
    if fmt == "parquet" and path is None:
        raise LedgerError("parquet export needs --out FILE")
    if path is None:
        _write_rows(rows, fmt, out)
        return
    import os
    import tempfile

    path = Path(path)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise LedgerError(f"cannot write {path}: {exc.strerror or exc}") from None
    try:
        if fmt == "parquet":
            os.close(fd)
            _write_parquet(rows, tmp)
        else:
            with open(fd, "w", newline="", encoding="utf-8") as stream:
                _write_rows(rows, fmt, stream)
                stream.flush()
                os.fsync(stream.fileno())
        mask = os.umask(0)
        os.umask(mask)
        os.chmod(tmp, 0o666 & ~mask)  # as open() would have made it (mkstemp's is 0600)
        os.replace(tmp, path)
    except OSError as exc:
        Path(tmp).unlink(missing_ok=True)
        raise LedgerError(
            f"cannot write {path}: {exc.strerror or exc}; nothing was written (free space or "
            "choose another --out)"
        ) from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _write_parquet(rows: Sequence[dict[str, Any]], path: str) -> None:
    try:
        import pandas as pd
        import pyarrow  # noqa: F401
    except ModuleNotFoundError:
        raise LedgerError("parquet export needs pyarrow: pip install 'mpreg[parquet]'") from None
    pd.DataFrame(list(rows), columns=list(EXPORT_COLUMNS)).to_parquet(path, index=False)


def _write_rows(rows: Sequence[dict[str, Any]], fmt: str, stream: Any) -> None:
    if fmt == "json":
        stream.write(json.dumps(list(rows), indent=2) + "\n")
        return
    w = csv.writer(stream, lineterminator="\n")
    # the writer quotes fields with "\n" but not those with a lone "\r" (not in its line
    # terminator), which a reader would take for a line end: quote those rows
    quoted = csv.writer(stream, lineterminator="\n", quoting=csv.QUOTE_ALL)
    w.writerow(EXPORT_COLUMNS)
    for r in rows:
        cells = [_cell(r.get(c)) for c in EXPORT_COLUMNS]
        (quoted if any("\r" in c for c in cells) else w).writerow(cells)
