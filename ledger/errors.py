"""The error types every room raises for bad input or a failed ledger; the CLI prints them as
one line. ``database_error`` turns a driver's error (sqlite3, psycopg, SQLAlchemy's wrappers)
into the typed ledger error that names the cause and what to do, by error code, not message."""

from __future__ import annotations

import sys


class MpregError(Exception):
    """A user-facing error: its message is printed on one line, with a non-zero exit."""


class LedgerError(MpregError):
    """The ledger refused an operation or cannot be opened."""


class NotFoundError(LedgerError):
    """A ledger, or a record in it, that does not exist."""


class LedgerURLError(LedgerError):
    """A ledger URL that is empty, malformed, in-memory or of an unsupported backend."""


class LockedError(LedgerError):
    """Another process held the ledger's write lock past the busy timeout."""


class StorageError(LedgerError):
    """The storage under the ledger failed: disk full or an I/O error."""


class ReadOnlyLedgerError(LedgerError):
    """The ledger cannot be written (read-only file, directory, medium or session)."""


class CorruptLedgerError(LedgerError):
    """The database file is damaged (fails SQLite's integrity check, or is not a database)."""


class UnverifiedLedgerError(LedgerError):
    """A ledger that does not verify where a step needs it to (before or after an upgrade,
    or to read an older ledger through a migrated copy): nothing is migrated or written."""


class OutdatedLedgerError(LedgerError):
    """A ledger of an older schema version opened for writing: it must be upgraded first,
    explicitly (``mpreg ledger upgrade``), never as a side effect of opening it."""


class ConstraintError(LedgerError):
    """The database refused a write that breaks one of its constraints or triggers."""


# SQLite primary result codes (https://sqlite.org/rescode.html)
_SQLITE_BUSY, _SQLITE_LOCKED, _SQLITE_NOMEM, _SQLITE_READONLY = 5, 6, 7, 8
_SQLITE_IOERR, _SQLITE_CORRUPT, _SQLITE_FULL, _SQLITE_CANTOPEN = 10, 11, 13, 14
_SQLITE_CONSTRAINT, _SQLITE_NOTADB = 19, 26


def _driver_error(exc: BaseException) -> BaseException | None:
    """The DBAPI driver's exception behind ``exc`` (itself, its ``orig``, or its cause)."""
    seen: set[int] = set()
    cur: BaseException | None = exc
    while cur is not None and id(cur) not in seen:
        seen.add(id(cur))
        orig = getattr(cur, "orig", None)
        if isinstance(orig, BaseException):
            cur = orig
            continue
        mod = type(cur).__module__ or ""
        if mod.startswith(("sqlite3", "psycopg")) or mod == "_sqlite3":
            return cur
        cur = cur.__cause__ or cur.__context__
    return None


def first_line(exc: BaseException) -> str:
    """An exception's first line (its type's name when it has no message): the one-line
    error every room shows (the CLI's stderr line, typed ledger errors)."""
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def one_line(exc: BaseException, limit: int, ellipsis: bool = False) -> str:
    """An exception's whole message folded onto one line (its type's name when it has no
    message), at most ``limit`` characters (the cut marked ``...`` with ``ellipsis``): for
    messages that span lines or paragraphs (SDK errors, torch's unpickling errors)."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    if len(text) <= limit:
        return text
    return text[: limit - 3] + "..." if ellipsis else text[:limit]


def display_url(url: str) -> str:
    """A ledger URL as it may be printed: any password masked."""
    if "@" not in url:
        return url
    try:
        from sqlalchemy.engine import make_url

        return make_url(url).render_as_string(hide_password=True)
    except Exception:
        return url.split("://", 1)[0] + "://***"


def _where(url: str | None, opening: bool) -> str:
    name = f"ledger {display_url(url)}" if url else "ledger"
    return f"cannot open {name}: " if opening else f"{name}: "


def _sqlite_error(exc: BaseException, where: str) -> LedgerError | None:
    code = getattr(exc, "sqlite_errorcode", None)
    msg = first_line(exc)
    if code is None:
        if "readonly database" in msg:  # raised without a code by some sqlite3 versions
            code = _SQLITE_READONLY
        elif "malformed" in msg or "not a database" in msg:
            code = _SQLITE_CORRUPT
        else:
            return None
    primary = code & 0xFF
    name = getattr(exc, "sqlite_errorname", None) or f"SQLITE error {code}"
    if primary in (_SQLITE_BUSY, _SQLITE_LOCKED):
        from mpreg.ledger.engine import busy_timeout_s

        return LockedError(
            f"{where}locked: another process held its write lock for more than "
            f"{busy_timeout_s():g} s ({msg}); nothing was written: retry when it has finished "
            "(or raise $MPREG_BUSY_TIMEOUT)"
        )
    if primary == _SQLITE_FULL:
        return StorageError(
            f"{where}disk full ({msg}); nothing was written: free space on the ledger's disk "
            "and retry"
        )
    if primary in (_SQLITE_IOERR, _SQLITE_NOMEM):
        return StorageError(
            f"{where}disk I/O error ({name}: {msg}); nothing was written: check the disk and "
            "retry, then run `mpreg ledger verify`"
        )
    if primary in (_SQLITE_CORRUPT, _SQLITE_NOTADB):
        return CorruptLedgerError(
            f"{where}the database file is damaged ({msg}); nothing was written: restore it "
            "from a backup or an "
            "export, and run `mpreg ledger verify` on the copy"
        )
    if primary == _SQLITE_READONLY:
        return ReadOnlyLedgerError(
            f"{where}read-only ({msg}): writing needs write access to the file and its "
            "directory (read commands work without it)"
        )
    if primary == _SQLITE_CANTOPEN:
        return NotFoundError(f"{where}cannot open the file ({msg}): check its path and access")
    if primary == _SQLITE_CONSTRAINT:
        return ConstraintError(f"ledger refused the write: {msg}")
    return None


def _postgres_error(exc: BaseException, where: str) -> LedgerError | None:
    state = getattr(exc, "sqlstate", None) or ""
    msg = first_line(exc)
    if state in ("55P03", "57014", "40P01"):  # lock not available, timeout, deadlock
        return LockedError(
            f"{where}locked, or the statement timed out ({msg}); nothing was written: retry"
        )
    if state == "53100" or state.startswith("53"):
        return StorageError(
            f"{where}the database server is out of disk or resources ({msg}); nothing was "
            "written: ask its administrator, then retry"
        )
    if state == "58030":
        return StorageError(f"{where}the database server had an I/O error ({msg}); retry")
    if state.startswith("XX0"):
        return CorruptLedgerError(
            f"{where}the database is damaged ({msg}): restore it from a backup and run "
            "`mpreg ledger verify`"
        )
    if state == "25006" or state == "42501":
        return ReadOnlyLedgerError(
            f"{where}cannot be written ({msg}): the session is read-only or lacks privileges"
        )
    if state.startswith("23") or state == "P0001":
        return ConstraintError(f"ledger refused the write: {msg}")
    if state.startswith("22"):
        return ConstraintError(f"ledger refused a value: {msg}")
    if state.startswith("08") or not state:
        return LedgerError(f"{where}cannot reach the server ({msg}): check it and the URL")
    return LedgerError(f"{where}database error {state} ({msg})")


def database_error(
    exc: BaseException, url: str | None = None, opening: bool = False
) -> LedgerError | None:
    """The typed ledger error for a driver error behind ``exc``; None if it is not one.

    Looks only at exception types already imported (no driver is imported here), so the CLI
    can call it on any exception cheaply.
    """
    if isinstance(exc, LedgerError):
        return exc
    drv = _driver_error(exc)
    where = _where(url, opening)
    if drv is not None:
        mod = type(drv).__module__ or ""
        out = (
            _postgres_error(drv, where) if mod.startswith("psycopg") else _sqlite_error(drv, where)
        )
        if out is not None:
            return out
        return LedgerError(f"{where}database error ({first_line(drv)})")
    sa = sys.modules.get("sqlalchemy.exc")
    if sa is not None and isinstance(exc, sa.SQLAlchemyError):
        return LedgerError(f"{where}{first_line(exc)}")
    return None
