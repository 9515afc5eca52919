"""Rehearsal trials never occupy a study slot (issue 22, cause 5): the ledger refuses a
``runner = "rehearsal"`` trial in a slot unless it is a rehearsal's scratch ledger, whatever
path appends it; `ledger summary` says how many rehearsal and off-schedule trials its counts
hold."""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from mpreg.cli.main import app
from mpreg.ledger.errors import LedgerError
from mpreg.ledger.store import Ledger
from mpreg.ledger.vocabulary import RUNNERS


def _scheduled(lg: Ledger) -> list[int]:
    pid = lg.lock_protocol("p\n", "d" * 64, "t", "1", ["full"], ["seen"])
    lg.add_slots(pid, [
        {"position": i, "block": 0, "setting": "full", "condition": "seen", "replicate": 0,
         "training_run": 0, "blind_code": f"B{i}", "trial_seed": i} for i in range(4)
    ])  # fmt: skip
    return [s["id"] for s in lg.slots(pid)]


@settings(
    max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(runner=st.sampled_from(RUNNERS), in_slot=st.booleans(), scratch=st.booleans())
def test_only_a_scratch_ledger_takes_rehearsals_in_slots(tmp_path_factory, make_trial, runner,
                                                         in_slot, scratch):  # fmt: skip
    url = f"sqlite:///{tmp_path_factory.mktemp('s') / 'l.db'}"
    with Ledger.init(url, rehearsal=scratch) as lg:
        slots = _scheduled(lg)
        rec = make_trial(runner=runner, **({"slot_id": slots[0]} if in_slot else {}))
        if runner == "rehearsal" and in_slot and not scratch:
            with pytest.raises(LedgerError, match="rehearsal trial cannot take a study slot"):
                lg.append_trial(rec)
            assert lg.count() == 0 and lg.pending_slots(1)[0]["id"] == slots[0]
        else:
            lg.append_trial(rec)
            assert lg.count() == 1


def test_a_study_ledger_is_never_relabelled_a_scratch_one(sqlite_url, make_trial):
    with Ledger.init(sqlite_url) as lg:
        lg.append_trial(make_trial())
    with Ledger.init(sqlite_url, rehearsal=True) as lg:
        assert not lg.is_rehearsal_ledger()


def test_summary_notes_rehearsal_and_off_schedule_trials(sqlite_url, make_trial):
    with Ledger.init(sqlite_url) as lg:
        slots = _scheduled(lg)
        lg.append_trial(make_trial(slot_id=slots[0], protocol_id=1))
        lg.append_trial(make_trial(seed=2, runner="rehearsal"))
        lg.append_trial(make_trial(seed=3))
    res = CliRunner().invoke(app, ["ledger", "summary", "--format", "json", "--ledger", sqlite_url])
    assert res.exit_code == 0, res.output
    assert "1 rehearsal trial(s)" in res.stderr and "2 off-schedule" in res.stderr, res.stderr
