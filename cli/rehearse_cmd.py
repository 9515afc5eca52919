"""`mpreg rehearse`: the protocol's first block through the real-robot path, against the AUBO
simulator, in a scratch ledger, with a pass/fail summary (docs/real-robot.md)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from mpreg.cli.common import (
    DEFAULT_FORMAT,
    DEFAULT_LEDGER,
    Format,
    FormatOpt,
    LedgerOpt,
    emit_output,
    fail,
    note,
)


def rehearse(
    out: Annotated[
        str,
        typer.Option(
            help="Scratch ledger for the rehearsal trials (a new SQLite file or URL); the study "
            "ledger is only read."
        ),
    ] = "rehearsal.db",
    block: Annotated[
        int | None, typer.Option(help="Which block of the schedule (default: the first).")
    ] = None,
    limit: Annotated[int | None, typer.Option(help="Run only this many of its slots.")] = None,
    paced: Annotated[
        bool, typer.Option(help="Hold the servo stream to wall-clock time (real-time loop).")
    ] = True,
    calibration: Annotated[
        str | None,
        typer.Option(help="Calibration JSON to use (default: measured from the sim cell)."),
    ] = None,
    calibration_error_mm: Annotated[
        float, typer.Option(help="Error of the measured socket positions (mm, per axis).")
    ] = 1.0,
    calibration_error_deg: Annotated[
        float, typer.Option(help="Error of the measured socket yaws (degrees).")
    ] = 0.5,
    interactive: Annotated[
        bool, typer.Option(help="A person answers the operator prompts (default: scripted).")
    ] = False,
    compare_sim: Annotated[
        bool, typer.Option(help="Also run the sim runner on the same slots and compare.")
    ] = True,
    fmt: FormatOpt = DEFAULT_FORMAT,
    ledger: LedgerOpt = DEFAULT_LEDGER,
) -> None:
    """Rehearse a robot day: the first block through the real path against the simulator."""
    import math

    from mpreg.runner.rehearsal import rehearse
    from mpreg.runner.session import SessionInterrupted, stop_notice

    url = out if "://" in out else f"sqlite:///{out}"
    if url.startswith("sqlite:///") and Path(url[len("sqlite:///") :]).exists():
        raise fail(f"the rehearsal ledger {out} exists; give a new --out")
    if url == ledger:
        raise fail("--out must be a scratch ledger, not the study ledger")
    db = Path(url[len("sqlite:///") :]) if url.startswith("sqlite:///") else None
    measured = None if calibration or db is None else db.with_name(db.stem + "-calibration.json")
    try:
        res = rehearse(
            ledger,
            url,
            block=block,
            paced=paced,
            calibration=calibration,
            calibration_error_m=calibration_error_mm / 1000.0,
            calibration_error_rad=math.radians(calibration_error_deg),
            interactive=interactive,
            limit=limit,
            calibration_path=measured,
            compare_sim=compare_sim,
        )
    except SessionInterrupted as stop:  # a second Ctrl-C: the scratch ledger keeps the trials
        code, message = stop_notice(stop.summary)
        note(
            f"{message}; the rehearsal ledger {out} keeps the {stop.summary.logged} trial(s) "
            "logged (a new rehearsal needs a new --out)"
        )
        sys.exit(code)
    except Exception:  # nothing half-written: a failed rehearsal leaves no scratch files
        for p in (db, measured):
            if p is not None:
                p.unlink(missing_ok=True)
        raise
    emit_summary(fmt, {"ledger": res.ledger_url, "block": res.block, **res.summary})
    stopped = stop_notice(res.run)
    if stopped is not None:  # as `mpreg run` stops; the scratch ledger keeps what was logged
        note(
            f"{stopped[1]}; the rehearsal ledger {out} keeps the {len(res.trials)} trial(s) "
            "logged (a new rehearsal needs a new --out)"
        )
        sys.exit(stopped[0])
    if not res.passed:
        sys.exit(1)


def emit_summary(fmt: Format, doc: dict[str, Any]) -> None:
    """The rehearsal's summary: as a table, its pass/fail lines (blinding codes only when
    blinded) and the scratch ledger on stdout; as JSON the whole summary, as CSV one row, with
    the pass/fail lines on stderr for the person watching."""
    from mpreg.runner.rehearsal import format_summary

    lines = format_summary(doc)
    if Format(fmt) is Format.table:
        typer.echo("\n".join([*lines, f"  rehearsal ledger {doc['ledger']}, block {doc['block']}"]))
        return
    for line in lines:
        note(line)
    emit_output(fmt, doc, [doc])


def register(app: typer.Typer) -> None:
    """Attach `mpreg rehearse` to the root app."""
    app.command("rehearse")(rehearse)
