"""A second Ctrl-C during `mpreg rehearse`: the rehearsal stops at once, exits 130 with the
one-line stop message (no traceback), and keeps the trials it logged in the scratch ledger,
which still verifies; the study ledger is only read."""

from __future__ import annotations

import hashlib
import signal
from pathlib import Path

from typer.testing import CliRunner

from mpreg.cli.main import app
from mpreg.ledger.store import Ledger

from .conftest import signal_in_second_rehearsal_trial


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_a_second_ctrl_c_mid_trial_stops_the_rehearsal_with_the_one_line_message(
    study_ledger, tmp_path, monkeypatch
):
    # the first trial ends and is logged; Ctrl-C twice in the second
    resets = signal_in_second_rehearsal_trial(
        monkeypatch, signal.SIGINT, signal.SIGINT, must_stop=True
    )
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
