"""`mpreg serve`: browse a ledger in Datasette, read-only, with the study's report beside it."""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Annotated

import typer

from mpreg.cli.common import (
    DEFAULT_FORMAT,
    DEFAULT_LEDGER,
    FormatOpt,
    LedgerOpt,
    emit_output,
    note,
    print_fields,
)


def serve(
    host: Annotated[str, typer.Option(help="Address to listen on (loopback by default).")] = (
        "127.0.0.1"
    ),
    port: Annotated[int, typer.Option(help="Port to listen on.")] = 8001,
    unblind: Annotated[
        bool,
        typer.Option(
            "--unblind",
            help="Serve outcomes and setting assignments while a blinded study is running "
            "(not for the evaluator).",
        ),
    ] = False,
    report: Annotated[
        Path | None,
        typer.Option(
            help="Serve this `mpreg report --out` directory at /report/ (default: build it).",
            file_okay=False,
        ),
    ] = None,
    no_report: Annotated[
        bool, typer.Option("--no-report", help="Serve the ledger without report pages.")
    ] = False,
    archive: Annotated[
        Path | None,
        typer.Option(
            help="Serve a ledger archive (`mpreg ledger export --archive`) instead of --ledger: "
            "its container is checked and a private copy served.",
            dir_okay=False,
        ),
    ] = None,
    fmt: FormatOpt = DEFAULT_FORMAT,
    ledger: LedgerOpt = DEFAULT_LEDGER,
) -> None:
    """Browse a SQLite ledger in Datasette (immutable, read-only): every table and column
    described, canned queries for the analysed trials and their per-setting and per-run
    rates, the report at /report/. Blinded while a locked, blinded study is running."""
    from contextlib import ExitStack

    from mpreg.analysis.browse import check_address, prepare, run_server

    check_address(host, port)
    if host not in ("127.0.0.1", "localhost", "::1"):
        note(f"listening on {host}: anyone who can reach it can read what is served")
    with ExitStack() as stack:
        work = stack.enter_context(tempfile.TemporaryDirectory(prefix="mpreg-serve-"))
        label = None
        if archive is not None:
            from mpreg.ledger.archive import opened_archive

            arc = stack.enter_context(opened_archive(archive))
            ledger, label = arc.url, f"archive {archive.name} (of {arc.source})"
        served = prepare(ledger, work, unblind, report, build_report=not no_report, label=label)
        for line in served.notes:
            note(line)
        url = f"http://{host}:{port}/"
        doc = {"url": url, "database": served.db_name, "blinded": served.blinded,
               "report": f"{url}report/report.html" if served.report_dir else None}  # fmt: skip
        emit_output(fmt, doc, [doc], table=lambda: print_fields(doc, title="serving"))
        note(f"serving {served.db_name} at {url} (Ctrl-C stops)")
        run_server(served, host, port)


def register(app: typer.Typer) -> None:
    """Attach `mpreg serve` to the root app."""
    app.command("serve")(serve)
