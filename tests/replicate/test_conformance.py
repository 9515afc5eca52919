"""`replicate check`: a conforming ledger passes; each deviation alone is detected."""

from __future__ import annotations

import hashlib
import json

import pytest
from replicate_synth import DEMOS, protocol_text

from mpreg.analysis.conformance import VIOLATION, WARNING, is_placeholder_reason


def _bad_ckpt(study, setting, run, **changes):
    """Register one extra checkpoint for (setting, run) with changed metadata."""
    p = study.protocol
    w = dict(p.setting(setting).weights)
    w.update(changes.pop("weights", {}))
    kw = {"training_seed": p.training_seed(run), "demos_sha256": DEMOS, "weights": w,
          "config": {"preset": "smoke", "policy": {"obs_mode": "image"}}}  # fmt: skip
    kw.update(changes)
    sha = hashlib.sha256(json.dumps([setting, run, kw], default=str).encode()).hexdigest()
    study.ledger.register_checkpoint(sha, setting, **kw)
    return sha


def test_conforming_ledger_passes(study):
    study.append(study.records())
    assert study.check() == []
    assert study.ledger.count() == 80


def test_empty_schedule_is_all_missing(study):
    devs = study.check()
    assert {d.kind for d in devs} == {"missing_trials"}
    assert len(devs) == 20 and all(d.severity == VIOLATION for d in devs)


def test_missing_trial(study):
    study.append(study.records()[:-1])
    devs = study.check()
    assert [d.kind for d in devs] == ["missing_trials"]
    assert "1 missing" in devs[0].message


def test_extra_trial_outside_schedule(study):
    recs = study.records()
    extra = dict(recs[0], slot_id=None, seed=1)
    ids = study.append(recs + [extra])
    kinds = study.kinds(VIOLATION)
    assert {"extra_trials", "outside_schedule"} <= kinds
    dev = next(d for d in study.check() if d.kind == "outside_schedule")
    assert dev.trials == (ids[-1]["id"],)


def test_trial_without_protocol_is_unattached_warning(study):
    recs = study.records()
    stray = dict(recs[0], slot_id=None, protocol_id=None, seed=1)
    study.append(recs + [stray])
    assert study.kinds() == {"unattached"}
    assert study.kinds(VIOLATION) == set()


def test_out_of_order_across_blocks(study):
    recs = study.records()
    recs[0], recs[10] = recs[10], recs[0]  # slot 10 is two blocks later than slot 0
    study.append(recs)
    devs = [d for d in study.check() if d.kind == "out_of_order"]
    assert devs and devs[0].severity == VIOLATION


def test_out_of_order_within_block_is_warning(study):
    recs = study.records()
    recs[0], recs[1] = recs[1], recs[0]  # same block
    study.append(recs)
    devs = study.check()
    assert [(d.kind, d.severity) for d in devs] == [("out_of_order", WARNING)]


def test_trial_before_lock(study):
    recs = study.records()
    recs[3] = dict(recs[3], started_at="2020-01-01T00:00:00Z", ended_at="2020-01-01T00:01:00Z")
    ids = study.append(recs)
    devs = [d for d in study.check() if d.kind == "pre_lock"]
    assert devs[0].severity == VIOLATION and devs[0].trials == (ids[3]["id"],)


def test_data_recorded_before_lock_is_reported(make_study, tmp_path):
    from mpreg.analysis.conformance import check
    from mpreg.ledger.protocol import load_protocol, lock
    from mpreg.ledger.schedule import store_schedule
    from mpreg.ledger.store import Ledger

    lg = Ledger.init(f"sqlite:///{tmp_path / 'pre.db'}")
    lg.append_trial({"setting": "full", "condition": "seen", "seed": 1, "success": True,
                     "checkpoint": "b" * 64})  # fmt: skip
    p = load_protocol(protocol_text())
    lp = lock(lg, p)
    store_schedule(lg, lp.id, p)
    devs = [d for d in check(lg) if d.kind == "pre_lock"]
    lg.close()
    assert devs and devs[0].severity == WARNING and devs[0].trials == (1,)


def test_checkpoint_weights_differ(study):
    recs = study.records()
    bad = _bad_ckpt(study, "jerk_only", 0, weights={"jerk": 0.02})
    i = next(i for i, r in enumerate(study.slots)
             if r["setting"] == "jerk_only" and r["training_run"] == 0)  # fmt: skip
    recs[i] = dict(recs[i], checkpoint=bad)
    study.append(recs)
    assert study.kinds() == {"checkpoint_weights"}
    assert "jerk=0.02" in next(d.message for d in study.check())


def test_checkpoint_without_weights(study):
    recs = study.records()
    i = next(i for i, r in enumerate(study.slots) if r["training_run"] == 1)
    s = study.slots[i]["setting"]
    bad = _bad_ckpt(study, s, 1, weights={})
    study.ledger.register_checkpoint("c" * 64, s, training_seed=12, demos_sha256=DEMOS,
                                     config={"preset": "smoke"})  # fmt: skip
    recs[i] = dict(recs[i], checkpoint="c" * 64)
    assert bad
    study.append(recs)
    assert study.kinds() == {"checkpoint_weights"}


def test_checkpoint_demos_differ(study):
    recs = study.records()
    s = study.slots[5]
    bad = _bad_ckpt(study, s["setting"], s["training_run"], demos_sha256="e" * 64)
    recs[5] = dict(recs[5], checkpoint=bad)
    study.append(recs)
    assert study.kinds() == {"checkpoint_demos"}


def test_checkpoint_config_differs(study):
    recs = study.records()
    s = study.slots[5]
    bad = _bad_ckpt(study, s["setting"], s["training_run"],
                    config={"preset": "cpu", "reg": {"curvature_floor": 0.01}})  # fmt: skip
    recs[5] = dict(recs[5], checkpoint=bad)
    study.append(recs)
    assert study.kinds() == {"checkpoint_config"}


def test_checkpoint_of_another_setting(study):
    recs = study.records()
    i = next(i for i, r in enumerate(study.slots) if r["setting"] == "jerk_only")
    run = study.slots[i]["training_run"]
    recs[i] = dict(recs[i], setting="full", checkpoint=study.ckpt[("full", run)])
    study.append(recs)
    kinds = study.kinds(VIOLATION)
    assert "checkpoint_setting" in kinds
    assert {"missing_trials", "extra_trials"} <= kinds  # the cell counts follow


def test_fewer_training_runs(study):
    recs = study.records()
    for i, s in enumerate(study.slots):
        if s["setting"] == "neither":
            recs[i] = dict(recs[i], checkpoint=study.ckpt[("neither", 0)])
    study.append(recs)
    devs = {d.kind: d for d in study.check()}
    assert "training_runs" in devs
    assert "neither: 1 independent training run" in devs["training_runs"].message
    assert len(devs["training_runs"].trials) == 16


def test_two_checkpoints_same_seed_are_one_run(study):
    recs = study.records()
    twin = _bad_ckpt(study, "neither", 0, path="twin")  # another checkpoint, same seed 11
    for i, s in enumerate(study.slots):
        if s["setting"] == "neither" and s["training_run"] == 1:
            recs[i] = dict(recs[i], checkpoint=twin)
    study.append(recs)
    assert "training_runs" in study.kinds()


def test_criteria_differ(study):
    recs = study.records()
    rp = study.protocol.run_params(recs[7]["condition"])
    rp["criteria"]["task_budget_s"] = 30.0
    recs[7] = dict(recs[7], run_params=rp)
    study.append(recs)
    devs = study.check()
    assert [d.kind for d in devs] == ["criteria"]
    assert "task_budget_s = 30.0" in devs[0].message and len(devs[0].trials) == 1


def test_criteria_not_recorded(study):
    recs = study.records()
    recs[2] = dict(recs[2], run_params=None)
    study.append(recs)
    assert study.kinds() == {"criteria"}


def test_condition_magnitudes_differ(make_study):
    st = make_study(protocol_text(**{"conditions.pose.magnitudes": {"offset_max_m": 0.05}}))
    recs = st.records()
    i = next(i for i, s in enumerate(st.slots) if s["condition"] == "pose")
    rp = st.protocol.run_params("pose")
    rp["condition"]["magnitudes"]["offset_max_m"] = 0.08
    recs[i] = dict(recs[i], run_params=rp)
    st.append(recs)
    assert st.kinds() == {"condition_magnitudes"}


def test_wrong_trial_seed(study):
    recs = study.records()
    recs[4] = dict(recs[4], seed=recs[4]["seed"] + 1)
    study.append(recs)
    assert study.kinds() == {"slot_mismatch"}


def test_correction_placeholder_reason(study):
    ids = study.append(study.records())
    study.ledger.correct(ids[0]["id"], "relabel", "n/a", "alice", new_success=False)
    assert "correction_reason" in study.kinds(VIOLATION)
    assert is_placeholder_reason("  ") and is_placeholder_reason("TBD")
    assert not is_placeholder_reason("hardware_fault: gripper cable came loose")


def test_correction_without_reason_behind_triggers(study):
    ids = study.append(study.records())
    study.ledger.correct(ids[0]["id"], "exclude", "hardware_fault: sensor dropout", "alice")
    assert study.kinds(VIOLATION) == set()
    study.sql("UPDATE corrections SET reason = '   ' WHERE id = 1")
    # caught twice: the reason rule, and the corrections' hash chain
    assert study.kinds(VIOLATION) == {"correction_reason", "chain"}
    (chain,) = [d for d in study.check() if d.kind == "chain"]
    assert "correction 1: content" in chain.message


def test_unlisted_exclusion_reason_and_relabel_are_warnings(study):
    ids = study.append(study.records())
    study.ledger.correct(ids[0]["id"], "exclude", "looked odd to the operator", "bob")
    study.ledger.correct(ids[1]["id"], "relabel", "video shows plug not seated", "bob",
                         new_success=False)  # fmt: skip
    devs = study.check()
    assert {(d.kind, d.severity) for d in devs} == {("exclusion", WARNING), ("relabel", WARNING)}


def test_broken_hash_chain(study):
    study.append(study.records())
    study.sql("UPDATE trials SET success = 1 - success WHERE id = 3")
    devs = study.check()
    assert [d.kind for d in devs] == ["chain"] and devs[0].trials == (3,)


def test_protocol_edited_after_lock(study):
    study.append(study.records())
    study.sql("UPDATE protocols SET text = replace(text, 'task_budget_s = 25.0', "
              "'task_budget_s = 40.0') WHERE id = 1")  # fmt: skip
    devs = study.check()
    assert "protocol_tampered" in {d.kind for d in devs}
    assert any("no longer hashes" in d.message for d in devs)


def test_protocol_and_hash_rewritten_together(study):
    """Rewriting text and sha256 consistently still leaves the text non-canonical or the
    criteria different from what the trials recorded."""
    study.append(study.records())
    row = study.ledger.protocols()[0]
    text = row["text"].replace("task_budget_s = 25.0", "task_budget_s = 40.0")
    sha = hashlib.sha256(text.encode()).hexdigest()
    study.sql(f"UPDATE protocols SET text = '{text}', sha256 = '{sha}' WHERE id = 1")
    assert "criteria" in study.kinds(VIOLATION)


def test_inert_lighting_under_state_observations_is_a_warning(make_study):
    st = make_study(protocol_text(**{"design.observation": "state"}))
    st.append(st.records())
    devs = st.check()
    assert [(d.kind, d.severity) for d in devs] == [("inert_condition", WARNING)]
    assert len(devs[0].trials) == 20  # the lighting trials


def test_lighting_run_with_state_policy_under_image_protocol(study):
    recs = study.records()
    for i, s in enumerate(study.slots):
        if s["condition"] == "lighting":
            rp = study.protocol.run_params("lighting")
            rp["observation"] = "state"
            recs[i] = dict(recs[i], run_params=rp)
    study.append(recs)
    devs = [d for d in study.check() if d.kind == "inert_condition"]
    assert devs and devs[0].severity == VIOLATION and len(devs[0].trials) == 20


def test_interrupted_trial_under_rerun_rule(study):
    recs = study.records()
    recs[6] = dict(recs[6], success=False, aborted=True, abort_reason="interrupted")
    study.append(recs)
    assert study.kinds() == {"interruption"}


def test_interrupted_trial_under_record_rule(make_study):
    st = make_study(protocol_text(**{"interruption.rule": "record"}))
    recs = st.records()
    recs[6] = dict(recs[6], success=False, aborted=True, abort_reason="interrupted")
    st.append(recs)
    assert st.check() == []


def test_no_schedule(make_study):
    st = make_study(schedule=False)
    assert "no_schedule" in st.kinds(VIOLATION)


def test_schedule_altered_behind_triggers(study):
    study.sql("UPDATE slots SET trial_seed = trial_seed + 1 WHERE position = 0")
    assert "schedule_mismatch" in study.kinds(VIOLATION)


def test_amendment_before_data_is_warning_after_is_violation(study):
    from mpreg.analysis.conformance import check
    from mpreg.ledger.protocol import load_protocol, lock

    amended = load_protocol(protocol_text(**{"criteria.success.dwell_s": 1.0}))
    lp2 = lock(study.ledger, amended, amends_id=1, reason="dwell time too short for the sim")
    devs = check(study.ledger)
    amend = [d for d in devs if d.kind == "amendment"]
    assert amend and amend[0].severity == WARNING and "dwell time" in amend[0].message
    assert lp2.id == 2

    # an amendment after trials were run under the first version is a violation
    study.append(study.records())  # attached to protocol 1
    lock(study.ledger, load_protocol(protocol_text(**{"criteria.success.dwell_s": 2.0})),
         amends_id=2, reason="changed again")  # fmt: skip
    devs = check(study.ledger)
    sev = {d.severity for d in devs if d.kind == "amendment"}
    assert VIOLATION in sev
    assert "superseded" in {d.kind for d in devs}


def test_interruptions_from_slot_starts(study, make_study):
    recs = study.records()
    first = study.slots[0]["id"]
    study.ledger.mark_started([first])  # killed ...
    study.ledger.mark_started([first])  # ... and rerun
    study.append(recs)
    devs = [d for d in study.check() if d.kind == "interruption"]
    assert [(d.severity, len(d.trials)) for d in devs] == [(WARNING, 1)]

    st = make_study(protocol_text(**{"interruption.rule": "record"}))
    recs = st.records()
    st.ledger.mark_started([st.slots[-1]["id"]])  # interrupted, never recorded
    st.append(recs[:-1])
    devs = [d for d in st.check() if d.kind == "interruption"]
    assert devs and devs[0].severity == VIOLATION and "never logged" in devs[0].message


def _append_as_older_mpreg(study, records: list[dict]) -> list[dict]:
    """Append trials through the raw SQLite connection the way ``Ledger.append_trials`` wrote
    them before e0d85e6 (which added the rehearsal-slot refusal and nothing else to it): each
    record validated by ``validate_trial`` against the protocol's names, its checkpoint's id
    looked up, chained on the head by ``trial_hash`` over ``HASHED_COLUMNS``, inserted in one
    ``BEGIN IMMEDIATE`` transaction. Returns each trial's id and hash, as ``append_trials``."""
    import sqlite3

    from mpreg.ledger import schema as S
    from mpreg.ledger.chain import GENESIS, trial_hash
    from mpreg.ledger.clock import utcnow
    from mpreg.ledger.records import Vocabulary, validate_trial
    from mpreg.ledger.version import software_version

    con = sqlite3.connect(study.path, isolation_level=None)
    try:
        con.execute("PRAGMA foreign_keys = ON")
        con.execute("BEGIN IMMEDIATE")
        settings, conditions = con.execute(
            "SELECT settings_json, conditions_json FROM protocols ORDER BY id DESC LIMIT 1"
        ).fetchone()
        vocab = Vocabulary(tuple(json.loads(settings)), tuple(json.loads(conditions)))
        head = con.execute("SELECT id, hash FROM trials ORDER BY id DESC LIMIT 1").fetchone()
        next_id, prev = (head[0] + 1, head[1]) if head else (1, GENESIS)
        columns = (*S.HASHED_COLUMNS, "prev_hash", "hash")
        sql = f"INSERT INTO trials ({', '.join(columns)}) VALUES ({', '.join('?' * len(columns))})"
        now, added = utcnow(), []
        for r in records:
            rec = validate_trial(r, vocab, software_version())
            (rec["checkpoint_id"],) = con.execute(
                "SELECT id FROM checkpoints WHERE sha256 = ? AND setting = ?",
                (rec.pop("_checkpoint_ref"), rec["setting"]),
            ).fetchone()
            rec["id"], rec["recorded_at"] = next_id, now
            values = tuple(rec[c] for c in S.HASHED_COLUMNS)
            h = trial_hash(prev, values)
            con.execute(sql, (*values, prev, h))
            added.append({"id": next_id, "hash": h, "slot_id": rec["slot_id"]})
            next_id, prev = next_id + 1, h
        con.execute("COMMIT")
    finally:
        con.close()
    return added


def test_slots_held_by_rehearsal_trials_are_not_interrupted_trials(make_study):
    """A slot a rehearsal claimed, started and logged is reported as a rehearsal, not as a trial
    of the study that was interrupted; a start with no trial at all still is one. Since e0d85e6
    the ledger refuses a rehearsal trial in a study slot (asserted here), so the legacy ledger
    ``check`` must still judge (``mpreg run --robot sim`` logged such trials before) is built
    by writing its rehearsal rows through the raw SQLite connection as the older mpreg's
    ``append_trials`` wrote them (``_append_as_older_mpreg``), the hash chain intact: the
    study's later trials chain on them through today's API and ``verify`` passes."""
    from mpreg.analysis.conformance import check
    from mpreg.ledger.claims import Claimant
    from mpreg.ledger.records import InvalidRecordError

    st = make_study(protocol_text(**{"interruption.rule": "record"}))
    recs = st.records()
    for s in st.slots:  # each runner claims (and marks started) its slot before the rollout
        assert st.ledger.claim_slot(s["id"], Claimant.current())
    st.ledger.mark_started([st.slots[1]["id"]])  # a rehearsal killed, then rehearsed again
    legacy = [dict(r, runner="rehearsal") for r in recs[:2]]
    with pytest.raises(InvalidRecordError, match="rehearsal trial cannot take a study slot"):
        st.ledger.append_trials(legacy)  # today's API refuses to make such a ledger
    assert st.ledger.count() == 0
    rehearsed = _append_as_older_mpreg(st, legacy)
    st.append(recs[2:-1])  # the last slot's study trial was killed: never logged
    assert st.ledger.verify().ok  # the legacy rows are chained like any other
    assert [t["runner"] for t in st.ledger.trials()[:2]] == ["rehearsal", "rehearsal"]
    devs = check(st.ledger)
    interrupted = [d for d in devs if d.kind == "interruption"]
    last = st.slots[-1]["position"]
    assert [(d.severity, d.message) for d in interrupted] == [
        (
            VIOLATION,
            f"1 slot(s) started but never logged (interrupted; positions {last}): the rule "
            "`record` requires logging them",
        )
    ]
    (rehearsal,) = [d for d in devs if d.kind == "rehearsal"]
    assert rehearsal.severity == VIOLATION
    assert rehearsal.trials == tuple(sorted(t["id"] for t in rehearsed))
