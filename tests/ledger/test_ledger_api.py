"""Ledger API on every backend: appends, chain, corrections, append-only, tamper evidence."""

from __future__ import annotations

import pytest
from sqlalchemy import text

from mpreg.ledger.chain import GENESIS
from mpreg.ledger.errors import LedgerError
from mpreg.ledger.schema import SCHEMA_VERSION
from mpreg.ledger.store import Ledger


def test_init_empty_head(ledger_url):
    with Ledger.init(ledger_url) as lg:
        assert lg.head() == (0, GENESIS)
        assert lg.verify().ok
        assert lg.meta()["schema_version"] == str(SCHEMA_VERSION)


def test_append_chain_and_verify(ledger_url, make_trial):
    with Ledger.init(ledger_url) as lg:
        first = lg.append_trial(make_trial(seed=1))
        second = lg.append_trial(
            make_trial(seed=2, success=False, abort=True, abort_reason="force_limit")
        )
        assert (first["id"], second["id"]) == (1, 2)
        n, head = lg.head()
        assert n == 2 and head == second["hash"] != first["hash"]
        res = lg.verify(expect=f"2:{head}")
        assert res.ok and res.count == 2 and res.head == head
        rows = lg.trials()
        assert rows[1]["prev_hash"] == first["hash"]
        assert rows[1]["aborted"] is True and rows[1]["abort_reason"] == "force_limit"
        # an unknown sha256 was registered as an external checkpoint of the trial's setting
        (ck,) = lg.checkpoints()
        assert ck["external"] and ck["setting"] == "full"


def test_batch_is_all_or_nothing(ledger_url, make_trial):
    with Ledger.init(ledger_url) as lg:
        lg.append_trial(make_trial())
        before = lg.head()
        with pytest.raises(LedgerError, match="row 3: unknown setting"):
            lg.append_trials([make_trial(), make_trial(), make_trial(setting="bogus")])
        assert lg.head() == before


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ({"setting": "turbo"}, "unknown setting"),
        ({"condition": "dark"}, "unknown condition"),
        ({"success": "maybe"}, "success must be"),
        ({"seed": "abc"}, "seed must be an integer"),
        ({"success": True, "abort": True}, "cannot both succeed and abort"),
        ({"executed_jerk_rms": "fast"}, "executed_jerk_rms must be a number"),
        ({"runner": "cloud"}, "unknown runner"),
        ({"checkpoint": "nope"}, "unknown checkpoint"),
        ({"started_at": "yesterday"}, "ISO-8601"),
    ],
)
def test_bad_trials_refused(ledger_url, make_trial, override, message):
    with Ledger.init(ledger_url) as lg:
        with pytest.raises(LedgerError, match=message):
            lg.append_trial(make_trial(**override))
        assert lg.head() == (0, GENESIS)


def test_corrections_apply_without_erasing(ledger_url, make_trial):
    with Ledger.init(ledger_url) as lg:
        for seed in range(4):
            lg.append_trial(make_trial(seed=seed, success=seed % 2 == 0))
        head = lg.head()
        lg.correct(1, "exclude", "camera cable unplugged", "alice")
        lg.correct(2, "relabel", "plug was seated; evaluator misread", "bob", new_success=True)
        with pytest.raises(LedgerError, match="needs a reason"):
            lg.correct(3, "exclude", "   ", "bob")
        with pytest.raises(LedgerError, match="no trial"):
            lg.correct(99, "exclude", "x", "bob")
        rows = {r["id"]: r for r in lg.trials()}
        assert rows[1]["excluded"] and rows[1]["success"] is True
        assert rows[2]["success"] is False and rows[2]["effective_success"] is True
        (full,) = lg.summary()
        assert (full["trials"], full["successes"], full["excluded"]) == (3, 2, 1)
        assert [c["action"] for c in lg.corrections()] == ["exclude", "relabel"]
        assert lg.head() == head  # corrections do not touch the trial chain
        assert lg.verify().ok


def test_relabel_aborted_as_success_refused(ledger_url, make_trial):
    with Ledger.init(ledger_url) as lg:
        lg.append_trial(make_trial(success=False, abort=True))
        with pytest.raises(LedgerError, match="aborted"):
            lg.correct(1, "relabel", "r", "op", new_success=True)


@pytest.mark.parametrize("table", ["trials", "corrections", "checkpoints"])
@pytest.mark.parametrize("statement", ["UPDATE {t} SET id = id", "DELETE FROM {t}"])
def test_database_refuses_update_and_delete(ledger_url, make_trial, table, statement):
    with Ledger.init(ledger_url) as lg:
        lg.append_trial(make_trial())
        lg.correct(1, "exclude", "why", "who")
        with pytest.raises(Exception, match="append-only"):
            with lg.engine.begin() as conn:
                conn.execute(text(statement.format(t=table)))
        assert lg.verify().ok


def test_edit_behind_triggers_is_found(ledger_url, make_trial, behind_the_triggers):
    with Ledger.init(ledger_url) as lg:
        for seed in range(5):
            lg.append_trial(make_trial(seed=seed, success=False))
        behind_the_triggers(
            lg,
            "UPDATE trials SET success = TRUE WHERE id = 3"
            if lg.dialect == "postgresql"
            else "UPDATE trials SET success = 1 WHERE id = 3",
        )
        res = lg.verify()
        assert not res.ok and res.first_bad_id == 3 and "content" in res.message


def test_deleted_middle_row_is_found(ledger_url, make_trial, behind_the_triggers):
    with Ledger.init(ledger_url) as lg:
        for seed in range(5):
            lg.append_trial(make_trial(seed=seed))
        behind_the_triggers(lg, "DELETE FROM trials WHERE id = 2")
        res = lg.verify()
        assert not res.ok and res.first_bad_id == 2


def test_truncation_found_against_head(ledger_url, make_trial, behind_the_triggers):
    with Ledger.init(ledger_url) as lg:
        for seed in range(5):
            lg.append_trial(make_trial(seed=seed))
        count, head = lg.head()
        behind_the_triggers(lg, "DELETE FROM trials WHERE id >= 4")
        assert lg.verify().ok  # a clean tail cut is only visible against a quoted head
        res = lg.verify(expect=f"{count}:{head}")
        assert not res.ok and "truncated" in res.message
        # a longer ledger still carries the quoted head at its position
        lg.append_trial(make_trial(seed=10))
        assert not lg.verify(expect=f"{count}:{head}").ok


def test_expect_passes_on_growth(ledger_url, make_trial):
    with Ledger.init(ledger_url) as lg:
        lg.append_trial(make_trial())
        quoted = "{}:{}".format(*lg.head())
        lg.append_trial(make_trial(seed=2))
        assert lg.verify(expect=quoted).ok


def _corrected_ledger(lg, make_trial):
    for seed in range(4):
        lg.append_trial(make_trial(seed=seed, success=False))
    lg.correct(1, "exclude", "camera cable unplugged", "alice")
    lg.correct(3, "relabel", "plug was seated", "bob", new_success=True)
    lg.correct(2, "exclude", "operator bumped the strip", "carol")


def test_corrections_are_chained_and_quoted(ledger_url, make_trial):
    with Ledger.init(ledger_url) as lg:
        assert lg.corrections_head() == (0, GENESIS)
        assert lg.quoted_head() == "{}:{}".format(*lg.head())
        _corrected_ledger(lg, make_trial)
        rows = lg.corrections()
        assert rows[0]["prev_hash"] == GENESIS
        assert [r["prev_hash"] for r in rows[1:]] == [r["hash"] for r in rows[:-1]]
        c, ch = lg.corrections_head()
        assert (c, ch) == (3, rows[-1]["hash"])
        quoted = lg.quoted_head()
        assert quoted == "{}:{}+3:{}".format(*lg.head(), ch)
        assert lg.verify(expect=quoted).ok
        lg.correct(4, "exclude", "later", "dave")
        assert lg.verify(expect=quoted).ok  # growth keeps the quoted position
        with pytest.raises(LedgerError, match="COUNT:HASH"):
            lg.verify(expect="4:ab+1:cd+2:ef")


@pytest.mark.parametrize(
    ("sql", "message"),
    [
        (
            "UPDATE corrections SET reason = 'nothing happened' WHERE id = 2",
            "correction 2: content",
        ),
        ("UPDATE corrections SET trial_id = 4 WHERE id = 1", "correction 1: content"),
        ("DELETE FROM corrections WHERE id = 2", "correction 2 is missing"),
    ],
)
def test_correction_edit_behind_triggers_is_found(
    ledger_url, make_trial, sql, message, behind_the_triggers
):
    with Ledger.init(ledger_url) as lg:
        _corrected_ledger(lg, make_trial)
        assert lg.verify().ok
        behind_the_triggers(lg, sql, "corrections")
        res = lg.verify()
        assert not res.ok and message in res.message


def test_correction_truncation_found_against_head(ledger_url, make_trial, behind_the_triggers):
    with Ledger.init(ledger_url) as lg:
        _corrected_ledger(lg, make_trial)
        quoted = lg.quoted_head()
        behind_the_triggers(lg, "DELETE FROM corrections WHERE id = 3", "corrections")
        assert lg.verify().ok  # a clean tail cut is only visible against a quoted head
        res = lg.verify(expect=quoted)
        assert not res.ok and "3 corrections" not in res.message and "truncated" in res.message


def test_migration_1_to_2_chains_existing_corrections(ledger_url, make_trial, make_version):
    """A version-1 ledger (corrections without hash columns) is brought to version 2 by
    ``upgrade``; the chain it gets equals the one written by version 2 itself."""
    with Ledger.init(ledger_url) as lg:
        _corrected_ledger(lg, make_trial)
        want = [(r["prev_hash"], r["hash"]) for r in lg.corrections()]
        make_version(lg, 1)
    with pytest.raises(LedgerError, match="mpreg ledger upgrade"):
        Ledger.open(ledger_url)  # opening for a write never migrates
    assert Ledger.upgrade(ledger_url) == (1, SCHEMA_VERSION)
    with Ledger.open(ledger_url) as lg:
        assert lg.meta()["schema_version"] == str(SCHEMA_VERSION)
        assert [(r["prev_hash"], r["hash"]) for r in lg.corrections()] == want
        assert lg.verify().ok
        from sqlalchemy.exc import DBAPIError

        with pytest.raises(DBAPIError, match="append-only"):
            with lg.engine.begin() as conn:
                conn.exec_driver_sql("UPDATE corrections SET reason = 'x' WHERE id = 1")
        lg.correct(4, "exclude", "after the migration", "erin")
        assert lg.verify().ok and lg.corrections_head()[0] == 4


def test_dropped_triggers_fail_verify(sqlite_url, make_trial):
    with Ledger.init(sqlite_url) as lg:
        lg.append_trial(make_trial())
        with lg.engine.begin() as conn:
            conn.exec_driver_sql("DROP TRIGGER trials_no_update")
        res = lg.verify()
        assert not res.ok and "triggers" in res.message


def test_protocol_vocabulary_governs_names(ledger_url, make_trial):
    with Ledger.init(ledger_url) as lg:
        lg.lock_protocol("x", "b" * 64, "t", "1", ["alpha", "beta"], ["dim"])
        lg.append_trial(make_trial(setting="alpha", condition="dim", checkpoint="c" * 64))
        with pytest.raises(LedgerError, match="unknown setting 'full'"):
            lg.append_trial(make_trial())


def test_checkpoint_registration_idempotent(ledger_url):
    with Ledger.init(ledger_url) as lg:
        a = lg.register_checkpoint(
            "d" * 64, "neither", training_seed=3, weights={"jerk": 0.0, "curvature": 0.0}
        )
        assert lg.register_checkpoint("d" * 64, "neither") == a
        with pytest.raises(LedgerError, match="registered for setting"):
            lg.register_checkpoint("d" * 64, "full")
        assert lg.checkpoint(a)["weights"] == {"jerk": 0.0, "curvature": 0.0}
        assert lg.checkpoint("d" * 12)["id"] == a
        with pytest.raises(LedgerError, match="64 hex"):
            lg.register_checkpoint("xyz", "full")


def test_schema_versions(sqlite_url):
    from mpreg.ledger import schema
    from mpreg.ledger.migrations import migrate

    Ledger.init(sqlite_url).close()
    lg = Ledger.open(sqlite_url)
    with lg.engine.begin() as conn:
        conn.exec_driver_sql(
            f"UPDATE ledger_meta SET value = '{schema.SCHEMA_VERSION + 1}' "
            "WHERE key = 'schema_version'"
        )
    lg.close()
    with pytest.raises(LedgerError, match="newer than this mpreg supports"):
        Ledger.open(sqlite_url)
    # a migration path: an older ledger is brought forward step by step
    lg = Ledger(
        __import__("mpreg.ledger.engine", fromlist=["x"]).make_engine(sqlite_url), sqlite_url
    )
    with lg.engine.begin() as conn:
        conn.exec_driver_sql("UPDATE ledger_meta SET value = '0' WHERE key = 'schema_version'")
    applied = []
    versions = range(schema.SCHEMA_VERSION)
    steps = {v: (lambda conn, v=v: applied.append(f"{v}->{v + 1}")) for v in versions}
    migrate(lg.engine, 0, steps)
    assert applied == [f"{v}->{v + 1}" for v in versions]
    assert lg.meta()["schema_version"] == str(schema.SCHEMA_VERSION)
    with lg.engine.begin() as conn:  # (an upgrade re-reads the version under the lock)
        conn.exec_driver_sql("UPDATE ledger_meta SET value = '0' WHERE key = 'schema_version'")
    with pytest.raises(LedgerError, match="no migration"):
        migrate(lg.engine, 0, {})
    lg.close()


def test_not_a_ledger(tmp_path):
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"this is not sqlite at all" * 100)
    with pytest.raises(LedgerError, match="cannot open ledger"):
        Ledger.open(f"sqlite:///{junk}")
    import sqlite3

    other = tmp_path / "other.db"
    con = sqlite3.connect(other)
    con.execute("CREATE TABLE t (x)")
    con.commit()
    con.close()
    with pytest.raises(LedgerError, match="not an mpreg ledger"):
        Ledger.open(f"sqlite:///{other}")
    with pytest.raises(LedgerError, match="no ledger at"):
        Ledger.open(f"sqlite:///{tmp_path / 'missing.db'}")
    assert not (tmp_path / "missing.db").exists()
    with pytest.raises(LedgerError, match="directory does not exist"):
        Ledger.init(f"sqlite:///{tmp_path / 'nowhere' / 'l.db'}")
    with pytest.raises(LedgerError, match="unsupported ledger backend"):
        Ledger.open("mysql://x/y")
