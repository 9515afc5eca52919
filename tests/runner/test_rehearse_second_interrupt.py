"""A second Ctrl-C during `mpreg rehearse`: the rehearsal stops at once, exits 130 with the
one-line stop message (no traceback), and keeps the trials it logged in the scratch ledger,
which still verifies; the study ledger is only read."""

from __future__ import annotations

import hashlib
import os
import signal
from pathlib import Path

from typer.testing import CliRunner

import mpreg.runner.rehearsal as R
import mpreg.runner.sim_trial as sim_trial
from mpreg.cli.main import app
from mpreg.ledger.store import Ledger


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_a_second_ctrl_c_mid_trial_stops_the_rehearsal_with_the_one_line_message(
    study_ledger, tmp_path, monkeypatch
):
    make = R.make_rehearsal_fn
    resets = []

    def signalling_fn(*args, **kwargs):
        fn = make(*args, **kwargs)
        reset = fn.on_reset

        def on_reset(spec, drawn):  # the first trial ends and is logged; Ctrl-C twice in the 2nd
            resets.append(spec.slot_id)
            if len(resets) == 2:
                os.kill(os.getpid(), signal.SIGINT)
                os.kill(os.getpid(), signal.SIGINT)
                raise AssertionError("the second Ctrl-C did not stop the trial")
            reset(spec, drawn)

        fn.on_reset = on_reset
        return fn

    def no_sim_runner(_spec):
        raise AssertionError("the sim-runner comparison ran after the stop")

    monkeypatch.setattr(R, "make_rehearsal_fn", signalling_fn)
    monkeypatch.setattr(sim_trial, "run_sim_trial", no_sim_runner)
    study_db = Path(study_ledger[len("sqlite:///") :])
    with Ledger.open(study_ledger) as lg:
        study_before = (lg.count(), lg.slot_start_counts(lg.latest_protocol()["id"]))
    study_digest = _digest(study_db)
    scratch = tmp_path / "rehearsal.db"
    scratch_url = f"sqlite:///{scratch}"
    cli = CliRunner()
    res = cli.invoke(app, ["rehearse", "--ledger", study_ledger, "--out", str(scratch),
                           "--no-paced", "--limit", "4"])  # fmt: skip
    assert res.exit_code == 130, res.output
    assert "Traceback" not in res.output and isinstance(res.exception, SystemExit)
    stops = [ln for ln in res.stderr.splitlines() if "stopped by" in ln]
    assert stops == [
        "stopped by a second Ctrl-C after logging 1 trial(s); the trials in flight were "
        f"abandoned, not logged; the rehearsal ledger {scratch} keeps the 1 trial(s) logged "
        "(a new rehearsal needs a new --out)"
    ], res.stderr
    assert res.stdout.strip() == ""  # no summary: the rehearsal did not finish
    assert len(resets) == 2  # no slot after the signal was handed out
    assert scratch.exists()  # kept, not cleaned up as a failed rehearsal's scratch files are
    verify = cli.invoke(app, ["ledger", "verify", "--ledger", scratch_url])
    assert verify.exit_code == 0, verify.output
    with Ledger.open(scratch_url) as lg:  # exactly the trial logged before the interrupt
        pid = lg.latest_protocol()["id"]
        first, second = resets
        assert lg.count() == 1 and [t["slot_id"] for t in lg.trials()] == [first]
        assert lg.slot_trial(second) is None  # the interrupted slot has no trial
        assert lg.slot_start_counts(pid) == {first: 1, second: 1}
    assert _digest(study_db) == study_digest  # the study ledger is only read
    with Ledger.open(study_ledger) as lg:
        assert (lg.count(), lg.slot_start_counts(lg.latest_protocol()["id"])) == study_before
