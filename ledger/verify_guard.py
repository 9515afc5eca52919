"""The append-only guard of a ledger, as ``verify`` checks it.

- :func:`trigger_problems`: the guard's definitions (SQLite triggers; PostgreSQL trigger
  functions, and no rule or row-level security on a record table) against the schema
  version's own.
- :func:`refusal_problems`: on a writable ledger, that an UPDATE, a DELETE and a REPLACE /
  UPSERT on each immutable table that has rows is refused, inside a savepoint that is rolled
  back (nothing is changed).

Split from ``ledger.verify``, which re-exports both names.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import TYPE_CHECKING

from sqlalchemy import func, select
from sqlalchemy.engine import Connection

from mpreg.ledger import schema as S
from mpreg.ledger.engine import WRITE_OPTION
from mpreg.ledger.errors import LockedError, ReadOnlyLedgerError, database_error

if TYPE_CHECKING:
    from mpreg.ledger.store import Ledger


_WS = re.compile(r"\s+")


def _norm(sql: str) -> str:
    return _WS.sub(" ", sql).strip().rstrip(";").strip()


def _trigger_name(sql: str) -> str:
    return sql.split()[2]


def trigger_problems(conn: Connection, dialect: str, version: int = S.SCHEMA_VERSION) -> list[str]:
    """What is wrong with the append-only guard's definitions ([] when all are intact): the
    triggers a ledger of ``version`` has, and on PostgreSQL no rule (``DO INSTEAD NOTHING``
    drops writes silently) and no row-level security (hides rows) on a record table."""
    if dialect == "sqlite":
        return _sqlite_trigger_problems(conn, version)
    return _postgres_trigger_problems(conn, version) + _postgres_rule_problems(conn)


def _sqlite_trigger_problems(conn: Connection, version: int) -> list[str]:
    want = {_trigger_name(s): s for s in S.sqlite_trigger_sql(version)}
    found = {
        name: (tbl, sql)
        for name, tbl, sql in conn.exec_driver_sql(
            "SELECT name, tbl_name, sql FROM sqlite_master WHERE type = 'trigger'"
        )
    }
    out = []
    for name, sql in want.items():
        if name not in found:
            out.append(f"{name} is missing")
        elif _norm(found[name][1] or "") != _norm(sql):
            out.append(f"{name} was redefined")
    for name, (tbl, _sql) in found.items():
        if name not in want and tbl in S.IMMUTABLE_TABLES:
            out.append(f"unexpected trigger {name} on {tbl}")
    return out


# pg_trigger.tgtype bits: ROW 1, BEFORE 2, INSERT 4, DELETE 8, UPDATE 16, TRUNCATE 32
_PG_TYPES = {"append_only": 1 | 2 | 8 | 16, "no_truncate": 2 | 32}


def _pg_function_body() -> str:
    fn = S.postgres_trigger_sql()[0]
    return _norm(fn.split("$$")[1])


def _postgres_rule_problems(conn: Connection) -> list[str]:
    """Rules and row-level security on the record tables (a healthy ledger has neither)."""
    tables = ", ".join(f"'{t}'" for t in S.IMMUTABLE_TABLES)
    where = f"c.relname IN ({tables}) AND c.relnamespace = current_schema()::regnamespace"
    out = [
        f"unexpected rule {name} on {table}"
        for table, name in conn.exec_driver_sql(
            "SELECT c.relname, r.rulename FROM pg_rewrite r JOIN pg_class c ON c.oid = "
            f"r.ev_class WHERE {where} ORDER BY 1, 2"
        )
    ]
    out += [
        f"row-level security on {table}"
        for (table,) in conn.exec_driver_sql(
            "SELECT c.relname FROM pg_class c WHERE (c.relrowsecurity OR "
            f"c.relforcerowsecurity) AND {where} ORDER BY 1"
        )
    ]
    return out


def _postgres_trigger_problems(conn: Connection, version: int) -> list[str]:
    tables = ", ".join(f"'{t}'" for t in S.IMMUTABLE_TABLES)
    rows = conn.exec_driver_sql(
        "SELECT c.relname, t.tgname, t.tgenabled, t.tgtype, p.proname, p.prosrc "
        "FROM pg_trigger t JOIN pg_class c ON c.oid = t.tgrelid "
        "JOIN pg_proc p ON p.oid = t.tgfoid "
        f"WHERE NOT t.tgisinternal AND c.relname IN ({tables}) "
        "AND c.relnamespace = current_schema()::regnamespace"
    ).fetchall()
    found = {(r[0], r[1]): r for r in rows}
    body = _pg_function_body()
    out = []
    for table in S.tables_at(version):
        for suffix, tgtype in _PG_TYPES.items():
            name = f"{table}_{suffix}"
            r = found.pop((table, name), None)
            if r is None:
                out.append(f"{name} is missing")
            elif r[2] not in ("O", "A"):
                out.append(f"{name} is disabled")
            elif int(r[3]) != tgtype or r[4] != "mpreg_append_only" or _norm(r[5]) != body:
                out.append(f"{name} was redefined")
    out.extend(f"unexpected trigger {name} on {table}" for table, name in found)
    return out


def refusal_problems(ledger: Ledger, tables: Sequence[str] = S.IMMUTABLE_TABLES) -> list[str]:
    """Try an UPDATE and a DELETE on one row of each non-empty immutable table, each in a
    savepoint, all rolled back: every one must be refused by the append-only guard."""
    try:
        return _refusals(ledger, tables)
    except Exception as exc:
        err = database_error(exc)
        if isinstance(err, ReadOnlyLedgerError):
            return []  # this session cannot write at all: nothing to probe
        if isinstance(err, LockedError) and ledger.dialect == "sqlite":
            # a writer held the lock past the busy timeout; on SQLite the definitions,
            # already checked, are the whole guard (its triggers cannot be switched off)
            return []
        raise


_PROBE_WAIT_MS = 2_000  # how long the SQLite probe waits for a writer's lock


def _refusals(ledger: Ledger, tables: Sequence[str]) -> list[str]:
    out: list[str] = []
    sqlite = ledger.dialect == "sqlite"
    with ledger.engine.connect() as conn:
        raw = conn.connection.driver_connection
        if sqlite:  # do not hold verify up for a whole busy timeout behind a long import
            busy = int(raw.execute("PRAGMA busy_timeout").fetchone()[0])
            raw.execute(f"PRAGMA busy_timeout = {min(busy, _PROBE_WAIT_MS)}")
        try:
            _probe(conn, tables, out)
        finally:
            if sqlite:
                raw.execute(f"PRAGMA busy_timeout = {busy}")
    return out


_SQLITE_CONSTRAINT_TRIGGER = 1811  # RAISE(ABORT, ...) in a trigger
_PG_RAISE_EXCEPTION = "P0001"  # RAISE EXCEPTION in a PL/pgSQL function


def _refused_by_guard(exc: BaseException) -> bool:
    """Whether a statement was refused by the append-only triggers: by the driver's error
    code for a trigger's RAISE, carrying the guard's own text."""
    orig = getattr(exc, "orig", exc)
    coded = (
        getattr(orig, "sqlite_errorcode", None) == _SQLITE_CONSTRAINT_TRIGGER
        or getattr(orig, "sqlstate", None) == _PG_RAISE_EXCEPTION
    )
    return coded and "mpreg ledger is append-only" in str(orig)


def _probe(conn: Connection, tables: Sequence[str], out: list[str]) -> None:
    """Try each refusal on one connection, in one transaction rolled back at the end."""
    c = conn.execution_options(**{WRITE_OPTION: True})
    sqlite = conn.dialect.name == "sqlite"
    with c.begin() as tx:
        for table in tables:
            tbl = S.metadata.tables[table]
            rid = c.execute(select(func.min(tbl.c.id))).scalar()
            if rid is None:
                continue
            same = f"SELECT * FROM {table} WHERE id = {int(rid)}"
            replace = (
                f"INSERT OR REPLACE INTO {table} {same}" if sqlite
                else f"INSERT INTO {table} {same} ON CONFLICT (id) DO UPDATE SET id = EXCLUDED.id"
            )  # fmt: skip
            for op, sql in (
                ("UPDATE", f"UPDATE {table} SET id = id WHERE id = {int(rid)}"),
                ("DELETE", f"DELETE FROM {table} WHERE id = {int(rid)}"),
                ("REPLACE", replace),
            ):
                sp = c.begin_nested()
                try:
                    c.exec_driver_sql(sql)
                except Exception as exc:  # the refusal we expect, or something else
                    sp.rollback()
                    if isinstance(database_error(exc), ReadOnlyLedgerError):
                        raise
                    if not _refused_by_guard(exc):
                        out.append(f"{op} on {table} failed but not by the append-only guard")
                else:
                    sp.rollback()
                    out.append(f"{op} on {table} was not refused")
        tx.rollback()
