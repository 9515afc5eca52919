"""`mpreg report`: success rates with Wilson intervals, the 2 x 2 decomposition, pairwise
differences, the trial-level model and Fig. 2. Heavy libraries are imported inside the command.
"""

from __future__ import annotations

import contextlib
import sys
from enum import Enum
from pathlib import Path
from typing import Annotated, Any

import typer

from mpreg.cli.common import (
    DEFAULT_FORMAT,
    App,
    OptionalLedgerOpt,
    QuietOpt,
    Stages,
    note,
    print_table,
)
from mpreg.ledger.errors import MpregError


class ReportFormat(str, Enum):
    """Output formats of `mpreg report` on stdout."""

    table = "table"
    markdown = "markdown"
    csv = "csv"
    json = "json"


AllTrialsOpt = Annotated[
    bool,
    typer.Option(
        "--all-trials",
        help="With a ledger that has a locked protocol: analyse every trial, not only "
        "the protocol's (the default; what is left out is reported). Rehearsals (the "
        "real-robot path on the AUBO simulator) are never analysed.",
    ),
]
CountsOpt = Annotated[
    Path | None,
    typer.Option(
        "--counts",
        help="Counts CSV: setting,successes,trials[,condition].",
        dir_okay=False,
    ),
]
PaperOpt = Annotated[
    bool, typer.Option("--paper", help="Use the seed paper's published counts (Fig. 2).")
]
OutOpt = Annotated[
    Path | None,
    typer.Option("--out", help="Write report.md/.html/.json, CSV tables and figures here."),
]
ReportFormatOpt = Annotated[
    ReportFormat, typer.Option("--format", "-f", help="Output format on stdout.")
]
ConfidenceOpt = Annotated[float, typer.Option("--confidence", help="Two-sided confidence level.")]
ArchiveOpt = Annotated[
    Path | None,
    typer.Option(
        "--archive",
        help="Read a ledger archive (`ledger export --archive`), read-only; the report "
        "names the ledger it was exported from.",
        dir_okay=False,
    ),
]
DEFAULT_FIGURE_FORMATS = "svg"
FigureFormatsOpt = Annotated[
    str,
    typer.Option(
        "--figure-formats",
        help="With --out: the figure files to write, a comma list of png, pdf, svg. The "
        "default writes the SVG files only: report.html inlines them and report.md links "
        "them (it links the PNGs when png is asked for); png,pdf,svg writes all three, "
        "as docs/results does (PNG at 150 dpi).",
    ),
]
MediationOpt = Annotated[
    bool,
    typer.Option(
        "--mediation",
        help="Also fit the executed-motion mediation models (slow; off by default: "
        "their sequential-ignorability assumption fails by construction).",
    ),
]


def register(app: App) -> None:
    """Add the `report` command to the app."""

    @app.command("report")
    def report(
        ledger: OptionalLedgerOpt = None,
        all_trials: AllTrialsOpt = False,
        counts: CountsOpt = None,
        paper: PaperOpt = False,
        out: OutOpt = None,
        fmt: ReportFormatOpt = ReportFormat(DEFAULT_FORMAT.value),
        confidence: ConfidenceOpt = 0.95,
        archive: ArchiveOpt = None,
        quiet: QuietOpt = False,
        mediation: MediationOpt = False,
        figure_formats: FigureFormatsOpt = DEFAULT_FIGURE_FORMATS,
    ) -> None:
        """Analyse success counts: Wilson intervals, 2 x 2 decomposition, pairwise, Fig. 2."""
        run_report(ledger, all_trials, counts, paper, out, fmt, confidence, archive, quiet,
                   mediation, figure_formats)  # fmt: skip


def run_report(
    ledger: str | None, all_trials: bool, counts: Path | None, paper: bool, out: Path | None,
    fmt: ReportFormat, confidence: float, archive: Path | None, quiet: bool, mediation: bool,
    figure_formats: str = DEFAULT_FIGURE_FORMATS,
) -> None:  # fmt: skip
    """`mpreg report`: read one input, build the report, write its files, print it."""
    from mpreg.analysis.figure_files import figure_formats as parse_formats

    try:
        formats = parse_formats(figure_formats)
    except ValueError as exc:
        raise MpregError(f"--figure-formats: {exc}") from None
    if sum((ledger is not None, counts is not None, paper, archive is not None)) > 1:
        raise MpregError("give one input: --ledger, --archive, --counts or --paper")
    if all_trials and (counts is not None or paper):
        raise MpregError("--all-trials applies to ledger input only")
    from mpreg.analysis import report as R
    from mpreg.analysis.intervals import check_confidence

    confidence = check_confidence(confidence)
    stack = contextlib.ExitStack()
    stage = Stages("report", enabled=not quiet)
    ds = _dataset(ledger, all_trials, counts, paper, archive, stack)
    n = sum(int(r["trials"]) for r in ds.settings)
    stage(f"read {n} trials in {len(ds.settings)} settings; analysing")
    try:
        doc = R.build(ds, confidence, mediation=mediation)
    finally:
        ds.close()
        stack.close()
    if out is not None:
        stage(f"writing tables and figures to {out}")
        written = R.write(doc, out, figure_formats=formats)
        note(f"wrote {len(written)} files to {out}")
    stage("done")
    _emit(doc, fmt)


def _dataset(
    ledger: str | None, all_trials: bool, counts: Path | None, paper: bool,
    archive: Path | None, stack: contextlib.ExitStack,
) -> Any:  # fmt: skip
    """The report's input as a ``counts.Dataset``: the paper's counts, a counts CSV, an
    archive's private copy (named as the ledger it was exported from; the copy's cleanup
    joins ``stack``) or a ledger."""
    from mpreg.analysis import counts as C

    if paper:
        return C.from_paper()
    if counts is not None:
        return C.from_counts_csv(counts)
    if archive is None:
        return C.from_ledger(ledger, all_trials=all_trials)
    from mpreg.ledger.archive import opened_archive

    arc = stack.enter_context(opened_archive(archive))
    try:
        return C.from_ledger(arc.url, all_trials=all_trials, shown=arc.source)
    except BaseException:
        stack.close()
        raise


def _emit(doc, fmt: ReportFormat) -> None:
    from mpreg.analysis import report as R
    from mpreg.cli.common import emit_json

    if fmt is ReportFormat.json:
        emit_json(doc)
        return
    if fmt is ReportFormat.markdown:
        sys.stdout.write(R.markdown(doc))
        return
    if fmt is ReportFormat.csv:
        import csv

        for ln in R.scope_lines(doc):  # the table has no room for it: say it on stderr
            note(ln)

        w = csv.DictWriter(
            sys.stdout, fieldnames=R.SETTING_COLUMNS, extrasaction="ignore", lineterminator="\n"
        )
        w.writeheader()
        for r in doc["settings"]:
            w.writerow(r)
        return
    from rich.console import Console

    console = Console(soft_wrap=True)
    console.print(f"Source: {doc['source']['description']}", highlight=False)
    for ln in R.scope_lines(doc):
        console.print(f"  - {ln}", highlight=False, markup=False)
    for title, table in R.sections(doc):
        if table is None:
            continue
        cols, rows = table  # whole words at any width (cli.common.print_table)
        print_table([str(c) for c in cols], [[str(c) for c in r] for r in rows], title)
    for title, lines in R._text_blocks(doc):
        console.print(f"[bold]{title}[/bold]")
        for ln in lines:
            console.print(f"  - {ln}", highlight=False, markup=False)
