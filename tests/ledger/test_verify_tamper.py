"""Tampering `verify` must catch, on every backend: append-only triggers swapped, redefined or
disabled (checked by definition and by a refused UPDATE/DELETE in a rolled-back savepoint), a
checkpoint's identity swapped behind the triggers (trials re-attributed to another policy), a
locked protocol rewritten with a matching sha256; and the migration that brings existing
ledgers' checkpoints and protocols under a chain without changing a trial hash or the head."""

from __future__ import annotations

import hashlib

import pytest
from typer.testing import CliRunner

from mpreg.cli.main import app
from mpreg.data import data_path
from mpreg.ledger import schema as S
from mpreg.ledger.store import Ledger

SHA_B, SHA_C = "b" * 64, "c" * 64


def _ledger_with_two_policies(lg: Ledger, make_trial) -> None:
    lg.register_checkpoint(SHA_B, "full", training_seed=0)
    lg.register_checkpoint(SHA_C, "full", training_seed=1)
    for seed in range(6):
        lg.append_trial(make_trial(seed=seed, checkpoint=SHA_B if seed < 3 else SHA_C,
                                   success=seed < 3))  # fmt: skip
    lg.correct(2, "exclude", "bumped", "alice")


def _update_is_refused(lg: Ledger) -> bool:
    try:
        with lg.engine.begin() as conn:
            conn.exec_driver_sql("UPDATE trials SET note = note")
    except Exception as exc:
        return "append-only" in str(exc)
    return False


# ------------------------------------------------------------------ append-only triggers
def _swap_for_decoy(lg: Ledger) -> None:
    """Drop the UPDATE guard and add an unrelated trigger: the count stays the same."""
    with lg.engine.begin() as conn:
        if lg.dialect == "sqlite":
            conn.exec_driver_sql("DROP TRIGGER trials_no_update")
            conn.exec_driver_sql(
                "CREATE TRIGGER decoy AFTER INSERT ON ledger_meta BEGIN SELECT 1; END"
            )
        else:
            conn.exec_driver_sql("DROP TRIGGER trials_append_only ON trials")
            conn.exec_driver_sql(
                "CREATE FUNCTION decoy() RETURNS trigger AS $$ BEGIN RETURN NULL; END; $$ "
                "LANGUAGE plpgsql"
            )
            conn.exec_driver_sql(
                "CREATE TRIGGER decoy AFTER INSERT ON trials FOR EACH STATEMENT "
                "EXECUTE FUNCTION decoy()"
            )


def _redefine(lg: Ledger) -> None:
    """Keep every trigger's name but make the guard let UPDATEs through."""
    with lg.engine.begin() as conn:
        if lg.dialect == "sqlite":
            conn.exec_driver_sql("DROP TRIGGER trials_no_update")
            conn.exec_driver_sql(
                "CREATE TRIGGER trials_no_update BEFORE UPDATE ON trials BEGIN SELECT 1; END"
            )
        else:
            conn.exec_driver_sql(
                "CREATE OR REPLACE FUNCTION mpreg_append_only() RETURNS trigger AS $$ BEGIN "
                "IF TG_OP = 'UPDATE' THEN RETURN NEW; END IF; RAISE EXCEPTION "
                "'mpreg ledger is append-only: %% on %% refused', TG_OP, TG_TABLE_NAME; END; $$ "
                "LANGUAGE plpgsql"
            )


@pytest.mark.parametrize("tamper", [_swap_for_decoy, _redefine])
def test_altered_triggers_fail_verify(ledger_url, make_trial, tamper):
    with Ledger.init(ledger_url) as lg:
        _ledger_with_two_policies(lg, make_trial)
        assert lg.verify().ok and _update_is_refused(lg)
        tamper(lg)
        assert not _update_is_refused(lg)  # the guard is really gone
        res = lg.verify()
        assert not res.ok and res.kind == "triggers", res
        assert "altered" in res.message


@pytest.mark.postgres
@pytest.mark.parametrize("ledger_url", ["postgres"], indirect=True)
def test_replica_only_trigger_fails_verify(ledger_url, make_trial):
    """A trigger set to fire only on replicas is enabled but never fires here (SQLite has no
    trigger modes)."""
    with Ledger.init(ledger_url) as lg:
        _ledger_with_two_policies(lg, make_trial)
        with lg.engine.begin() as conn:
            conn.exec_driver_sql("ALTER TABLE trials ENABLE REPLICA TRIGGER trials_append_only")
        assert not _update_is_refused(lg)
        res = lg.verify()
        assert not res.ok and "trials_append_only is disabled" in res.message


@pytest.mark.postgres
@pytest.mark.parametrize("ledger_url", ["postgres"], indirect=True)
def test_triggers_bypassed_for_every_session_fail_verify(ledger_url, make_trial):
    """The definitions are intact but the database makes every session a replica, where no
    ordinary trigger fires: only the refused-UPDATE probe can see it."""
    with Ledger.init(ledger_url) as lg:
        _ledger_with_two_policies(lg, make_trial)
        with lg.engine.begin() as conn:
            db = conn.exec_driver_sql("SELECT current_database()").scalar()
            conn.exec_driver_sql(f"ALTER DATABASE {db} SET session_replication_role = replica")
        try:
            lg.engine.dispose()  # new sessions pick the setting up
            assert not _update_is_refused(lg)
            res = lg.verify()
            assert not res.ok and res.kind == "triggers" and "not refused" in res.message, res
        finally:
            with lg.engine.begin() as conn:
                conn.exec_driver_sql(f"ALTER DATABASE {db} RESET session_replication_role")
            lg.engine.dispose()
        assert lg.verify().ok


def test_refusal_probe(ledger_url, make_trial):
    from mpreg.ledger.verify import refusal_problems

    with Ledger.init(ledger_url) as lg:
        _ledger_with_two_policies(lg, make_trial)
        assert refusal_problems(lg) == []
        with lg.engine.begin() as conn:
            if lg.dialect == "sqlite":
                conn.exec_driver_sql("DROP TRIGGER checkpoints_no_delete")
            else:
                conn.exec_driver_sql("ALTER TABLE checkpoints DISABLE TRIGGER USER")
        found = refusal_problems(lg)
        # the DELETE reached the foreign key (trials name the checkpoint), not the guard
        assert any("DELETE on checkpoints" in p for p in found), found
        assert len(lg.checkpoints()) == 2  # the probe changed nothing


# --------------------------------------------------------- checkpoint and protocol identity
def _swap_sha256(lg: Ledger, behind) -> None:
    behind(lg, [
        f"UPDATE checkpoints SET sha256 = '{'0' * 64}' WHERE id = 1",
        f"UPDATE checkpoints SET sha256 = '{SHA_B}' WHERE id = 2",
        f"UPDATE checkpoints SET sha256 = '{SHA_C}' WHERE id = 1",
    ], "checkpoints")  # fmt: skip


def test_swapped_checkpoint_identity_fails_verify(ledger_url, make_trial, behind_the_triggers):
    with Ledger.init(ledger_url) as lg:
        _ledger_with_two_policies(lg, make_trial)
        quoted = lg.quoted_head()
        _swap_sha256(lg, behind_the_triggers)
        # the trials now read as run by the other policy ...
        assert {t["checkpoint_sha256"] for t in lg.trials() if t["seed"] < 3} == {SHA_C}
        res = lg.verify(expect=quoted)
        # ... and verify says so, though every trial's own hash still holds
        assert not res.ok and res.kind == "checkpoints" and "checkpoint 1" in res.message
        assert res.count == 6


def test_swapped_checkpoint_identity_fails_replicate_check(tmp_path, make_trial,
                                                           behind_the_triggers):  # fmt: skip
    from mpreg.analysis.conformance import check
    from mpreg.ledger.protocol import load_protocol, lock

    url = f"sqlite:///{tmp_path / 'l.db'}"
    with Ledger.init(url) as lg:
        lock(lg, load_protocol(data_path("protocols", "smoke.toml")))
        _swap_for_names(lg, make_trial)
        assert "chain" not in {d.kind for d in check(lg)}
        _swap_sha256(lg, behind_the_triggers)
        assert "chain" in {d.kind for d in check(lg)}
    res = CliRunner().invoke(app, ["ledger", "verify", "--ledger", url])
    assert res.exit_code == 1 and "checkpoint 1" in res.stderr


def _swap_for_names(lg: Ledger, make_trial) -> None:
    """Two policies of the protocol's first setting, a few trials each."""
    setting = lg.vocabulary().settings[0]
    condition = lg.vocabulary().conditions[0]
    lg.register_checkpoint(SHA_B, setting, training_seed=0)
    lg.register_checkpoint(SHA_C, setting, training_seed=1)
    for seed in range(4):
        lg.append_trial(make_trial(seed=seed, setting=setting, condition=condition,
                                   checkpoint=SHA_B if seed < 2 else SHA_C))  # fmt: skip


def _sha(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def test_rewritten_protocol_fails_verify(ledger_url, make_trial, behind_the_triggers):
    """Text and sha256 rewritten together (so the text still hashes to its sha256)."""
    text, forged = "locked protocol", "forged protocol"
    with Ledger.init(ledger_url) as lg:
        lg.lock_protocol(text, _sha(text), "t", "1", ["full"], ["seen"])
        lg.append_trial(make_trial())
        assert lg.verify().ok
        sql = f"UPDATE protocols SET text = '{forged}', sha256 = '{_sha(forged)}'"
        behind_the_triggers(lg, sql, "protocols")
        res = lg.verify()
        assert not res.ok and res.kind == "protocols" and "protocol 1" in res.message


def test_new_records_are_chained(ledger_url, make_trial):
    from mpreg.ledger.chain import GENESIS

    with Ledger.init(ledger_url) as lg:
        _ledger_with_two_policies(lg, make_trial)
        lg.lock_protocol("x", "d" * 64, "t", "1", ["full"], ["seen"])
        ck = lg.checkpoints()
        assert ck[0]["prev_hash"] == GENESIS and ck[1]["prev_hash"] == ck[0]["hash"]
        (p,) = lg.protocols()
        assert p["prev_hash"] == GENESIS and len(p["hash"]) == 64


# ------------------------------------------------------------------------------ migration
def test_migration_chains_existing_checkpoints_and_protocols(ledger_url, make_trial,
                                                             behind_the_triggers,
                                                             make_version):  # fmt: skip
    from mpreg.ledger.verify import refusal_problems

    with Ledger.init(ledger_url) as lg:
        lg.lock_protocol("x", "d" * 64, "t", "1", ["full"], ["seen"])
        _ledger_with_two_policies(lg, make_trial)
        trials = [(t["id"], t["prev_hash"], t["hash"]) for t in lg.trials()]
        quoted = lg.quoted_head()
        native = [(c["prev_hash"], c["hash"]) for c in lg.checkpoints()]
        native_p = [(p["prev_hash"], p["hash"]) for p in lg.protocols()]
        make_version(lg, 4)  # a version-4 ledger, as one exists today
    Ledger.upgrade(ledger_url)
    with Ledger.open(ledger_url) as lg:
        assert lg.meta()["schema_version"] == str(S.SCHEMA_VERSION) == "7"
        assert [(t["id"], t["prev_hash"], t["hash"]) for t in lg.trials()] == trials
        assert lg.quoted_head() == quoted  # what was quoted still verifies, unchanged
        assert [(c["prev_hash"], c["hash"]) for c in lg.checkpoints()] == native
        assert [(p["prev_hash"], p["hash"]) for p in lg.protocols()] == native_p
        assert lg.verify(expect=quoted).ok
        assert refusal_problems(lg) == []  # the guard lifted for the migration is back
        _swap_sha256(lg, behind_the_triggers)
        assert lg.verify().kind == "checkpoints"
