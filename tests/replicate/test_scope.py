"""What is analysed is defined once: `report` and `replicate verdict` count the same trials,
and every output says what it left out and why."""

from __future__ import annotations

import hashlib
import json

import pytest
from typer.testing import CliRunner

from mpreg.analysis import counts as C
from mpreg.analysis import report as R
from mpreg.analysis.scope import ANALYSED, REASONS, scope_of_trials, trial_scope
from mpreg.analysis.verdict import verdict
from mpreg.cli.main import app
from mpreg.ledger.errors import MpregError

COUNTS = {"full": 14, "jerk_only": 15, "curvature_only": 12, "neither": 10, "generic": 11}


def _free_trial(study, **changes):
    """A trial of a declared cell logged without the protocol's id or a slot."""
    rec = study.records(COUNTS)[0]
    rec = {**rec, "protocol_id": None, "slot_id": None, "success": True, **changes}
    return study.ledger.append_trial(rec)


def _totals(rows):
    return {r["setting"]: (r["successes"], r["trials"]) for r in rows}


def _report(url, all_trials=False):
    ds = C.from_ledger(url, all_trials=all_trials)
    try:
        return R.build(ds)
    finally:
        ds.ledger.close()


def test_report_and_verdict_agree_when_a_trial_is_outside_the_schedule(study):
    study.append(study.records(COUNTS))
    _free_trial(study)  # the case: one trial outside the schedule
    v = verdict(study.ledger, allow_deviations=True)
    doc = _report(study.url)
    assert _totals(doc["settings"]) == _totals(v["settings"])
    assert sum(r["trials"] for r in doc["settings"]) == len(study.slots)
    for out in (doc["scope"], v["scope"]):
        assert out["trials"] == "protocol" and out["protocol"]["id"] == study.pid
        assert (out["recorded"], out["analysed"]) == (len(study.slots) + 1, len(study.slots))
        assert out["left_out"] == [
            {"reason": "unattached", "trials": 1, "why": REASONS["unattached"]}
        ]
    assert any("Left out: 1 trial(s)" in n for n in v["notes"])

    every = _report(study.url, all_trials=True)
    assert every["scope"]["trials"] == "all" and every["scope"]["left_out"] == []
    assert sum(r["trials"] for r in every["settings"]) == len(study.slots) + 1
    assert _totals(every["settings"])["full"][1] == _totals(doc["settings"])["full"][1] + 1


def test_every_reason_is_sorted_once_and_counted(study):
    ids = [r["id"] for r in study.append(study.records(COUNTS))]
    early = _free_trial(study)["id"]
    late = _free_trial(study)["id"]
    rehearsal = _free_trial(study, runner="rehearsal", protocol_id=study.pid)["id"]
    # behind the triggers: an attached trial in a cell the protocol does not declare, and a
    # free trial recorded before the lock
    study.sql(
        f"UPDATE trials SET condition = 'moon' WHERE id = {ids[0]}",
        f"UPDATE trials SET recorded_at = '2000-01-01T00:00:00.000000Z' WHERE id = {early}",
    )
    scope = trial_scope(study.ledger)
    labels = scope_of_trials(study.ledger, scope)
    assert labels[ids[0]] == "undeclared_cell" and labels[ids[1]] == ANALYSED
    assert (labels[early], labels[late], labels[rehearsal]) == (
        "before_lock",
        "unattached",
        "rehearsal",
    )
    expected = {"undeclared_cell": 1, "before_lock": 1, "unattached": 1, "rehearsal": 1}
    assert scope.left_out == expected
    assert scope.analysed == len(ids) - 1 == sum(s == ANALYSED for s in labels.values())
    v = verdict(study.ledger, allow_deviations=True)
    assert sum(s["trials"] for s in v["settings"]) == scope.analysed
    doc = _report(study.url)
    assert sum(r["trials"] for r in doc["settings"]) == scope.analysed
    assert [r["reason"] for r in doc["scope"]["left_out"]] == [k for k in REASONS if k in expected]


def test_an_amendment_leaves_the_earlier_versions_trials_out(study):
    from replicate_synth import protocol_text

    from mpreg.ledger.protocol import load_protocol, lock
    from mpreg.ledger.schedule import store_schedule

    study.append(study.records(COUNTS))
    amended = load_protocol(protocol_text(**{"identity.version": "0.1.1"}))
    lp = lock(study.ledger, amended, amends_id=study.pid, reason="typo in the title")
    store_schedule(study.ledger, lp.id, amended)
    scope = trial_scope(study.ledger)
    assert scope.protocol["id"] == lp.id and scope.analysed == 0
    assert scope.left_out == {"other_protocol": len(study.slots)}
    assert trial_scope(study.ledger, study.pid).analysed == len(study.slots)
    with pytest.raises(MpregError, match="none of its .* trials belongs to locked protocol"):
        C.from_ledger(study.url)


def test_corrections_of_left_out_trials_are_not_counted(study):
    study.append(study.records(COUNTS))
    free = _free_trial(study)["id"]
    study.ledger.correct(free, "exclude", "hardware_fault: not in the study anyway", "op")
    doc = _report(study.url)
    assert doc["corrections"]["excluded"] == 0 and doc["corrections"]["listed"] == []
    assert doc["corrections"]["recorded"] == len(study.slots)
    every = _report(study.url, all_trials=True)
    assert every["corrections"]["excluded"] == 1 and len(every["corrections"]["listed"]) == 1


def test_an_excluded_trial_is_not_counted_as_analysed(study):
    """Issue 22 (5d): a trial in scope that an exclude correction removes is counted apart,
    so the scope's analysed count is the sum of the settings' trials (report and verdict)."""
    ids = [r["id"] for r in study.append(study.records(COUNTS))]
    _free_trial(study)  # left out (unattached): recorded, never analysed
    study.ledger.correct(ids[0], "exclude", "hardware_fault: gripper slipped", "op")
    doc = _report(study.url)
    v = verdict(study.ledger, allow_deviations=True)
    for out, rows in ((doc["scope"], doc["settings"]), (v["scope"], v["settings"])):
        assert out["analysed"] == len(ids) - 1 == sum(r["trials"] for r in rows)
        assert out["excluded_by_correction"] == 1
        left = sum(r["trials"] for r in out["left_out"])
        assert out["recorded"] == out["analysed"] + out["excluded_by_correction"] + left
    assert doc["scope"] == v["scope"]
    assert doc["corrections"]["excluded"] == 1
    md = R.markdown(doc)
    assert f"the {len(ids) - 1} trials of locked protocol {study.pid}" in md
    assert "Excluded by correction: 1 trial(s) in scope" in md
    assert "none left out" not in md
    every = _report(study.url, all_trials=True)
    assert every["scope"]["excluded_by_correction"] == 1
    assert every["scope"]["analysed"] == len(ids) == sum(r["trials"] for r in every["settings"])
    assert "except exclusions by correction" in R.markdown(every)


def test_motion_metrics_follow_the_scope(study):
    recs = study.records(COUNTS)
    for r in recs:
        r["executed_jerk_rms"] = 1.0
    study.append(recs)
    _free_trial(study, executed_jerk_rms=99.0)
    doc = _report(study.url)
    rows = [r for r in doc["motion"]["per_setting"] if r["metric"] == "executed_jerk_rms"]
    assert sum(r["n"] for r in rows) == len(study.slots) and max(r["median"] for r in rows) == 1
    every = _report(study.url, all_trials=True)
    rows = [r for r in every["motion"]["per_setting"] if r["metric"] == "executed_jerk_rms"]
    assert sum(r["n"] for r in rows) == len(study.slots) + 1


def test_a_ledger_without_protocol_analyses_every_trial(tmp_path, make_trial):
    from mpreg.ledger.store import Ledger

    url = f"sqlite:///{tmp_path / 'free.db'}"
    with Ledger.init(url) as lg:
        lg.append_trials([make_trial(seed=i) for i in range(3)])
    doc = _report(url)
    assert doc["scope"] == {
        "trials": "all",
        "protocol": None,
        "recorded": 3,
        "analysed": 3,
        "excluded_by_correction": 0,
        "left_out": [],
    }
    assert "Analysed: every trial in the ledger (3)." in R.markdown(doc)


@pytest.mark.slow
def test_cli_report_says_what_it_left_out(study, tmp_path):
    study.append(study.records(COUNTS))
    _free_trial(study)
    runner = CliRunner()
    r = runner.invoke(app, ["report", "--ledger", study.url, "--format", "json"])
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert doc["scope"]["left_out"][0]["trials"] == 1
    n = sum(s["trials"] for s in doc["settings"])
    r = runner.invoke(app, ["report", "--ledger", study.url, "--all-trials", "-f", "json"])
    assert r.exit_code == 0, r.output
    assert sum(s["trials"] for s in json.loads(r.stdout)["settings"]) == n + 1
    r = runner.invoke(app, ["report", "--ledger", study.url, "--out", str(tmp_path / "rep")])
    assert r.exit_code == 0, r.output
    assert "Left out: 1 trial(s) recorded after the lock" in r.stdout
    for name in ("report.md", "report.html"):
        text = (tmp_path / "rep" / name).read_text()
        assert "Left out: 1 trial(s) recorded after the lock" in text, name
        assert f"the {len(study.slots)} trials of locked protocol {study.pid}" in text, name
    written = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert written["scope"] == doc["scope"]
    r = runner.invoke(app, ["report", "--ledger", study.url, "-f", "csv"])
    assert r.exit_code == 0 and "Left out: 1 trial(s)" in r.stderr and "Left out" not in r.stdout
    r = runner.invoke(app, ["report", "--paper", "--all-trials"])
    assert r.exit_code == 2 and "ledger input only" in r.output


def test_cli_verdict_says_what_it_left_out(study):
    study.append(study.records(COUNTS))
    _free_trial(study)
    runner = CliRunner()
    args = ["replicate", "verdict", "--ledger", study.url, "--allow-deviations"]
    r = runner.invoke(app, [*args, "--format", "json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["scope"]["left_out"][0]["reason"] == "unattached"
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    assert "Left out: 1 trial(s) recorded after the lock" in r.stdout


def test_scope_is_the_same_on_every_backend(ledger_url, make_trial):
    """The one rule (its SQL, timestamps compared byte for byte) sorts trials alike on SQLite
    and PostgreSQL; the report and the verdict count the same trials on both."""
    from replicate_synth import protocol_text

    from mpreg.ledger.protocol import load_protocol, lock
    from mpreg.ledger.schedule import store_schedule
    from mpreg.ledger.store import Ledger

    with Ledger.init(ledger_url) as lg:
        early = lg.append_trial(make_trial(seed=1))["id"]  # before the lock, no protocol
        protocol = load_protocol(protocol_text())
        pid = lock(lg, protocol).id
        slots = store_schedule(lg, pid, protocol)
        records = [
            make_trial(setting=s["setting"], condition=s["condition"], seed=s["trial_seed"],
                       success=i % 3 == 0, protocol_id=pid, slot_id=s["id"],
                       checkpoint=hashlib.sha256(s["setting"].encode()).hexdigest())
            for i, s in enumerate(slots)
        ]  # fmt: skip
        lg.append_trials(records)
        late = lg.append_trial(make_trial(seed=2))["id"]
        rehearsal = lg.append_trial(make_trial(seed=3, runner="rehearsal", protocol_id=pid))["id"]
        scope = trial_scope(lg)
        assert scope.left_out == {"before_lock": 1, "unattached": 1, "rehearsal": 1}
        assert scope.analysed == len(slots) and scope.recorded == len(slots) + 3
        got = scope_of_trials(lg, scope)
        assert (got[early], got[late], got[rehearsal]) == ("before_lock", "unattached", "rehearsal")
        v = verdict(lg, allow_deviations=True)
    doc = _report(ledger_url)
    assert _totals(doc["settings"]) == {s: t for s, t in _totals(v["settings"]).items() if t[1]}
    assert doc["scope"] == v["scope"]


def test_rehearsal_trials_are_left_out_of_a_ledger_without_protocol(tmp_path, make_trial):
    """Rehearsals (real path on the AUBO simulator) are never study evidence: without a
    locked protocol the report analyses every other trial and counts them as left out."""
    from mpreg.ledger.store import Ledger

    url = f"sqlite:///{tmp_path / 'free.db'}"
    with Ledger.init(url) as lg:
        lg.append_trials([make_trial(seed=i, success=False) for i in range(3)])
        rehearsal = lg.append_trial(make_trial(seed=9, runner="rehearsal", duration_s=99.0))
        lg.correct(rehearsal["id"], "exclude", "rehearsal logged by mistake", "tester")
    doc = _report(url)
    assert doc["scope"] == {
        "trials": "all",
        "protocol": None,
        "recorded": 4,
        "analysed": 3,
        "excluded_by_correction": 0,  # the excluded rehearsal is not in scope
        "left_out": [{"reason": "rehearsal", "trials": 1, "why": REASONS["rehearsal"]}],
    }
    assert _totals(doc["settings"]) == {"full": (0, 3)}  # the rehearsal's success is not in
    assert doc["corrections"]["listed"] == []  # nor is its correction
    rows = [r for r in doc["motion"]["per_setting"] if r["metric"] == "duration_s"]
    assert sum(r["n"] for r in rows) == 3
    md = R.markdown(doc)
    assert "Analysed: every trial in the ledger except rehearsals (3 of 4)." in md
    assert "Left out: 1 trial(s) run on the AUBO simulator" in md
    with Ledger.open(url) as lg:
        assert scope_of_trials(lg, trial_scope(lg))[rehearsal["id"]] == "rehearsal"


def test_a_ledger_of_rehearsals_only_has_nothing_to_report(tmp_path, make_trial):
    from mpreg.ledger.store import Ledger

    url = f"sqlite:///{tmp_path / 'r.db'}"
    with Ledger.init(url) as lg:
        lg.append_trials([make_trial(seed=i, runner="rehearsal") for i in range(2)])
    with pytest.raises(MpregError, match="all 2 of its trials are rehearsals") as err:
        C.from_ledger(url)
    assert "\n" not in str(err.value)


def test_all_trials_still_leaves_rehearsals_out(study):
    """--all-trials analyses every study trial, attached to the protocol or not; rehearsals
    stay out (and are reported) under both scopes."""
    study.append(study.records(COUNTS))
    _free_trial(study)
    _free_trial(study, runner="rehearsal")
    _free_trial(study, runner="rehearsal", protocol_id=study.pid)
    rehearsal = {"reason": "rehearsal", "trials": 2, "why": REASONS["rehearsal"]}
    doc = _report(study.url)
    assert rehearsal in doc["scope"]["left_out"]
    assert sum(r["trials"] for r in doc["settings"]) == len(study.slots)
    every = _report(study.url, all_trials=True)
    assert every["scope"]["trials"] == "all" and every["scope"]["left_out"] == [rehearsal]
    assert every["scope"]["analysed"] == len(study.slots) + 1
    assert sum(r["trials"] for r in every["settings"]) == len(study.slots) + 1
    r = CliRunner().invoke(app, ["report", "--ledger", study.url, "--all-trials", "-f", "csv"])
    assert r.exit_code == 0, r.output
    assert "Left out: 2 trial(s) run on the AUBO simulator" in r.stderr
