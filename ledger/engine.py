"""One engine factory from a URL, with the durability settings each backend needs.

SQLite: WAL journal, ``synchronous=FULL``, a busy timeout, foreign keys on, and every write
transaction opened with ``BEGIN IMMEDIATE`` so concurrent writers queue instead of failing.
PostgreSQL: plain engine; writers serialise on an advisory lock (see ``store``).
"""

from __future__ import annotations

import os
from pathlib import Path

from sqlalchemy import create_engine, event
from sqlalchemy.engine import Engine, make_url
from sqlalchemy.exc import ArgumentError

from mpreg.ledger.defaults import DEFAULT_URL, LEDGER_ENV
from mpreg.ledger.errors import LedgerError

BUSY_TIMEOUT_MS = 60_000
WRITE_OPTION = "mpreg_write"  # execution option marking a write transaction


def resolve_url(url: str | None) -> str:
    """The ledger URL to use: the argument, else $MPREG_LEDGER, else the embedded default."""
    return url or os.environ.get(LEDGER_ENV) or DEFAULT_URL


def sqlite_path(url: str) -> Path | None:
    """The file behind a sqlite URL (None for in-memory or non-sqlite URLs)."""
    u = make_url(url)
    if u.get_backend_name() != "sqlite" or not u.database or u.database == ":memory:":
        return None
    return Path(u.database)


def _sqlite_pragmas(dbapi_conn, _record) -> None:
    dbapi_conn.isolation_level = None  # we issue BEGIN ourselves
    cur = dbapi_conn.cursor()
    cur.execute(f"PRAGMA busy_timeout = {BUSY_TIMEOUT_MS}")
    cur.execute("PRAGMA journal_mode = WAL")
    cur.execute("PRAGMA synchronous = FULL")
    cur.execute("PRAGMA foreign_keys = ON")
    cur.close()


def _sqlite_begin(conn) -> None:
    # Writers take the write lock at BEGIN (so they queue on the busy timeout instead of
    # failing at their first write); readers use a deferred BEGIN and never block writers.
    write = conn.get_execution_options().get(WRITE_OPTION, False)
    conn.connection.driver_connection.execute("BEGIN IMMEDIATE" if write else "BEGIN")


def make_engine(url: str | None = None) -> Engine:
    """Create the engine for a ledger URL (sqlite:///FILE or postgresql+psycopg://...)."""
    url = resolve_url(url)
    try:
        parsed = make_url(url)
    except ArgumentError as exc:
        raise LedgerError(f"not a valid ledger URL: {url!r}") from exc
    backend = parsed.get_backend_name()
    if backend == "sqlite":
        # One pooled connection per process; a forked child must call engine.dispose().
        engine = create_engine(url, pool_size=1, max_overflow=4, connect_args={"timeout": 60})
        event.listen(engine, "connect", _sqlite_pragmas)
        event.listen(engine, "begin", _sqlite_begin)
        return engine
    if backend == "postgresql":
        try:
            return create_engine(url, pool_pre_ping=True)
        except ModuleNotFoundError as exc:
            raise LedgerError(
                f"PostgreSQL ledger needs the driver ({exc.name}): pip install 'mpreg[postgres]'"
            ) from exc
    raise LedgerError(f"unsupported ledger backend {backend!r} (use sqlite or postgresql)")
