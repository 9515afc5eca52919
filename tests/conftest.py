"""Shared fixtures: temporary SQLite ledgers and, when CI provides one, PostgreSQL."""

from __future__ import annotations

import os

import pytest

PG_URL = os.environ.get("MPREG_TEST_POSTGRES_URL")


def _reset_postgres(url: str) -> None:
    from sqlalchemy import create_engine, text

    engine = create_engine(url)
    with engine.begin() as conn:
        conn.execute(text("DROP SCHEMA IF EXISTS public CASCADE"))
        conn.execute(text("CREATE SCHEMA public"))
    engine.dispose()


@pytest.fixture
def sqlite_url(tmp_path) -> str:
    """URL of a not-yet-created SQLite ledger in a temporary directory."""
    return f"sqlite:///{tmp_path / 'ledger.db'}"


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def ledger_url(request, tmp_path) -> str:
    """A fresh, empty database URL on each backend (PostgreSQL only when CI gives a server)."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'ledger.db'}"
    if not PG_URL:
        pytest.skip("no PostgreSQL server: set MPREG_TEST_POSTGRES_URL (.ci/run does)")
    _reset_postgres(PG_URL)
    return PG_URL


SHA_A = "a" * 64


@pytest.fixture
def make_trial():
    """Builder of valid trial records; keyword arguments override fields."""

    def build(**overrides):
        base = {
            "setting": "full",
            "condition": "seen",
            "seed": 1,
            "checkpoint": SHA_A,
            "success": True,
            "abort": False,
            "runner": "sim",
            "executed_jerk_rms": 1.25,
            "duration_s": 12.0,
        }
        base.update(overrides)
        return base

    return build


def edit_behind_triggers(lg, sql: str, table: str = "trials") -> None:
    """Edit a record table with its append-only triggers removed, then put them back (what a
    hostile user with write access to the database can do; ``verify`` must notice)."""
    with lg.engine.begin() as conn:
        if lg.dialect == "sqlite":
            conn.exec_driver_sql(f"DROP TRIGGER {table}_no_update")
            conn.exec_driver_sql(f"DROP TRIGGER {table}_no_delete")
            for stmt in [sql] if isinstance(sql, str) else sql:
                conn.exec_driver_sql(stmt)
            from mpreg.ledger.schema import sqlite_trigger_sql

            for stmt in sqlite_trigger_sql():
                if f" ON {table} " in stmt and "_no_replace " not in stmt:
                    conn.exec_driver_sql(stmt)
        else:
            conn.exec_driver_sql(f"ALTER TABLE {table} DISABLE TRIGGER USER")
            for stmt in [sql] if isinstance(sql, str) else sql:
                conn.exec_driver_sql(stmt)
            conn.exec_driver_sql(f"ALTER TABLE {table} ENABLE TRIGGER USER")


@pytest.fixture
def behind_the_triggers():
    """``edit_behind_triggers(ledger, sql or [sql, ...], table)``."""
    return edit_behind_triggers
