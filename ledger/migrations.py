"""Schema migrations: ``mpreg ledger upgrade`` (``Ledger.upgrade``) brings an older ledger to
this mpreg's version, as a separate, explicit step. Opening never migrates a file: a read of
an older SQLite ledger works on a migrated in-memory copy, and a write is refused until the
ledger is upgraded. A migration first verifies its input at the version it declares (the
structure matches the declared version, every chain that version has holds, its append-only
guard is intact: ``verify.check_at_version``), so a forged version number cannot make a
migration chain over records nobody has verified; then it verifies its output before the
transaction commits. Upgrades serialise on the write lock and re-read the version inside it,
so concurrent upgrades of one ledger apply it once.

Each entry maps a version N to the function that takes a ledger from N to N + 1. Migrations
may add tables, columns, views or triggers, or widen a column's type; they never rewrite
recorded trials (1 -> 2 fills the corrections' new hash columns, the only write to an existing
row, inside the same transaction that lifts and restores that table's append-only trigger;
2 -> 3 widens the seed columns to 64 bits on PostgreSQL; 4 -> 5 fills the checkpoints' and
protocols' new chain columns the same way).
"""

from __future__ import annotations

from collections.abc import Callable

from sqlalchemy import update
from sqlalchemy.engine import Connection, Engine

from mpreg.ledger import schema as S
from mpreg.ledger.errors import LedgerError, display_url

Migration = Callable[[Connection], None]


def _v1_to_v2(conn: Connection) -> None:
    """Corrections gain a hash chain: add ``prev_hash``/``hash`` and chain existing rows."""
    from sqlalchemy import select

    from mpreg.ledger.chain import GENESIS, correction_hash

    sqlite = conn.dialect.name == "sqlite"
    for col in ("prev_hash", "hash"):
        conn.exec_driver_sql(f"ALTER TABLE corrections ADD COLUMN {col} VARCHAR(64)")
    c, t = S.corrections, S.trials
    rows = conn.execute(
        select(c, t.c.hash.label("trial_hash"))
        .select_from(c.join(t, t.c.id == c.c.trial_id))
        .order_by(c.c.id)
    ).fetchall()  # fmt: skip
    if rows:
        if sqlite:
            conn.exec_driver_sql("DROP TRIGGER corrections_no_update")
        else:
            conn.exec_driver_sql("ALTER TABLE corrections DISABLE TRIGGER corrections_append_only")
        prev = GENESIS
        for r in rows:
            m = r._mapping
            h = correction_hash(prev, m, m["trial_hash"])
            conn.execute(update(c).where(c.c.id == m["id"]).values(prev_hash=prev, hash=h))
            prev = h
        if sqlite:
            (stmt,) = [x for x in S.sqlite_trigger_sql(2) if "corrections_no_update" in x]
            conn.exec_driver_sql(stmt)
        else:
            conn.exec_driver_sql("ALTER TABLE corrections ENABLE TRIGGER corrections_append_only")


def _v2_to_v3(conn: Connection) -> None:
    """Seeds widen to 64 bits on PostgreSQL (``schema.SEED_MAX``; SQLite's INTEGER already
    holds them): the view over ``trials`` is rebuilt around the ALTER, no row is rewritten."""
    if conn.dialect.name == "sqlite":
        return
    conn.exec_driver_sql(f"DROP VIEW {S.EFFECTIVE_VIEW}")
    conn.exec_driver_sql("ALTER TABLE trials ALTER COLUMN seed TYPE BIGINT")
    conn.exec_driver_sql("ALTER TABLE checkpoints ALTER COLUMN training_seed TYPE BIGINT")
    conn.exec_driver_sql(S.EFFECTIVE_VIEW_SQL)


def _v3_to_v4(conn: Connection) -> None:
    """Runners claim slots: add the append-only ``slot_claims`` table (no existing row changes).

    Starts recorded before version 4 have no claim; they read as left by a runner that is gone.
    """
    S.slot_claims.create(conn, checkfirst=True)
    for ix in S.slot_claims.indexes:
        ix.create(conn, checkfirst=True)
    if conn.dialect.name == "sqlite":
        sql = "SELECT name FROM sqlite_master WHERE type = 'trigger'"
        stmts = S.sqlite_trigger_sql(4)
    else:
        sql = "SELECT tgname FROM pg_trigger WHERE NOT tgisinternal"
        stmts = S.postgres_trigger_sql()[1:]  # the trigger function exists since version 1
    have = {r[0] for r in conn.exec_driver_sql(sql)}
    for stmt in stmts:
        if " ON slot_claims " in stmt and stmt.split()[2] not in have:
            conn.exec_driver_sql(stmt)


def _v4_to_v5(conn: Connection) -> None:
    """Checkpoints and protocols gain hash chains (``prev_hash``/``hash``), filled for the rows
    there are, as found (trial hashes and heads are unchanged)."""
    from sqlalchemy import inspect

    for table in (S.checkpoints, S.protocols):
        have = {c["name"] for c in inspect(conn).get_columns(table.name)}
        for col in ("prev_hash", "hash"):
            if col not in have:
                conn.exec_driver_sql(f"ALTER TABLE {table.name} ADD COLUMN {col} VARCHAR(64)")
        chain_records(conn, table)


def chain_records(conn: Connection, table) -> None:
    """Fill the chain columns of a checkpoints' or protocols' table, with its append-only
    guard lifted for UPDATE inside this transaction and restored before it commits."""
    from sqlalchemy import select

    from mpreg.ledger.chain import GENESIS, record_hash

    rows = conn.execute(select(table).order_by(table.c.id)).fetchall()
    if not rows:
        return
    name = table.name
    sqlite = conn.dialect.name == "sqlite"
    if sqlite:
        conn.exec_driver_sql(f"DROP TRIGGER {name}_no_update")
    else:
        conn.exec_driver_sql(f"ALTER TABLE {name} DISABLE TRIGGER {name}_append_only")
    prev = GENESIS
    for r in rows:
        h = record_hash(name, prev, r._mapping)
        conn.execute(update(table).where(table.c.id == r.id).values(prev_hash=prev, hash=h))
        prev = h
    if sqlite:
        (stmt,) = [x for x in S.sqlite_trigger_sql(5) if f" {name}_no_update " in x]
        conn.exec_driver_sql(stmt)
    else:
        conn.exec_driver_sql(f"ALTER TABLE {name} ENABLE TRIGGER {name}_append_only")


def _v5_to_v6(conn: Connection) -> None:
    """SQLite: add the BEFORE INSERT guards that refuse an INSERT OR REPLACE over a stored
    row (``schema.sqlite_trigger_sql``); PostgreSQL has no REPLACE (its UPSERT fires the
    UPDATE guard), so nothing changes there."""
    if conn.dialect.name != "sqlite":
        return
    have = {r[0] for r in conn.exec_driver_sql("SELECT name FROM sqlite_master")}
    for stmt in S.sqlite_trigger_sql(6):
        if "_no_replace " in stmt and stmt.split()[2] not in have:
            conn.exec_driver_sql(stmt)


def _v6_to_v7(conn: Connection) -> None:
    """Trainers claim trainings: add the append-only ``training_claims`` table with its guards
    (``ledger.training_claims``; no existing row changes, and trainings registered before
    version 7 simply have no claim)."""
    S.training_claims.create(conn, checkfirst=True)
    for ix in S.training_claims.indexes:
        ix.create(conn, checkfirst=True)
    if conn.dialect.name == "sqlite":
        sql = "SELECT name FROM sqlite_master WHERE type = 'trigger'"
        stmts = S.sqlite_trigger_sql(7)
    else:
        sql = "SELECT tgname FROM pg_trigger WHERE NOT tgisinternal"
        stmts = S.postgres_trigger_sql()[1:]  # the trigger function exists since version 1
    have = {r[0] for r in conn.exec_driver_sql(sql)}
    for stmt in stmts:
        if " ON training_claims " in stmt and stmt.split()[2] not in have:
            conn.exec_driver_sql(stmt)


def migrated_copy(engine: Engine, url: str, found: int) -> Engine:
    """An in-memory copy of a read-only SQLite ledger, migrated from ``found`` to the current
    version, for reading it without writing the file (PostgreSQL: refused, clearly).

    The copy is a named shared-cache in-memory database, so each pooled connection is its own
    SQLite connection to it, as with a file: a read that holds one connection while it asks for
    another (``trial_scope`` reading the protocols) gets a second one, not a second BEGIN on
    the same one ("cannot start a transaction within a transaction", which a single shared
    connection gave). The engine keeps one connection open for its lifetime, which keeps the
    database alive while the pool closes and reopens the others."""
    if engine.dialect.name != "sqlite":
        raise LedgerError(
            f"ledger {display_url(url)} has schema version {found} (this mpreg: "
            f"{S.SCHEMA_VERSION}): it cannot be read through a migrated copy on PostgreSQL: run "
            "`mpreg ledger upgrade` (it verifies the ledger, then migrates it)"
        )
    import sqlite3
    import uuid

    from sqlalchemy import create_engine, event
    from sqlalchemy.pool import QueuePool

    from mpreg.ledger.engine import _sqlite_begin, _sqlite_pragmas, busy_timeout_s

    # every connection of this process that names it shares it (the uuid keeps two copies
    # apart); a memdb database would refuse the WAL-mode header the backup copies
    uri = f"file:mpreg-migrated-copy-{uuid.uuid4().hex}?mode=memory&cache=shared"
    timeout = busy_timeout_s()

    def connect() -> sqlite3.Connection:
        return sqlite3.connect(uri, uri=True, timeout=timeout, check_same_thread=False)

    keeper = connect()
    raw = engine.raw_connection()
    try:
        raw.driver_connection.backup(keeper)
    finally:
        raw.close()
        engine.dispose()
    copy = create_engine(
        "sqlite://", creator=connect, poolclass=QueuePool, pool_size=1, max_overflow=4
    )
    copy.mpreg_keeper = keeper  # type: ignore[attr-defined]  # the copy lives while the engine does
    event.listen(copy, "connect", _sqlite_pragmas(False))
    event.listen(copy, "begin", _sqlite_begin)
    migrate(copy, found)
    return copy


MIGRATIONS: dict[int, Migration] = {
    1: _v1_to_v2, 2: _v2_to_v3, 3: _v3_to_v4, 4: _v4_to_v5, 5: _v5_to_v6, 6: _v6_to_v7,
}  # fmt: skip


def migrate(
    engine: Engine,
    found: int | None = None,
    migrations: dict[int, Migration] | None = None,
    target: int = S.SCHEMA_VERSION,
    check: bool | None = None,
) -> int:
    """``upgrade``, returning only the version the ledger has now."""
    return upgrade(engine, found, migrations, target, check)[1]


def upgrade(
    engine: Engine,
    found: int | None = None,
    migrations: dict[int, Migration] | None = None,
    target: int = S.SCHEMA_VERSION,
    check: bool | None = None,
) -> tuple[int, int]:
    """Bring a ledger to ``target`` in one serialised write transaction; returns the version
    it has now. The version is re-read under the write lock (``found`` is what the caller
    saw), so an upgrade another process finished meanwhile is not applied twice. ``check``
    (default: with the real migrations) verifies the input at its declared version before
    any step and the output at ``target`` before commit (``UnverifiedLedgerError``).
    Returns the version found under the lock and the version now."""
    from sqlalchemy import select, text

    from mpreg.ledger.engine import WRITE_OPTION
    from mpreg.ledger.verify import check_at_version

    steps = MIGRATIONS if migrations is None else migrations
    check = migrations is None if check is None else check
    with engine.connect() as c, c.execution_options(**{WRITE_OPTION: True}).begin():
        conn = c
        if conn.dialect.name == "postgresql":
            from mpreg.ledger.store import _PG_LOCK_KEY

            conn.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": _PG_LOCK_KEY})
        row = conn.execute(
            select(S.ledger_meta.c.value).where(S.ledger_meta.c.key == "schema_version")
        ).first()
        try:
            version = int(row[0]) if row else found
        except ValueError:
            version = found
        if version is None:
            raise LedgerError("ledger has an unknown schema version: not upgraded")
        seen = version
        if version >= target:
            return seen, version
        if check:
            check_at_version(conn, version, "before the upgrade")
        while version < target:
            step = steps.get(version)
            if step is None:
                raise LedgerError(f"no migration from ledger schema version {version}")
            step(conn)
            version += 1
        conn.execute(
            update(S.ledger_meta).where(S.ledger_meta.c.key == "schema_version")
            .values(value=str(version))
        )  # fmt: skip
        if check:
            check_at_version(conn, version, "after the upgrade")
    return seen, version
