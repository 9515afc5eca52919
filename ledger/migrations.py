"""Schema migrations, applied in order at start-up when a ledger is older than this mpreg.

Each entry maps a version N to the function that takes a ledger from N to N + 1. Migrations
may add tables, columns, views or triggers; they never rewrite recorded trials.
"""

from __future__ import annotations

from collections.abc import Callable

from sqlalchemy import update
from sqlalchemy.engine import Connection, Engine

from mpreg.ledger import schema as S
from mpreg.ledger.errors import LedgerError

Migration = Callable[[Connection], None]

MIGRATIONS: dict[int, Migration] = {}


def migrate(
    engine: Engine,
    found: int,
    migrations: dict[int, Migration] | None = None,
    target: int = S.SCHEMA_VERSION,
) -> int:
    """Bring a ledger from version ``found`` to ``target`` in one transaction."""
    steps = MIGRATIONS if migrations is None else migrations
    with engine.begin() as conn:
        version = found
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
    return version
