"""Options and output helpers shared by every command (kept light: no heavy imports)."""

from __future__ import annotations

import functools
import json
import sys
from collections.abc import Callable, Sequence
from enum import Enum
from typing import Annotated, Any

import typer
import typer.core

from mpreg.ledger.defaults import DEFAULT_URL, LEDGER_ENV
from mpreg.ledger.errors import MpregError, first_line

DEFAULT_LEDGER = DEFAULT_URL  # the one default of every command's --ledger


def _ledger_env_set(value: str | None) -> None:
    """Refuse a set but empty $MPREG_LEDGER (click reads it as unset: the default file), as
    ``--ledger ''`` is refused (``ledger.url.resolve_url``)."""
    import os

    env = os.environ.get(LEDGER_ENV)
    if value == DEFAULT_URL and env is not None and not env.strip():
        raise typer.BadParameter(f"${LEDGER_ENV} is set but empty: give a ledger URL or unset it")


def ledger_url(value: str | None) -> str | None:
    """``--ledger``: a plain file path (no ``:`` and no space anywhere, so it cannot be meant
    as a URL) is read as the SQLite file ``sqlite:///PATH``, as Datasette and sqlite-utils
    take a path; anything else is handed on as a URL for the ledger to check."""
    _ledger_env_set(value)
    if value is None or not value or ":" in value or any(c.isspace() for c in value):
        return value
    return f"sqlite:///{value}"


def _ledger_option(optional: bool) -> Any:
    """The one ``--ledger`` option: with $MPREG_LEDGER and the default shown, or, where no
    ledger given means another input (``report``), optional (None when not given)."""
    if optional:
        return typer.Option(
            "--ledger",
            help=f"Ledger URL or SQLite file (default: ${LEDGER_ENV}, else the embedded "
            f"{DEFAULT_LEDGER}).",
            callback=ledger_url,
        )
    return typer.Option(
        "--ledger",
        envvar=LEDGER_ENV,
        help="Ledger URL (sqlite:///FILE or postgresql+psycopg://...), or the path of a "
        "SQLite file.",
        show_default=True,
        callback=ledger_url,
    )


LedgerOpt = Annotated[str, _ledger_option(optional=False)]
# ``--ledger`` where leaving it out picks another input (``report``: --counts, --paper, ...)
OptionalLedgerOpt = Annotated[str | None, _ledger_option(optional=True)]

# The one progress option of every command that shows progress on stderr.
QuietOpt = Annotated[
    bool, typer.Option("--quiet", "-q", help="No progress on stderr (errors still print).")
]


class Format(str, Enum):
    """Output formats for tabular data on stdout."""

    table = "table"
    csv = "csv"
    json = "json"


# The one --format option of every command that prints data (table, csv or json on stdout),
# and its one default: every command writes ``fmt: FormatOpt = DEFAULT_FORMAT`` (a script that
# reads the output asks for ``--format json``; tests/test_cli_defaults.py walks every command).
FormatOpt = Annotated[Format, typer.Option("--format", "-f", help="Output format on stdout.")]
DEFAULT_FORMAT = Format.table


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def cell_text(value: Any) -> str:
    """A value as one table cell: as ``_cell``, and a list's or dict's items each so (numbers
    to 6 significant digits), so a drawn vector stays readable in a terminal."""
    if isinstance(value, list | tuple):
        return "[" + ", ".join(cell_text(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {cell_text(v)}" for k, v in value.items()) + "}"
    return _cell(value)


def print_fields(fields: dict[str, Any], title: str | None = None) -> None:
    """One record on stdout: a field / value table where it fits the terminal, otherwise
    one ``field  value`` line each (long values wrapped at spaces), never a value cut."""
    from rich.console import Console

    rows = [[k, cell_text(v)] for k, v in fields.items()]
    width = Console(soft_wrap=True).width
    if sum(_longest_words(["field", "value"], rows)) + 7 <= width:
        print_table(["field", "value"], rows, title)
    else:
        _print_records(list(fields), [[v for _, v in rows]], title, width, blocks=False)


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
        print_table(cols, [[_cell(r.get(c)) for c in cols] for r in rows], title)


def print_table(
    columns: Sequence[str], rows: Sequence[Sequence[str]], title: str | None = None
) -> None:
    """A rich table on stdout when it fits the terminal's width (cells wrap at words);
    otherwise one block per row, a column a line, so that no name or value is cut."""
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    console = Console(soft_wrap=True)
    words = _longest_words(columns, rows)
    if sum(words) + 3 * len(words) + 1 > console.width:
        _print_records(columns, rows, title, console.width)
        return
    table = Table(title=escape(title) if title else None)
    for c, w in zip(columns, _fitted_widths(columns, rows, words, console.width), strict=True):
        table.add_column(escape(c), width=w)  # wraps at spaces, never cuts a word
    for r in rows:
        table.add_row(*(escape(v) for v in r))
    console.print(table)


def _fitted_widths(
    columns: Sequence[str], rows: Sequence[Sequence[str]], floors: list[int], width: int
) -> list[int]:
    """Column widths within ``width``: each column's widest line, the widest narrowed first,
    one character at a time, never below its longest word (``floors``, which fit)."""
    widths = [
        max(len(ln) for v in [c, *(r[i] for r in rows)] for ln in (v.splitlines() or [""]))
        for i, c in enumerate(columns)
    ]
    room = width - 3 * len(widths) - 1
    while sum(widths) > room:
        i = max((j for j in range(len(widths)) if widths[j] > floors[j]), key=lambda j: widths[j])
        widths[i] -= 1
    return widths


def _longest_words(columns: Sequence[str], rows: Sequence[Sequence[str]]) -> list[int]:
    """Each column's longest word (header or cell): the least width that shows every word
    whole (a table needs their sum plus 3 per column and 1 for rich's borders and padding)."""
    return [
        max((len(w) for v in [c, *(r[i] for r in rows)] for w in v.split()), default=0)
        for i, c in enumerate(columns)
    ]


def _print_records(
    columns: Sequence[str],
    rows: Sequence[Sequence[str]],
    title: str | None,
    width: int,
    blocks: bool = True,
) -> None:
    """Rows as blocks of ``column  value`` lines (the narrow layout of ``print_table``);
    ``blocks=False``: one record, its lines under the title alone, a long word (a hash, a
    path) kept whole on its line."""
    import textwrap

    key = max((len(c) for c in columns), default=0)
    room = max(20, width - key - 2)
    out = []
    if title:
        out.append(f"{title} ({len(columns)} columns: one block per row)" if blocks else title)
    for i, r in enumerate(rows, start=1):
        if blocks:
            out.append(f"-- row {i} --")
        for c, v in zip(columns, r, strict=False):
            lines = textwrap.wrap(v, room, break_long_words=blocks) or [""]
            out.append(f"{c:<{key}}  {lines[0]}".rstrip())
            out.extend(f"{'':<{key}}  {ln}" for ln in lines[1:])
    if not rows:
        out.append("(no rows)")
    sys.stdout.write("\n".join(out) + "\n")


def emit_json(obj: Any) -> None:
    """Write one JSON document to stdout."""
    sys.stdout.write(json.dumps(obj, indent=2, default=str) + "\n")


def flat_value(value: Any) -> Any:
    """A value for one cell: a nested one (dict, list) as compact JSON text, else itself."""
    if isinstance(value, dict | list):
        return json.dumps(value, separators=(",", ":"), default=str)
    return value


def _flat(row: dict[str, Any]) -> dict[str, Any]:
    """A row whose nested values are compact JSON text, for one CSV cell each."""
    return {k: flat_value(v) for k, v in row.items()}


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


class Stages:
    """Progress of a long command in stages: ``stages("what now")`` writes one stderr line
    ``[NAME] what now (T s)``, T the seconds since the command began (silent when off)."""

    def __init__(self, name: str, enabled: bool = True) -> None:
        import time

        self.name, self.enabled, self._t0 = name, enabled, time.monotonic()

    def __call__(self, message: str) -> None:
        import time

        if self.enabled:
            note(f"[{self.name}] {message} ({time.monotonic() - self._t0:.0f} s)")
            sys.stderr.flush()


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
            raise fail(first_line(exc)) from None
        except BrokenPipeError:
            raise  # the reader of stdout went away (`| head`): click exits quietly
        except OSError as exc:
            where = f": {exc.filename}" if getattr(exc, "filename", None) else ""
            raise fail(f"{exc.strerror or exc}{where}") from None
        except Exception as exc:
            from mpreg.ledger.errors import database_error

            err = database_error(exc)
            if err is None:
                raise
            raise fail(first_line(err)) from None

    return wrapper


class Group(typer.core.TyperGroup):
    """A command group whose help is plain click text (never a name cut at 80 columns, no
    type shown for a flag) and lists each command with its whole first sentence, wrapped;
    ``ORDER`` (command names) lists those first, in that order, the rest as registered."""

    ORDER: tuple[str, ...] = ()

    def list_commands(self, ctx: Any) -> list[str]:
        names = super().list_commands(ctx)
        rank = {n: i for i, n in enumerate(self.ORDER)}
        return sorted(names, key=lambda n: rank.get(n, len(rank)))

    def format_commands(self, ctx: Any, formatter: Any) -> None:
        rows = []
        for name in self.list_commands(ctx):
            cmd = self.get_command(ctx, name)
            if cmd is None or cmd.hidden:
                continue
            text = (cmd.short_help or cmd.help or "").split("\n\n")[0]
            rows.append((name, " ".join(text.split())))
        if rows:
            with formatter.section("Commands"):
                formatter.write_dl(rows)


class App(typer.Typer):
    """typer.Typer whose commands report MpregError as one line instead of a traceback."""

    def __init__(self, **kwargs: Any) -> None:
        kwargs.setdefault("cls", Group)
        kwargs.setdefault("pretty_exceptions_enable", False)
        kwargs.setdefault("add_completion", False)
        kwargs.setdefault("no_args_is_help", True)
        kwargs.setdefault("rich_markup_mode", None)
        super().__init__(**kwargs)

    def command(self, *args: Any, **kwargs: Any) -> Callable[[Callable[..., Any]], Any]:
        decorator = super().command(*args, **kwargs)

        def register(func: Callable[..., Any]) -> Callable[..., Any]:
            decorator(_guarded(func))
            return func

        return register
