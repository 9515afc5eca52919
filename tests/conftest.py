"""Shared fixtures: temporary SQLite ledgers and, when CI provides one, PostgreSQL.

Under pytest-xdist (``make test`` runs ``-n 3``) each worker gets a database of its own on
the one server: ``pytest_configure`` creates ``<database>_<worker>`` and points
``MPREG_TEST_POSTGRES_URL`` (which the tests and the CLI subprocesses they start read) at it,
so the workers' schema resets never touch each other's tables.

The suite runs on the reference kernels (``mpreg.runner.kernels``: numpy and torch capped at
AVX2), set here before either is imported and inherited by the xdist workers and every
subprocess a test starts: its byte pins (the solo smoke checkpoint, study v3's golden report)
were taken on an AVX2 machine, and AVX-512 kernels round differently in the last digits.
"""

from __future__ import annotations

import os

import pytest

from mpreg.runner.kernels import apply_reference_kernels

try:
    apply_reference_kernels()
except RuntimeError as exc:  # a plugin imported numpy or torch first: say how to run instead
    raise pytest.UsageError(
        f'{exc}; export them first: eval "$(python -m mpreg.runner.kernels --export)"'
    ) from None

# Hypothesis (the property tests): ``gate``, the default, draws the same examples on every run
# (derandomized: seeded from each test's source, so they change only with the test or
# Hypothesis), so a CI run cannot fail on a new random draw; ``explore`` draws fresh ones
# (``make fuzz``: ``-m hypothesis --hypothesis-profile=explore``, the plugin's own marker and
# option; the option wins over this default). Both print the reproduction blob of a shrunk
# failure; its example then becomes a fixed test (as test_sim_rotations.py's
# ``test_a_rotation_just_outside_the_old_half_turn_band_round_trips``).
from hypothesis import settings as _hypothesis_settings  # noqa: E402 - after the kernels

_hypothesis_settings.register_profile("gate", derandomize=True, database=None, print_blob=True)
_hypothesis_settings.register_profile("explore", derandomize=False, print_blob=True)
_hypothesis_settings.load_profile("gate")

PG_ENV = "MPREG_TEST_POSTGRES_URL"


def pytest_configure(config) -> None:
    """Give this xdist worker its own PostgreSQL database (created if missing)."""
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    base = os.environ.get(PG_ENV)
    if worker and base:
        os.environ[PG_ENV] = _worker_database(base, worker)


def _worker_database(url: str, worker: str) -> str:
    """URL of the database ``<name>_<worker>`` beside the one ``url`` names, created once."""
    from sqlalchemy import create_engine, text
    from sqlalchemy.engine import make_url

    parsed = make_url(url)
    name = f"{parsed.database}_{worker}"
    if not name.replace("_", "").isalnum():
        raise pytest.UsageError(f"unexpected PostgreSQL test database name {name!r}")
    engine = create_engine(url, isolation_level="AUTOCOMMIT")
    try:
        with engine.connect() as conn:
            found = conn.execute(text("SELECT 1 FROM pg_database WHERE datname = :n"), {"n": name})
            if found.first() is None:
                conn.execute(text(f'CREATE DATABASE "{name}"'))
    finally:
        engine.dispose()
    return parsed.set(database=name).render_as_string(hide_password=False)


def pg_url() -> str | None:
    """This process's PostgreSQL test database (its worker's own under xdist), or None."""
    return os.environ.get(PG_ENV)


def __getattr__(name: str) -> str | None:
    """``from tests.conftest import PG_URL``: read when imported, so a test module gets its
    worker's database (set by ``pytest_configure``), not the one the run started with."""
    if name == "PG_URL":
        return pg_url()
    raise AttributeError(name)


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
    url = pg_url()
    if not url:
        pytest.skip("no PostgreSQL server: set MPREG_TEST_POSTGRES_URL (.ci/run does)")
    _reset_postgres(url)
    return url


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


def pytest_collection_modifyitems(config, items) -> None:
    """Under pytest-xdist (``make test``: ``--dist loadgroup``) each test module runs on one
    worker, so its module-scoped fixtures are built once; a test that names its own
    ``xdist_group`` (a Ray cluster, chromium: one at a time) joins that group instead."""
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        return
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::", 1)[0]))
