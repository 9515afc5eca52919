"""Fixtures of the ledger's tests. ``make_version``: take a current ledger back to an older
schema's structure (for PostgreSQL, where no ledger written by old code is committed): what
each version added is removed, newest first. The result is checked against the committed
ledgers written by the old code itself (``test_old_ledgers.py``: same tables, columns and
triggers)."""

from __future__ import annotations

import pytest

from mpreg.ledger import schema as S


def make_version(lg, version: int) -> None:
    """Strip ``lg`` (a current, closed-for-writes ledger) to schema ``version``'s structure."""
    sqlite = lg.dialect == "sqlite"
    with lg.engine.begin() as conn:
        if version < 7:
            conn.exec_driver_sql("DROP TABLE training_claims")
        if version < 6 and sqlite:
            for table in S.IMMUTABLE_TABLES:
                conn.exec_driver_sql(f"DROP TRIGGER IF EXISTS {table}_no_replace")
        if version < 5:
            for table in ("checkpoints", "protocols"):
                for col in ("prev_hash", "hash"):
                    conn.exec_driver_sql(f"ALTER TABLE {table} DROP COLUMN {col}")
        if version < 4:
            conn.exec_driver_sql("DROP TABLE slot_claims")
        if version < 3 and not sqlite:
            conn.exec_driver_sql(f"DROP VIEW {S.EFFECTIVE_VIEW}")
            conn.exec_driver_sql("ALTER TABLE trials ALTER COLUMN seed TYPE INTEGER")
            conn.exec_driver_sql("ALTER TABLE checkpoints ALTER COLUMN training_seed TYPE INTEGER")
            conn.exec_driver_sql(S.EFFECTIVE_VIEW_SQL)
        if version < 2:
            if not sqlite:
                conn.exec_driver_sql(f"DROP VIEW {S.EFFECTIVE_VIEW}")
            for col in ("prev_hash", "hash"):
                conn.exec_driver_sql(f"ALTER TABLE corrections DROP COLUMN {col}")
            if not sqlite:
                conn.exec_driver_sql(S.EFFECTIVE_VIEW_SQL)
        conn.exec_driver_sql(
            f"UPDATE ledger_meta SET value = '{int(version)}' WHERE key = 'schema_version'"
        )


@pytest.fixture(name="make_version")
def make_version_fixture():
    """``make_version(ledger, version)``: strip a current ledger to an older structure."""
    return make_version
