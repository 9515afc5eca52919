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
from sqlalchemy.engine import URL, Engine, make_url
from sqlalchemy.exc import ArgumentError

from mpreg.ledger.defaults import DEFAULT_URL, LEDGER_ENV
from mpreg.ledger.errors import LedgerError, LedgerURLError

BUSY_TIMEOUT_MS = 60_000
BUSY_TIMEOUT_ENV = "MPREG_BUSY_TIMEOUT"  # seconds a writer waits for the write lock
WRITE_OPTION = "mpreg_write"  # execution option marking a write transaction
_URL_HINT = "use sqlite:///FILE or postgresql+psycopg://USER@HOST/DB"


def resolve_url(url: str | None) -> str:
    """The ledger URL to use: the argument, else $MPREG_LEDGER, else the embedded default.

    An explicitly empty URL stays empty (and is refused by ``parse_url``) rather than
    silently meaning the default file.
    """
    if url is None:
        env = os.environ.get(LEDGER_ENV)
        if env is not None and not env.strip():
            raise LedgerURLError(
                f"${LEDGER_ENV} is set but empty: {_URL_HINT} (or unset it for the default "
                f"{DEFAULT_URL})"
            )
        return env or DEFAULT_URL
    return url


def parse_url(url: str) -> URL:
    """Parse and check a ledger URL; ``LedgerURLError`` for an empty, malformed, in-memory
    or unsupported one (an in-memory ledger vanishes when the command exits)."""
    if not url or not url.strip():
        raise LedgerURLError(f"the ledger URL is empty: {_URL_HINT} (--ledger or $MPREG_LEDGER)")
    try:
        parsed = make_url(url.strip())
    except (ArgumentError, ValueError) as exc:
        raise LedgerURLError(f"not a valid ledger URL: {url!r} ({_URL_HINT})") from exc
    backend = parsed.get_backend_name()
    if backend == "sqlite":
        db = parsed.database or ""
        if db in ("", ":memory:") or parsed.query.get("mode") == "memory":
            raise LedgerURLError(
                f"{url!r} is an in-memory SQLite database, lost when the command exits: "
                "give a file, sqlite:///PATH"
            )
        if parsed.query:
            # mpreg sets every connection option itself (busy timeout, journal, read-only
            # opening for read commands); one passed through would be ignored, half applied
            # or a traceback (?mode=ro on a write, ?timeout=abc)
            raise LedgerURLError(
                f"a SQLite ledger URL takes no ?options (got {', '.join(sorted(parsed.query))}):"
                f" give sqlite:///PATH; the wait for a busy ledger is ${BUSY_TIMEOUT_ENV}, and "
                "read commands open the file read-only by themselves"
            )
        if Path(db).is_dir():
            raise LedgerURLError(f"{db} is a directory, not a ledger file: give sqlite:///FILE")
    elif backend != "postgresql":
        raise LedgerURLError(f"unsupported ledger backend {backend!r} (use sqlite or postgresql)")
    return parsed


def sqlite_path(url: str) -> Path | None:
    """The file behind a sqlite URL (None for non-sqlite URLs)."""
    u = parse_url(url)
    if u.get_backend_name() != "sqlite":
        return None
    return Path(u.database)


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


def make_engine(url: str | None = None, read_only: bool = False) -> Engine:
    """Create the engine for a ledger URL (sqlite:///FILE or postgresql+psycopg://...)."""
    url = resolve_url(url)
    parsed = parse_url(url)
    backend = parsed.get_backend_name()
    if backend == "sqlite":
        timeout = busy_timeout_s()
        kwargs = {"pool_size": 1, "max_overflow": 4, "connect_args": {"timeout": timeout}}
        if read_only:
            import sqlite3

            uri = _read_only_uri(Path(parsed.database))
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
            url, pool_pre_ping=True, connect_args={"options": options} if options else {}
        )
    except ModuleNotFoundError as exc:
        raise LedgerError(
            f"PostgreSQL ledger needs the driver ({exc.name}): pip install 'mpreg[postgres]'"
        ) from exc
