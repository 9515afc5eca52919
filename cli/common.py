"""Options and output helpers shared by every command (kept light: no heavy imports)."""

from __future__ import annotations

import functools
import json
import sys
from collections.abc import Callable, Sequence
from enum import Enum
from typing import Annotated, Any

import typer

from mpreg.ledger.defaults import DEFAULT_URL, LEDGER_ENV
from mpreg.ledger.errors import MpregError

DEFAULT_LEDGER = DEFAULT_URL  # the one default of every command's --ledger

LedgerOpt = Annotated[
    str,
    typer.Option(
        "--ledger",
        envvar=LEDGER_ENV,
        help="Ledger URL (sqlite:///FILE or postgresql+psycopg://...).",
        show_default=True,
    ),
]


class Format(str, Enum):
    """Output formats for tabular data on stdout."""

    table = "table"
    csv = "csv"
    json = "json"


# The one --format option of every command that prints data (table, csv or json on stdout).
FormatOpt = Annotated[Format, typer.Option("--format", "-f", help="Output format on stdout.")]


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def emit_rows(
    rows: Sequence[dict[str, Any]],
    fmt: Format | str,
    columns: Sequence[str] | None = None,
    title: str | None = None,
) -> None:
    """Write rows to stdout as a rich table, CSV or JSON (data on stdout, nothing else)."""
    fmt = Format(fmt)
    cols = list(columns) if columns is not None else (list(rows[0]) if rows else [])
    if fmt is Format.json:
        sys.stdout.write(
            json.dumps([{c: r.get(c) for c in cols} for r in rows], indent=2, default=str) + "\n"
        )
    elif fmt is Format.csv:
        import csv

        writer = csv.DictWriter(
            sys.stdout, fieldnames=cols, extrasaction="ignore", lineterminator="\n"
        )
        writer.writeheader()
        for r in rows:
            writer.writerow({c: _cell(r.get(c)) for c in cols})
    else:
        from rich.console import Console
        from rich.table import Table

        table = Table(title=title)
        for c in cols:
            table.add_column(c)
        for r in rows:
            table.add_row(*(_cell(r.get(c)) for c in cols))
        Console(soft_wrap=True).print(table)


def emit_json(obj: Any) -> None:
    """Write one JSON document to stdout."""
    sys.stdout.write(json.dumps(obj, indent=2, default=str) + "\n")


def _flat(row: dict[str, Any]) -> dict[str, Any]:
    """A row whose nested values (dicts, lists) are compact JSON text, for one CSV cell."""
    return {
        k: json.dumps(v, separators=(",", ":"), default=str) if isinstance(v, dict | list) else v
        for k, v in row.items()
    }


def emit_output(
    fmt: Format | str,
    doc: Any,
    rows: Sequence[dict[str, Any]] = (),
    columns: Sequence[str] | None = None,
    table: Callable[[], None] | None = None,
    title: str | None = None,
) -> None:
    """A command's result on stdout in its ``--format`` (``FormatOpt``), alike for every command.

    json: ``doc``, the whole result; csv: ``rows``, the command's main table (nested values
    as JSON text); table: ``table()``, the command's own layout, else ``rows`` as a table.
    """
    fmt = Format(fmt)
    if fmt is Format.json:
        emit_json(doc)
    elif fmt is Format.csv:
        emit_rows([_flat(r) for r in rows], Format.csv, columns)
    elif table is not None:
        table()
    else:
        emit_rows(rows, Format.table, columns, title=title)


def note(message: str) -> None:
    """A diagnostic line on stderr."""
    sys.stderr.write(message + "\n")


def fail(message: str, code: int = 2) -> typer.Exit:
    """Print one error line on stderr and return the Exit to raise."""
    sys.stderr.write(f"mpreg: error: {message}\n")
    return typer.Exit(code)


def _guarded(func: Callable[..., Any]) -> Callable[..., Any]:
    """Turn bad input (MpregError, OS errors on user paths) and database errors (disk full,
    I/O, lock timeouts, a damaged file, refused writes: ``ledger.errors.database_error``)
    into one stderr line, exit 2; anything else is a bug and keeps its traceback."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except MpregError as exc:
            raise fail(_one_line(exc)) from None
        except OSError as exc:
            where = f": {exc.filename}" if getattr(exc, "filename", None) else ""
            raise fail(f"{exc.strerror or exc}{where}") from None
        except Exception as exc:
            from mpreg.ledger.errors import database_error

            err = database_error(exc)
            if err is None:
                raise
            raise fail(_one_line(err)) from None

    return wrapper


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


class App(typer.Typer):
    """typer.Typer whose commands report MpregError as one line instead of a traceback."""

    def __init__(self, **kwargs: Any) -> None:
        kwargs.setdefault("pretty_exceptions_enable", False)
        kwargs.setdefault("add_completion", False)
        kwargs.setdefault("no_args_is_help", True)
        super().__init__(**kwargs)

    def command(self, *args: Any, **kwargs: Any) -> Callable[[Callable[..., Any]], Any]:
        decorator = super().command(*args, **kwargs)

        def register(func: Callable[..., Any]) -> Callable[..., Any]:
            decorator(_guarded(func))
            return func

        return register
