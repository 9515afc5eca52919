"""One engine factory from a URL, with the durability settings each backend needs.

SQLite: WAL journal, ``synchronous=FULL``, a busy timeout, foreign keys and recursive triggers
on, and every write
transaction opened with ``BEGIN IMMEDIATE`` so concurrent writers queue instead of failing.
PostgreSQL: plain engine; writers serialise on an advisory lock (see ``store``).
A read-only engine (``read_only=True``) never writes: SQLite opens the file with
``mode=ro`` (and ``immutable=1`` on a medium nobody can write, where the write-ahead log
cannot exist), PostgreSQL sessions are ``READ ONLY``.
"""

from __future__ import annotations

import os
from pathlib import Path
from urllib.parse import quote

from sqlalchemy import create_engine, event
from sqlalchemy.engine import Engine

from mpreg.ledger.errors import LedgerError
from mpreg.ledger.url import (  # noqa: F401  (resolve_url, parse_url: re-exported)
    BUSY_TIMEOUT_ENV,
    LedgerURL,
    parse_url,
    resolve_url,
)

BUSY_TIMEOUT_MS = 60_000
WRITE_OPTION = "mpreg_write"  # execution option marking a write transaction


def sqlite_path(url: str | LedgerURL) -> Path | None:
    """The file behind a sqlite URL (None for non-sqlite URLs)."""
    return LedgerURL.of(url).path


def busy_timeout_s() -> float:
    """How long a writer waits for another's write lock: $MPREG_BUSY_TIMEOUT s, else 60 s."""
    raw = os.environ.get(BUSY_TIMEOUT_ENV, "").strip()
    if not raw:
        return BUSY_TIMEOUT_MS / 1000
    try:
        value = float(raw)
    except ValueError:
        raise LedgerError(f"${BUSY_TIMEOUT_ENV} must be seconds, got {raw!r}") from None
    if not value >= 0 or value > 86_400:
        raise LedgerError(f"${BUSY_TIMEOUT_ENV} must be 0 to 86400 seconds, got {raw!r}")
    return value


def _sqlite_pragmas(read_only: bool):
    busy_ms = int(busy_timeout_s() * 1000)

    def on_connect(dbapi_conn, _record) -> None:
        dbapi_conn.isolation_level = None  # we issue BEGIN ourselves
        cur = dbapi_conn.cursor()
        cur.execute(f"PRAGMA busy_timeout = {busy_ms}")
        if not read_only:
            cur.execute("PRAGMA journal_mode = WAL")
        cur.execute("PRAGMA synchronous = FULL")
        cur.execute("PRAGMA foreign_keys = ON")
        # a REPLACE conflict resolution then fires the DELETE guard too (the INSERT guards of
        # schema 6 refuse it whatever a connection sets)
        cur.execute("PRAGMA recursive_triggers = ON")
        cur.close()

    return on_connect


def _sqlite_begin(conn) -> None:
    # Writers take the write lock at BEGIN (so they queue on the busy timeout instead of
    # failing at their first write); readers use a deferred BEGIN and never block writers.
    write = conn.get_execution_options().get(WRITE_OPTION, False)
    conn.connection.driver_connection.execute("BEGIN IMMEDIATE" if write else "BEGIN")


def _read_only_uri(path: Path) -> str:
    """``file:`` URI opening ``path`` read-only; immutable where nobody can write beside it
    (a read-only medium: no write-ahead log can appear, and none is there to be read)."""
    uri = f"file:{quote(str(path.resolve()))}?mode=ro"
    folder = path.resolve().parent
    wal = Path(f"{path}-wal")
    if not os.access(folder, os.W_OK) and not os.access(path, os.W_OK):
        if wal.exists() and wal.stat().st_size > 0 and not Path(f"{path}-shm").exists():
            raise LedgerError(
                f"ledger {path} has an unfinished write-ahead log ({wal.name}) on a read-only "
                "medium: copy the ledger with its -wal file somewhere writable and open that"
            )
        if not wal.exists():
            uri += "&immutable=1"
    return uri


def make_engine(url: str | LedgerURL | None = None, read_only: bool = False) -> Engine:
    """Create the engine for a ledger URL (sqlite:///FILE or postgresql+psycopg://...; a
    `LedgerURL` is used as it is, not parsed again)."""
    loc = LedgerURL.of(url)
    parsed = loc.parsed
    if loc.backend == "sqlite":
        timeout = busy_timeout_s()
        kwargs = {"pool_size": 1, "max_overflow": 4, "connect_args": {"timeout": timeout}}
        if read_only:
            import sqlite3

            uri = _read_only_uri(loc.path)
            kwargs["creator"] = lambda: sqlite3.connect(
                uri, uri=True, timeout=timeout, check_same_thread=False
            )
        # One pooled connection per process; a forked child must call engine.dispose().
        engine = create_engine(parsed, **kwargs)
        event.listen(engine, "connect", _sqlite_pragmas(read_only))
        event.listen(engine, "begin", _sqlite_begin)
        return engine
    try:
        options = "-c default_transaction_read_only=on" if read_only else None
        return create_engine(
            loc.raw, pool_pre_ping=True, connect_args={"options": options} if options else {}
        )
    except ModuleNotFoundError as exc:
        raise LedgerError(
            f"PostgreSQL ledger needs the driver ({exc.name}): pip install 'mpreg[postgres]'"
        ) from exc
