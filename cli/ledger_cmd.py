"""`mpreg ledger ...`: create, import, export, list, correct and verify a trial ledger."""

from __future__ import annotations

import sys
from enum import Enum
from pathlib import Path
from typing import Annotated

import typer

from mpreg.cli.common import (
    DEFAULT_FORMAT,
    DEFAULT_LEDGER,
    App,
    Format,
    FormatOpt,
    LedgerOpt,
    emit_rows,
    fail,
    note,
)

app = App(help="The trial ledger: append-only, hash-chained, durable.")

TRIAL_COLUMNS = [
    "id",
    "setting",
    "condition",
    "seed",
    "checkpoint",
    "runner",
    "success",
    "aborted",
    "abort_reason",
    "excluded",
    "effective_success",
    "started_at",
    "executed_jerk_rms",
    "duration_s",
    "slot_id",
    "hash",
]


class ExportFormat(str, Enum):
    csv = "csv"
    json = "json"
    parquet = "parquet"


def _strict_int(value: str | None, field: str, lo: int) -> int | None:
    """An integer option or argument in the ledger's one value grammar (``records.to_int``:
    ASCII digits, no '+', no spaces, no '_'), at least ``lo``: one error line if not."""
    if value is None:
        return None
    from mpreg.ledger.records import to_int
    from mpreg.ledger.schema import INT64_MAX

    return to_int(value, field, lo, INT64_MAX)


def _expect_lines(path: Path) -> list[str]:
    """The heads in an --expect-file (``-``: stdin), one a line; a file that is missing,
    unreadable or not UTF-8 text is one clear error."""
    try:
        data = sys.stdin.buffer.read() if str(path) == "-" else path.read_bytes()
        return data.decode("utf-8").splitlines()
    except UnicodeDecodeError:
        raise fail(f"--expect-file {path} is not UTF-8 text (heads are written one a line, as "
                   "`mpreg ledger head --all` prints them)") from None  # fmt: skip
    except OSError as exc:
        raise fail(f"--expect-file {path}: cannot read it ({exc.strerror or exc})") from None


def _open(url: str, read_only: bool = False):
    """Open the ledger; read commands open it read-only (so a read-only medium is fine)."""
    from mpreg.ledger.store import Ledger

    return Ledger.open(url, read_only=read_only)


@app.command("init")
def init(ledger: LedgerOpt = DEFAULT_LEDGER) -> None:
    """Create a ledger (or check an existing one is current)."""
    from mpreg.ledger.store import Ledger

    with Ledger.init(ledger) as lg:
        n, _ = lg.head()
        quoted = lg.quoted_head()
        meta = lg.meta()
    from mpreg.ledger.errors import display_url

    note(f"ledger {display_url(ledger)}: schema version {meta['schema_version']}, {n} trials")
    typer.echo(quoted)


@app.command("upgrade")
def upgrade(ledger: LedgerOpt = DEFAULT_LEDGER) -> None:
    """Migrate an older ledger to this mpreg's schema: it must verify first (and after),
    in one transaction; a no-op on a current ledger. Nothing else ever migrates a file."""
    from mpreg.ledger.store import Ledger

    found, now = Ledger.upgrade(ledger)
    with Ledger.open(ledger, read_only=True) as lg:
        quoted = lg.quoted_head()
    if found == now:
        note(f"ledger {ledger}: already at schema version {now}; nothing to do")
    else:
        note(f"ledger {ledger}: upgraded from schema version {found} to {now}, verified")
    typer.echo(quoted)


@app.command("import")
def import_(
    file: Annotated[Path, typer.Argument(help="Trial CSV (see README for columns).")],
    allow_duplicates: Annotated[
        bool,
        typer.Option(
            "--allow-duplicates",
            help="Import rows equal to trials already in the ledger (refused by default: "
            "importing a file twice would double its counts).",
        ),
    ] = False,
    ledger: LedgerOpt = DEFAULT_LEDGER,
) -> None:
    """Import trials from CSV, validated as a whole: all rows or none."""
    from mpreg.ledger.csvio import import_csv

    with _open(ledger) as lg:
        added = import_csv(lg, file, allow_duplicates=allow_duplicates)
        quoted = lg.quoted_head()
    note(f"imported {len(added)} trials from {file}")
    note(
        "note: imported rows start a new hash chain here (new recorded times and hashes, and "
        "no run parameters, protocol or slot unless the CSV carries them): heads quoted for "
        "the ledger the CSV came from do not apply; audit that ledger from its archive "
        "(`mpreg ledger verify --archive FILE --expect-file HEADS`)"
    )
    typer.echo(quoted)


@app.command("export")
def export(
    fmt: Annotated[
        ExportFormat,
        typer.Option("--format", "-f", help="File type: csv or json (stdout), parquet (--out)."),
    ] = ExportFormat.csv,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="File (default stdout).")] = None,
    ledger: LedgerOpt = DEFAULT_LEDGER,
    archive: Annotated[
        Path | None,
        typer.Option(
            "--archive",
            dir_okay=False,
            help="Instead: write a full-fidelity, self-verifying archive of the whole ledger "
            "(every table, hash, timestamp; `verify --archive` checks it); prints the head.",
        ),
    ] = None,
) -> None:
    """Export trials as recorded, in the columns `import` reads (so an export imports back)."""
    from mpreg.ledger.csvio import export_rows, write_export

    if archive is not None:
        from mpreg.ledger.archive import export_archive
        from mpreg.ledger.errors import MpregError

        if out is not None:
            raise MpregError("give --archive or --out, not both")
        manifest = export_archive(ledger, archive)
        size = manifest["sqlite_bytes"]
        note(f"archived {manifest['source']} to {archive} ({size} bytes of SQLite)")
        typer.echo(manifest["heads"][0])
        return

    with _open(ledger, read_only=True) as lg:
        rows = export_rows(lg)
    write_export(rows, fmt.value, out=sys.stdout, path=out)


@app.command("trials")
def trials(
    setting: Annotated[str | None, typer.Option(help="Only this setting.")] = None,
    condition: Annotated[str | None, typer.Option(help="Only this condition.")] = None,
    runner: Annotated[str | None, typer.Option(help="Only this runner.")] = None,
    limit: Annotated[
        str | None, typer.Option(help="At most this many rows (0 or more).", metavar="INTEGER")
    ] = None,
    fmt: FormatOpt = DEFAULT_FORMAT,
    ledger: LedgerOpt = DEFAULT_LEDGER,
) -> None:
    """List trials with corrections applied."""
    with _open(ledger, read_only=True) as lg:
        rows = lg.trials(setting=setting, condition=condition, runner=runner,
                         limit=_strict_int(limit, "limit", 0))  # fmt: skip
        if not rows:
            _check_filters(lg, setting=setting, condition=condition, runner=runner)
    for r in rows:
        r["checkpoint"] = (
            r["checkpoint_sha256"][:12] if fmt is Format.table else r["checkpoint_sha256"]
        )
        if fmt is Format.table:
            r["hash"] = r["hash"][:12]
    emit_rows(rows, fmt, TRIAL_COLUMNS if fmt is Format.table else None, title="trials")


def _check_filters(lg, **given: str | None) -> None:
    """An empty listing because a filter names nothing known is a mistake: say so (names in
    force, or held by some trial, are known)."""
    from mpreg.ledger.errors import LedgerError
    from mpreg.ledger.vocabulary import RUNNERS

    vocab = lg.vocabulary()
    known = {"setting": set(vocab.settings), "condition": set(vocab.conditions),
             "runner": set(RUNNERS)}  # fmt: skip
    for field, value in given.items():
        if value is None:
            continue
        names = known[field] | {t[field] for t in lg.trials()}
        if value not in names:
            raise LedgerError(f"unknown {field} {value!r} (known: {', '.join(sorted(names))})")


CORRECTION_COLUMNS = ["id", "trial_id", "action", "new_success", "operator", "created_at",
                      "reason", "hash"]  # fmt: skip


@app.command("corrections")
def corrections(fmt: FormatOpt = DEFAULT_FORMAT, ledger: LedgerOpt = DEFAULT_LEDGER) -> None:
    """List every correction, oldest first, with its place in the corrections' hash chain."""
    with _open(ledger, read_only=True) as lg:
        rows = lg.corrections()
    if fmt is Format.table:
        for r in rows:
            r["hash"] = r["hash"][:12] if r["hash"] else ""
    emit_rows(rows, fmt, CORRECTION_COLUMNS if fmt is Format.table else None, title="corrections")


@app.command("correct")
def correct(
    trial_id: Annotated[str, typer.Argument(help="Trial id.", metavar="TRIAL_ID")],
    reason: Annotated[str, typer.Option(help="Why (required).")],
    operator: Annotated[str, typer.Option(help="Who makes the correction.")],
    exclude: Annotated[bool, typer.Option("--exclude", help="Exclude the trial.")] = False,
    success: Annotated[
        bool | None, typer.Option("--success/--failure", help="Relabel the outcome.")
    ] = None,
    ledger: LedgerOpt = DEFAULT_LEDGER,
) -> None:
    """Append a correction to a trial: exclude it, or relabel its outcome. Nothing is erased."""
    if exclude == (success is not None):
        raise fail("give exactly one of --exclude or --success/--failure")
    with _open(ledger) as lg:
        cid = lg.correct(
            trial_id, "exclude" if exclude else "relabel", reason, operator, new_success=success
        )
    typer.echo(str(cid))


@app.command("verify")
def verify(
    expect: Annotated[
        list[str] | None,
        typer.Option(
            help="A head `head` printed, to detect truncation or a rewrite: COUNT:HASH"
            "[+COUNT:HASH] (trials[+corrections]) or a `head --all` line KIND COUNT:HASH "
            "(KIND: trials, corrections, checkpoints, protocols). Repeatable; a chain may have "
            "grown since.",
        ),
    ] = None,
    expect_file: Annotated[
        Path | None,
        typer.Option(help="Heads to expect, one a line, as `head --all` wrote them (- : stdin)."),
    ] = None,
    ledger: LedgerOpt = DEFAULT_LEDGER,
    archive: Annotated[
        Path | None,
        typer.Option("--archive", dir_okay=False, help="Verify a ledger archive instead."),
    ] = None,
) -> None:
    """Recompute the hash chains; exit 1 and name the first bad row if they do not hold."""
    from mpreg.ledger.errors import CorruptLedgerError, UnverifiedLedgerError
    from mpreg.ledger.store import Ledger
    from mpreg.ledger.verify import parse_expected_heads

    expected = list(expect or ())
    if expect_file is not None:
        expected += _expect_lines(expect_file)
    parse_expected_heads(expected)  # a malformed head is a one-line error before opening
    if archive is not None:
        from mpreg.ledger.archive import ArchiveError, verify_archive

        try:
            v = verify_archive(archive, expected)
        except ArchiveError as exc:
            sys.stderr.write(f"mpreg: ledger verify FAILED: {exc}\n")
            raise typer.Exit(1) from None
        if not v.ok:
            sys.stderr.write(f"mpreg: ledger verify FAILED: archive {archive}: {v.message}\n")
            raise typer.Exit(1)
        typer.echo(f"ok {v.quoted}")
        return
    try:
        with Ledger.open_for_reading(ledger, verify=True) as lg:
            res = lg.verify(expect=expected)
            quoted = lg.quoted_head() if res.ok else ""
    except (CorruptLedgerError, UnverifiedLedgerError) as exc:
        sys.stderr.write(f"mpreg: ledger verify FAILED: {exc}\n")
        raise typer.Exit(1) from None
    if not res.ok:
        where = f" (first bad trial: {res.first_bad_id})" if res.first_bad_id else ""
        sys.stderr.write(f"mpreg: ledger verify FAILED: {res.message}{where}\n")
        raise typer.Exit(1)
    if res.signed_zero_trials:
        ids = res.signed_zero_trials
        note(
            f"note: {len(ids)} trial(s) (first: {ids[0]}) hold only with a zero metric read as "
            "-0.0: written before mpreg stored -0.0 as 0.0 (SQLite keeps no sign of a zero); valid"
        )
    typer.echo(f"ok {quoted}")


@app.command("head")
def head(
    all_: Annotated[
        bool,
        typer.Option(
            "--all",
            help="After the usual line, one KIND COUNT:HASH line per chain (trials, "
            "corrections, checkpoints, protocols).",
        ),
    ] = False,
    fmt: FormatOpt = DEFAULT_FORMAT,
    ledger: LedgerOpt = DEFAULT_LEDGER,
) -> None:
    """Print COUNT:HASH (trials) a paper or commit can quote; +COUNT:HASH of the
    corrections' chain is appended when the ledger has corrections. `--all` adds every
    chain's head; json and csv always carry every chain's."""
    from mpreg.cli.common import emit_output

    with _open(ledger, read_only=True) as lg:
        heads = lg.heads()
        lines = lg.head_lines(heads)
    rows = [{"chain": k, "count": n, "hash": h} for k, (n, h) in heads.items()]
    doc = {"quoted": lines[0], **{k: {"count": n, "hash": h} for k, (n, h) in heads.items()}}
    emit_output(
        fmt, doc, rows, ["chain", "count", "hash"],
        table=lambda: typer.echo("\n".join(lines if all_ else lines[:1])),
    )  # fmt: skip


@app.command("summary")
def summary(fmt: FormatOpt = DEFAULT_FORMAT, ledger: LedgerOpt = DEFAULT_LEDGER) -> None:
    """Successes and trials per setting (corrections applied)."""
    with _open(ledger, read_only=True) as lg:
        rows = lg.summary()
        mixed = lg.summary_mix()
    if mixed["rehearsal"] or (mixed["off_schedule"] and mixed["scheduled"]):
        note(
            f"note: these counts include {mixed['rehearsal']} rehearsal trial(s) and "
            f"{mixed['off_schedule']} off-schedule trial(s) (no study slot); `mpreg report` "
            "analyses only the locked protocol's"
        )
    emit_rows(
        rows,
        fmt,
        ["setting", "successes", "trials", "rate", "aborts", "excluded"],
        title="ledger summary",
    )


def register(root: typer.Typer) -> None:
    """Attach `mpreg ledger` to the root app."""
    root.add_typer(app, name="ledger")
