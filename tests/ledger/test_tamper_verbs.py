"""The append-only guard against every SQL verb and conflict clause, from a hostile connection
(plain ``sqlite3``, none of mpreg's pragmas: ``recursive_triggers`` off), and writes the
database drops or alters silently (a ``RAISE(IGNORE)`` trigger on SQLite, a ``DO INSTEAD
NOTHING`` rule or row-level security on PostgreSQL): every write confirms what it stored, and
``verify`` names the trigger or rule (issue 22, causes 1 and 3)."""

from __future__ import annotations

import hashlib
import shutil
import sqlite3
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from mpreg.cli.main import app
from mpreg.data import data_path
from mpreg.ledger import schema as S
from mpreg.ledger.claims import Claimant
from mpreg.ledger.errors import LedgerError
from mpreg.ledger.store import Ledger
from mpreg.ledger.training_claims import claim_training

SAMPLE = str(data_path("sample", "sample_trials.csv"))


def _full_ledger(url: str, make_trial) -> None:
    """A ledger with at least one row in every immutable table."""
    with Ledger.init(url) as lg:
        pid = lg.lock_protocol("p\n", "d" * 64, "t", "1", ["full"], ["seen"])
        lg.add_slots(pid, [
            {"position": i, "block": 0, "setting": "full", "condition": "seen", "replicate": 0,
             "training_run": 0, "blind_code": f"B{i}", "trial_seed": i} for i in range(3)
        ])  # fmt: skip
        slots = lg.slots(pid)
        assert lg.claim_slot(slots[0]["id"], Claimant.current())
        assert claim_training(lg, pid, "full", 1, {"bc": 0.0}, Claimant.current())
        lg.register_checkpoint("b" * 64, "full", training_seed=0)
        lg.append_trial(make_trial(seed=1, slot_id=slots[0]["id"], protocol_id=pid,
                                   checkpoint="b" * 64))  # fmt: skip
        lg.append_trial(make_trial(seed=2, checkpoint="c" * 64, success=False))
        lg.correct(1, "exclude", "bumped", "alice")
        for table in S.IMMUTABLE_TABLES:
            with lg.engine.connect() as conn:
                assert conn.exec_driver_sql(f"SELECT count(*) FROM {table}").scalar(), table


@pytest.fixture(scope="module")
def full_sqlite(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("full") / "full.db"

    def make_trial(**kw):
        base = {"setting": "full", "condition": "seen", "seed": 1, "checkpoint": "a" * 64,
                "success": True, "abort": False, "runner": "sim", "duration_s": 3.0}  # fmt: skip
        return {**base, **kw}

    _full_ledger(f"sqlite:///{path}", make_trial)
    return path


def _dump(path: Path) -> dict[str, list[tuple]]:
    con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        return {t: con.execute(f"SELECT * FROM {t} ORDER BY id").fetchall()
                for t in S.IMMUTABLE_TABLES}  # fmt: skip
    finally:
        con.close()


def _other(value):
    """A value of the same kind that differs from ``value``."""
    if value is None:
        return "x"
    if isinstance(value, int):
        return value + 7
    if isinstance(value, float):
        return value + 0.5
    return str(value) + "x"


VERBS = ("INSERT OR REPLACE", "REPLACE", "INSERT OR IGNORE", "INSERT OR FAIL",
         "INSERT OR ABORT", "INSERT OR ROLLBACK", "UPSERT", "UPDATE", "UPDATE OR REPLACE",
         "DELETE")  # fmt: skip


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    verb=st.sampled_from(VERBS),
    table=st.sampled_from(S.IMMUTABLE_TABLES),
    new_id=st.booleans(),
    column=st.integers(min_value=0, max_value=40),
)
def test_no_sql_verb_changes_a_stored_row(full_sqlite, tmp_path_factory, verb, table, new_id,
                                          column):  # fmt: skip
    """Whatever the verb and conflict clause, from a connection without mpreg's pragmas: the
    statement is refused, or it changes nothing stored. ``new_id``: the new row conflicts on
    another unique key (a checkpoint's sha256, a trial's slot) rather than on its id."""
    path = tmp_path_factory.mktemp("tamper") / "l.db"
    shutil.copy(full_sqlite, path)
    before = _dump(path)
    con = sqlite3.connect(path, isolation_level=None)
    cur = con.execute(f"SELECT * FROM {table} ORDER BY id LIMIT 1")
    names = [d[0] for d in cur.description]
    row = dict(zip(names, cur.fetchone(), strict=True))
    editable = [n for n in names if n != "id"]
    col = editable[column % len(editable)]
    changed = {**row, col: _other(row[col])}
    if new_id:
        changed["id"] = row["id"] + 1000
    cols, marks = ", ".join(names), ", ".join("?" * len(names))
    values = [changed[n] for n in names]
    if verb == "UPSERT":
        sql = (f"INSERT INTO {table} ({cols}) VALUES ({marks}) ON CONFLICT DO UPDATE SET "
               f"{col} = excluded.{col}")  # fmt: skip
    elif verb.startswith(("INSERT", "REPLACE")):
        sql = f"{verb} INTO {table} ({cols}) VALUES ({marks})"
    elif verb.startswith("UPDATE"):
        sql, values = f"{verb} {table} SET {col} = ? WHERE id = ?", [changed[col], row["id"]]
    else:
        sql, values = f"DELETE FROM {table} WHERE id = ?", [row["id"]]
    con.execute("BEGIN")
    try:
        con.execute(sql, values)
    except sqlite3.DatabaseError:
        con.execute("ROLLBACK") if con.in_transaction else None
    else:
        con.execute("COMMIT")
    con.close()
    after = _dump(path)
    # a new row under a fresh id and fresh keys is an append (allowed); nothing stored changes
    for t in S.IMMUTABLE_TABLES:
        assert after[t][: len(before[t])] == before[t], (verb, table, col, new_id)


def test_insert_or_replace_is_refused_and_verify_checks_the_guard(sqlite_url, make_trial):
    """Cause 1, the example: INSERT OR REPLACE of the last trial with a recomputed hash (its
    chain stays consistent) is refused; with the guard dropped, verify names it."""
    from mpreg.ledger.chain import trial_hash

    with Ledger.init(sqlite_url) as lg:
        for seed in range(3):
            lg.append_trial(make_trial(seed=seed))
        last = lg.trials()[-1]
    path = Path(sqlite_url[len("sqlite:///") :])
    con = sqlite3.connect(path, isolation_level=None)
    cur = con.execute("SELECT * FROM trials WHERE id = 3")
    names = [d[0] for d in cur.description]
    row = dict(zip(names, cur.fetchone(), strict=True))
    row["success"] = 0
    row["hash"] = trial_hash(row["prev_hash"], row)
    sql = (
        f"INSERT OR REPLACE INTO trials ({', '.join(names)}) VALUES ({', '.join('?' * len(names))})"
    )
    with pytest.raises(sqlite3.IntegrityError, match="append-only"):
        con.execute(sql, [row[n] for n in names])
    con.execute("DROP TRIGGER trials_no_replace")
    con.execute(sql, [row[n] for n in names])  # what schema 5 let through
    con.close()
    with Ledger.open(sqlite_url) as lg:
        assert lg.trials()[-1]["success"] is False and last["success"] is True
        res = lg.verify()
        assert not res.ok and res.kind == "triggers" and "trials_no_replace" in res.message


def _cli(*args: str):
    return CliRunner().invoke(app, list(args))


@pytest.mark.parametrize("table", ["trials", "checkpoints", "corrections", "protocols", "slots"])
def test_a_write_sqlite_drops_is_not_reported_as_done(sqlite_url, make_trial, table):
    """Cause 3 (SQLite): a RAISE(IGNORE) insert trigger makes the database drop rows without
    an error; the write fails in one line, stores nothing, and verify names the trigger."""
    with Ledger.init(sqlite_url) as lg:
        lg.append_trial(make_trial())
        head = lg.head_lines()
    path = Path(sqlite_url[len("sqlite:///") :])
    con = sqlite3.connect(path)
    con.execute(f"CREATE TRIGGER drop_it BEFORE INSERT ON {table} BEGIN SELECT RAISE(IGNORE); END")
    con.commit()
    con.close()
    with Ledger.open(sqlite_url) as lg:
        with pytest.raises(LedgerError, match=f"did not store the {table}"):
            if table == "trials":
                lg.append_trials([make_trial(seed=5), make_trial(seed=6)])
            elif table == "checkpoints":
                lg.register_checkpoint("e" * 64, "full")
            elif table == "corrections":
                lg.correct(1, "exclude", "r", "o")
            elif table == "protocols":
                lg.lock_protocol("x", "f" * 64, "t", "1", ["full"], ["seen"])
            else:
                pid = lg.lock_protocol("x", "f" * 64, "t", "1", ["full"], ["seen"])
                lg.add_slots(pid, [{"position": 0, "block": 0, "setting": "full",
                                    "condition": "seen", "replicate": 0, "training_run": 0,
                                    "blind_code": "A", "trial_seed": 1}])  # fmt: skip
        assert lg.head_lines()[:2] == head[:2]
        res = lg.verify()
        assert not res.ok and "unexpected trigger drop_it" in res.message, res
    if table == "trials":
        res = _cli("ledger", "import", SAMPLE, "--ledger", sqlite_url)
        assert res.exit_code == 2 and "did not store" in res.stderr, res.output
        assert "imported 99" not in res.stderr and res.stdout == ""


@pytest.mark.postgres
@pytest.mark.parametrize("ledger_url", ["postgres"], indirect=True)
@pytest.mark.parametrize("table", ["trials", "corrections", "checkpoints"])
def test_a_write_a_postgres_rule_drops_is_not_reported_as_done(ledger_url, make_trial, table):
    """Cause 3 (PostgreSQL): ``CREATE RULE ... DO INSTEAD NOTHING``; the write fails in one
    line and stores nothing; verify names the rule."""
    with Ledger.init(ledger_url) as lg:
        lg.append_trial(make_trial())
        head = lg.head_lines()
        with lg.engine.begin() as conn:
            conn.exec_driver_sql(f"CREATE RULE drop_it AS ON INSERT TO {table} DO INSTEAD NOTHING")
        with pytest.raises(LedgerError, match=f"did not store the {table}"):
            if table == "trials":
                lg.append_trials([make_trial(seed=5), make_trial(seed=6)])
            elif table == "checkpoints":
                lg.register_checkpoint("e" * 64, "full")
            else:
                lg.correct(1, "exclude", "r", "o")
        assert lg.head_lines()[:2] == head[:2]
        res = lg.verify()
        assert not res.ok and f"unexpected rule drop_it on {table}" in res.message, res
    if table == "trials":
        res = _cli("ledger", "import", SAMPLE, "--ledger", ledger_url)
        assert res.exit_code == 2 and "did not store" in res.stderr, res.output


@pytest.mark.postgres
@pytest.mark.parametrize("ledger_url", ["postgres"], indirect=True)
@pytest.mark.parametrize("rule", [
    "CREATE RULE r AS ON UPDATE TO trials DO INSTEAD NOTHING",
    "CREATE RULE r AS ON DELETE TO corrections DO INSTEAD NOTHING",
    "ALTER TABLE trials ENABLE ROW LEVEL SECURITY",
])  # fmt: skip
def test_postgres_rules_and_row_security_fail_verify(ledger_url, make_trial, rule):
    with Ledger.init(ledger_url) as lg:
        lg.append_trial(make_trial())
        assert lg.verify().ok
        with lg.engine.begin() as conn:
            conn.exec_driver_sql(rule)
        res = lg.verify()
        assert not res.ok and res.kind == "triggers", res
        assert "rule r on" in res.message or "row-level security on trials" in res.message


def test_verify_never_writes(sqlite_url, make_trial):
    """verify of a current ledger (writable: it also probes the guard, rolled back) leaves the
    database file byte for byte as it was, and no data in a write-ahead log."""
    with Ledger.init(sqlite_url) as lg:
        for seed in range(5):
            lg.append_trial(make_trial(seed=seed))
        lg.correct(2, "exclude", "r", "o")
    path = Path(sqlite_url[len("sqlite:///") :])
    before = hashlib.sha256(path.read_bytes()).hexdigest()
    for _ in range(2):
        res = _cli("ledger", "verify", "--ledger", sqlite_url)
        assert res.exit_code == 0, res.output
    assert hashlib.sha256(path.read_bytes()).hexdigest() == before
    wal = Path(f"{path}-wal")
    assert not wal.exists() or wal.stat().st_size == 0
