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
