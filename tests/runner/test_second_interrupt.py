"""A second Ctrl-C during `mpreg run` (sim): the run stops at once, exits 130 with the same kind
of one-line message the other stops give, no traceback, and nothing half-written."""

from __future__ import annotations

import os
import signal

from typer.testing import CliRunner

import mpreg.runner.sim_trial as sim_trial
from mpreg.cli.main import app
from mpreg.ledger.clock import utcnow
from mpreg.ledger.protocol import load_protocol, lock
from mpreg.ledger.schedule import store_schedule
from mpreg.ledger.store import Ledger
from mpreg.ledger.vocabulary import METRICS
from mpreg.sim.outcome import TrialOutcome

from .conftest import fast_protocol_text


def test_a_second_ctrl_c_mid_trial_stops_with_the_one_line_message(tmp_path, monkeypatch):
    ledger_url = f"sqlite:///{tmp_path / 'ledger.db'}"
    protocol = load_protocol(fast_protocol_text())
    with Ledger.init(ledger_url) as lg:  # scheduled, with a registered (fileless) checkpoint
        locked = lock(lg, protocol)  # per setting: the trial is a stub, nothing is trained
        for i, s in enumerate(protocol.settings):
            lg.register_checkpoint(f"{i + 1:x}" * 64, s.name, protocol.training_seed(0),
                                   weights=s.weights, path=f"/nowhere/{s.name}.pt")  # fmt: skip
        store_schedule(lg, locked.id, locked.protocol)
    ran = []

    def trial(spec):  # the first trial ends and is logged; Ctrl-C twice during the second
        ran.append(spec.slot_id)
        if len(ran) == 2:
            os.kill(os.getpid(), signal.SIGINT)
            os.kill(os.getpid(), signal.SIGINT)
            raise AssertionError("the second Ctrl-C did not stop the trial")
        outcome = TrialOutcome(True, False, None, "done", {k: None for k in METRICS})
        return sim_trial.outcome_record(spec, outcome, utcnow(), utcnow(), runner="sim")

    monkeypatch.setattr(sim_trial, "run_sim_trial", trial)
    cli = CliRunner()
    res = cli.invoke(app, ["run", "--executor", "serial", "-q", "--limit", "3",
                           "--ledger", ledger_url])  # fmt: skip
    assert res.exit_code == 130, res.output
    assert "Traceback" not in res.output and isinstance(res.exception, SystemExit)
    (line,) = [ln for ln in res.stderr.splitlines() if "stopped by" in ln]
    assert line == (
        "stopped by a second Ctrl-C after logging 1 trial(s); the trials in flight "
        "were abandoned, not logged; rerun to continue"
    ), line
    assert len(ran) == 2  # no slot after the signal was handed out
    verify = cli.invoke(app, ["ledger", "verify", "--ledger", ledger_url])
    assert verify.exit_code == 0, verify.output
    with Ledger.open(ledger_url) as lg:
        first, second = ran
        assert lg.count() == 1 and lg.slot_trial(first) is not None
        assert lg.slot_trial(second) is None  # the interrupted slot has no trial
        assert lg.slot_start_counts(locked.id) == {first: 1, second: 1}
