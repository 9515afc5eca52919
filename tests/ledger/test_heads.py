"""Every chain's head can be quoted and checked: ``Ledger.heads`` / ``head_lines``, ``mpreg
ledger head --all`` and ``--format json|csv``, and ``verify --expect`` with any chain's head
(a rewrite of a whole checkpoint or protocol chain, which recomputes every hash, is caught
only against a quoted head). And old SQLite ledgers whose rows were hashed over a -0.0 metric
that SQLite stored as 0.0 still verify, without a weaker check of anything else."""

from __future__ import annotations

import csv
import io
import json

import pytest
from sqlalchemy import select
from typer.testing import CliRunner

from mpreg.cli.main import app
from mpreg.ledger import schema as S
from mpreg.ledger.chain import GENESIS, record_hash, trial_hash
from mpreg.ledger.errors import LedgerError
from mpreg.ledger.store import Ledger
from mpreg.ledger.verify import CHAINS, parse_expected_heads

SHA_A, SHA_B, SHA_C = "a" * 64, "b" * 64, "c" * 64
runner = CliRunner()


def invoke(*args: str):
    return runner.invoke(app, list(args))


def _populated(lg: Ledger, make_trial) -> None:
    lg.register_checkpoint(SHA_A, "full", training_seed=0)
    lg.register_checkpoint(SHA_B, "full", training_seed=1)
    lg.lock_protocol("locked protocol", "d" * 64, "t", "1", ["full"], ["seen"])
    for seed in range(3):
        lg.append_trial(make_trial(seed=seed, checkpoint=SHA_A if seed < 2 else SHA_B))
    lg.correct(1, "exclude", "bumped", "alice")


# ------------------------------------------------------------------------- the heads
def test_each_head_changes_when_and_only_when_its_chain_grows(ledger_url, make_trial):
    with Ledger.init(ledger_url) as lg:
        heads = lg.heads()
        assert list(heads) == list(CHAINS) == ["trials", "corrections", "checkpoints", "protocols"]
        assert set(heads.values()) == {(0, GENESIS)}

        def step(action, changed: str | None) -> None:
            nonlocal heads
            action()
            now = lg.heads()
            assert {k for k in CHAINS if now[k] != heads[k]} == ({changed} if changed else set())
            if changed:
                assert now[changed][0] == heads[changed][0] + 1
            heads = now

        step(lambda: lg.register_checkpoint(SHA_A, "full", training_seed=0), "checkpoints")
        step(lambda: lg.register_checkpoint(SHA_A, "full", training_seed=0), None)  # a no-op
        step(lambda: lg.append_trial(make_trial(seed=1)), "trials")
        step(lambda: lg.append_trials([make_trial(seed=2)]), "trials")
        step(lambda: lg.correct(1, "exclude", "bumped", "alice"), "corrections")
        step(lambda: lg.correct(2, "relabel", "misread", "bob", new_success=False), "corrections")
        pid = None

        def lock() -> None:
            nonlocal pid
            pid = lg.lock_protocol("text", "d" * 64, "t", "1", ["full"], ["seen"])

        step(lock, "protocols")
        step(lambda: lg.add_slots(pid, [_slot(1)]), None)  # the schedule is not a chain
        step(lambda: lg.mark_started([1]), None)
        # a trial naming an unknown sha256 registers it as external: both chains grow
        before = lg.heads()
        lg.append_trial(make_trial(seed=3, checkpoint="e" * 64))
        after = lg.heads()
        assert {k for k in CHAINS if after[k] != before[k]} == {"trials", "checkpoints"}
        # the stored rows' hashes are the heads, and quoted_head is still the trials' line
        assert after["trials"] == (3, lg.trials()[-1]["hash"])
        assert after["checkpoints"] == (2, lg.checkpoints()[-1]["hash"])
        assert after["protocols"] == (1, lg.protocols()[-1]["hash"])
        assert after["corrections"] == (2, lg.corrections()[-1]["hash"])
        assert lg.quoted_head() == "{}:{}+{}:{}".format(*after["trials"], *after["corrections"])
        lines = lg.head_lines()
        assert lines[0] == lg.quoted_head()
        assert lines[1:] == [f"{k} {n}:{h}" for k, (n, h) in after.items()]
        assert lg.verify(expect=lines).ok


def _slot(position: int) -> dict:
    return {"position": position, "block": 0, "setting": "full", "condition": "seen",
            "replicate": 0, "training_run": 0, "blind_code": f"b{position}",
            "trial_seed": position}  # fmt: skip


def test_expected_heads_parse():
    h = "ab" * 32
    assert parse_expected_heads(None) == {}
    assert parse_expected_heads(f"3:{h}") == {"trials": (3, h)}
    assert parse_expected_heads(f"3:{h}+1:{h}") == {"trials": (3, h), "corrections": (1, h)}
    got = parse_expected_heads([f"3:{h}", f"trials 3:{h}", f"checkpoints=2:{h.upper()}", " ",
                                f"Protocols 0:{GENESIS}"])  # fmt: skip
    assert got == {"trials": (3, h), "checkpoints": (2, h), "protocols": (0, GENESIS)}
    for bad in ("abc", f"slots 1:{h}", f"checkpoints 1:{h[:-1]}", f"checkpoints -1:{h}",
                f"checkpoints 1:{h} extra", f"1:{h}+1:{h}+1:{h}"):  # fmt: skip
        with pytest.raises(LedgerError, match="COUNT:HASH"):
            parse_expected_heads(bad)
    with pytest.raises(LedgerError, match="two different trials heads"):
        parse_expected_heads([f"3:{h}", f"trials 4:{h}"])


def test_empty_chains_heads_verify(ledger_url):
    with Ledger.init(ledger_url) as lg:
        assert lg.verify(expect=lg.head_lines()).ok
        assert lg.verify(expect=f"0:{GENESIS}").ok  # an empty ledger's quoted head
        res = lg.verify(expect=f"protocols 0:{'1' * 64}")
        assert not res.ok and res.kind == "expect"
        assert res.message == "the empty protocols chain does not carry the expected head hash"


# ------------------------------------------------------- rewrites caught by a quoted head
def _rewrite_chain(lg: Ledger, table: str, behind_the_triggers, edit: dict) -> None:
    """Rewrite row 1 of ``table`` with ``edit`` and recompute every hash of the chain, as a
    forger with write access would: the chain then holds on its own."""
    rows = lg.checkpoints() if table == "checkpoints" else lg.protocols()
    sqls, prev = [], GENESIS
    for i, r in enumerate(rows):
        r = dict(r)
        if table == "checkpoints":  # checkpoints() decodes these; the chain hashes the text
            r["weights_json"] = (
                json.dumps(r.pop("weights"), sort_keys=True) if r["weights"] else None
            )
            r["config_json"] = json.dumps(r.pop("config"), sort_keys=True) if r["config"] else None
        if i == 0:
            r.update(edit)
        h = record_hash(table, prev, r)
        sets = ", ".join(f"{k} = '{v}'" for k, v in edit.items()) + ", " if i == 0 else ""
        sqls.append(f"UPDATE {table} SET {sets}prev_hash = '{prev}', hash = '{h}' "
                    f"WHERE id = {int(r['id'])}")  # fmt: skip
        prev = h
    behind_the_triggers(lg, sqls, table)


@pytest.mark.parametrize(
    ("table", "edit"),
    [("checkpoints", {"sha256": SHA_C}), ("protocols", {"text": "forged", "sha256": "f" * 64})],
)
def test_rewritten_chain_caught_only_by_its_quoted_head(
    ledger_url, make_trial, behind_the_triggers, table, edit
):
    with Ledger.init(ledger_url) as lg:
        _populated(lg, make_trial)
        if table == "protocols":
            lg.lock_protocol("amended", "e" * 64, "t", "2", ["full"], ["seen"], amends_id=1,
                             amendment_reason="typo")  # fmt: skip
        lines = lg.head_lines()
        quoted = lg.heads()[table]
        _rewrite_chain(lg, table, behind_the_triggers, edit)
        assert lg.verify().ok  # the rewritten chain holds on its own ...
        assert lg.verify(expect=lines[0]).ok  # ... and against the trials' quoted head
        for expect in (lines, f"{table} {quoted[0]}:{quoted[1]}"):
            res = lg.verify(expect=expect)  # ... but not against its own
            assert not res.ok and res.kind == "expect", res
            assert res.message == f"{table[:-1]} 2 does not carry the expected head hash"
    res = invoke("ledger", "verify", "--expect", f"{table}={quoted[0]}:{quoted[1]}",
                 "--ledger", ledger_url)  # fmt: skip
    assert res.exit_code == 1 and res.stderr.count("\n") == 1
    assert f"{table[:-1]} 2 does not carry the expected head hash" in res.stderr


def test_quoted_heads_are_prefixes(ledger_url, make_trial, behind_the_triggers):
    with Ledger.init(ledger_url) as lg:
        _populated(lg, make_trial)
        lines = lg.head_lines()
        lg.register_checkpoint(SHA_C, "full", training_seed=2)  # every chain grows
        lg.lock_protocol("next", "e" * 64, "t", "2", ["full"], ["seen"], amends_id=1,
                         amendment_reason="r")  # fmt: skip
        lg.append_trial(make_trial(seed=9, checkpoint=SHA_B))
        lg.correct(2, "exclude", "later", "bob")
        assert lg.verify(expect=lines).ok  # a grown ledger still carries what was quoted
        n, h = lg.heads()["checkpoints"]
        behind_the_triggers(lg, f"DELETE FROM checkpoints WHERE id = {n}", "checkpoints")
        res = lg.verify(expect=f"checkpoints {n}:{h}")
        assert not res.ok and res.kind == "expect"
        assert res.message == f"ledger has {n - 1} checkpoints, expected at least {n}: truncated"


# ------------------------------------------------------------------------------ the CLI
def test_head_all_and_formats(ledger_url, make_trial):
    with Ledger.init(ledger_url) as lg:
        _populated(lg, make_trial)
        quoted, heads, lines = lg.quoted_head(), lg.heads(), lg.head_lines()
    res = invoke("ledger", "head", "--ledger", ledger_url)
    assert res.exit_code == 0 and res.stdout == quoted + "\n"  # exactly as before
    res = invoke("ledger", "head", "--all", "--ledger", ledger_url)
    assert res.exit_code == 0 and res.stdout.splitlines() == lines
    assert res.stdout.splitlines()[0] == quoted
    assert [ln.split()[0] for ln in lines[1:]] == list(CHAINS)
    res = invoke("ledger", "head", "--format", "json", "--ledger", ledger_url)
    doc = json.loads(res.stdout)
    assert doc == {"quoted": quoted,
                   **{k: {"count": n, "hash": h} for k, (n, h) in heads.items()}}  # fmt: skip
    res = invoke("ledger", "head", "-f", "csv", "--all", "--ledger", ledger_url)
    rows = list(csv.DictReader(io.StringIO(res.stdout)))
    assert [(r["chain"], int(r["count"]), r["hash"]) for r in rows] == [
        (k, n, h) for k, (n, h) in heads.items()
    ]


def test_verify_expect_options(tmp_path, ledger_url, make_trial):
    with Ledger.init(ledger_url) as lg:
        _populated(lg, make_trial)
        lines, heads = lg.head_lines(), lg.heads()
    args = [a for ln in lines for a in ("--expect", ln)]
    res = invoke("ledger", "verify", *args, "--ledger", ledger_url)
    assert res.exit_code == 0 and res.stdout == f"ok {lines[0]}\n"
    heads_file = tmp_path / "heads.txt"
    heads_file.write_text(invoke("ledger", "head", "--all", "--ledger", ledger_url).stdout)
    res = invoke("ledger", "verify", "--expect-file", str(heads_file), "--ledger", ledger_url)
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["ledger", "verify", "--expect-file", "-", "--ledger", ledger_url],
                        input="\n".join(lines) + "\n")  # fmt: skip
    assert res.exit_code == 0, res.output
    n, _ = heads["protocols"]
    res = invoke("ledger", "verify", "--expect", f"protocols {n + 1}:{'0' * 64}",
                 "--ledger", ledger_url)  # fmt: skip
    assert res.exit_code == 1 and res.stderr.count("\n") == 1
    assert f"ledger has {n} protocols, expected at least {n + 1}: truncated" in res.stderr
    for bad in (["--expect", "slots 1:2"], ["--expect", f"1:{'0' * 64}", "--expect",
                                             f"trials 2:{'0' * 64}"]):  # fmt: skip
        res = invoke("ledger", "verify", *bad, "--ledger", ledger_url)
        assert res.exit_code == 2 and res.stderr.count("\n") == 1, res.output


# ------------------------------------------------------------------ -0.0 in old ledgers
def _as_old_code_wrote(lg: Ledger, behind_the_triggers, metrics: dict[str, float]) -> None:
    """Make trial 1 what mpreg before -0.0 was normalised wrote: hashed over the -0.0 it was
    given, stored as whatever the backend keeps (SQLite: 0.0); later links re-chained."""
    with lg.engine.connect() as conn:
        rows = [dict(r._mapping) for r in conn.execute(select(S.trials).order_by(S.trials.c.id))]
    sqls, prev = [], GENESIS
    for r in rows:
        raw = dict(r)
        if r["id"] == 1:
            raw.update(metrics)
        h = trial_hash(prev, raw)
        sets = "".join(f"{k} = CAST('{v!r}' AS DOUBLE PRECISION), " for k, v in metrics.items())
        sets = sets if r["id"] == 1 else ""
        sqls.append(f"UPDATE trials SET {sets}prev_hash = '{prev}', hash = '{h}' "
                    f"WHERE id = {int(r['id'])}")  # fmt: skip
        prev = h
    behind_the_triggers(lg, sqls, "trials")


def test_old_ledger_with_negative_zero_metric_verifies(ledger_url, make_trial,
                                                       behind_the_triggers):  # fmt: skip
    with Ledger.init(ledger_url) as lg:
        for seed in range(3):
            lg.append_trial(make_trial(seed=seed, log_dimensionless_jerk=0.0, sc_exponent=0.0))
        _as_old_code_wrote(lg, behind_the_triggers, {"log_dimensionless_jerk": -0.0})
        with lg.engine.connect() as conn:
            stored = dict(conn.execute(select(S.trials).where(S.trials.c.id == 1)).one()._mapping)
        recomputed = trial_hash(GENESIS, stored)
        if lg.dialect == "sqlite":  # what made verify fail: SQLite kept no sign
            assert str(stored["log_dimensionless_jerk"]) == "0.0" and recomputed != stored["hash"]
        quoted = lg.quoted_head()
        res = lg.verify(expect=quoted)
        assert res.ok, res
        assert res.signed_zero_trials == ((1,) if lg.dialect == "sqlite" else ())
        assert lg.quoted_head() == quoted  # no head changes
    res = invoke("ledger", "verify", "--expect", quoted, "--ledger", ledger_url)
    assert res.exit_code == 0 and res.stdout == f"ok {quoted}\n"
    if ledger_url.startswith("sqlite"):
        assert "1 trial(s) (first: 1) hold only with a zero metric read as -0.0" in res.stderr


@pytest.mark.parametrize(
    "forgery",
    ["seed = 99", "log_dimensionless_jerk = 0.5", "sc_exponent = -1e-300", "success = NOT success"],
)
def test_signed_zero_leniency_hides_no_edit(ledger_url, make_trial, behind_the_triggers,
                                            forgery):  # fmt: skip
    with Ledger.init(ledger_url) as lg:
        for seed in range(2):
            lg.append_trial(make_trial(seed=seed, log_dimensionless_jerk=0.0, sc_exponent=0.0))
        _as_old_code_wrote(lg, behind_the_triggers, {"log_dimensionless_jerk": -0.0})
        assert lg.verify().ok
        behind_the_triggers(lg, f"UPDATE trials SET {forgery} WHERE id = 1", "trials")
        res = lg.verify()
        assert not res.ok and res.kind == "trials" and res.first_bad_id == 1
        assert res.message == "trial 1: content does not match its hash"


def test_rows_without_negative_zero_hash_as_before(ledger_url, make_trial):
    """Nothing about hashing changed: a row's hash is what ``trial_hash`` gave before (the
    pinned hash in test_records), and no valid trial is reported as a signed-zero one."""
    with Ledger.init(ledger_url) as lg:
        lg.append_trial(make_trial(log_dimensionless_jerk=-0.0, sc_exponent=0.0))
        (t,) = lg.trials()
        assert str(t["log_dimensionless_jerk"]) == "0.0"  # new rows are written as 0.0
        res = lg.verify()
        assert res.ok and res.signed_zero_trials == ()
