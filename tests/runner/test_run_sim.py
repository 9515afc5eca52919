"""`mpreg run` in the sim cell: exact slots logged, resumable after SIGKILL, parallel = serial."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest
from typer.testing import CliRunner

from mpreg.cli.main import app
from mpreg.ledger.store import Ledger
from mpreg.runner.executors import ProcessExecutor, SerialExecutor
from mpreg.runner.plan import plan_schedule
from mpreg.runner.session import run_plan
from mpreg.runner.sim_trial import run_sim_trial

from .conftest import private_checkpoint

runner = CliRunner()
OUTCOME = ("setting", "condition", "seed", "success", "aborted", "abort_reason",
           "executed_jerk_rms", "duration_s", "slot_id")  # fmt: skip


def _outcomes(url: str) -> list[tuple]:
    with Ledger.open(url) as lg:
        return [tuple(t[k] for k in OUTCOME) for t in lg.trials()]


def test_serial_run_logs_exactly_the_schedule(study_ledger):
    res = runner.invoke(app, ["run", "--executor", "serial", "-q", "-f", "json",
                              "--ledger", study_ledger])  # fmt: skip
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    with Ledger.open(study_ledger) as lg:
        slots = lg.slots(lg.latest_protocol()["id"])
        trials = lg.trials()
        assert lg.verify().ok
    assert out["logged"] == len(slots) == len(trials) == 20
    assert [t["slot_id"] for t in trials] == [s["id"] for s in slots]
    for t, s in zip(trials, slots, strict=True):
        assert (t["setting"], t["condition"], t["seed"]) == (
            s["setting"],
            s["condition"],
            s["trial_seed"],
        )
        assert t["runner"] == "sim" and t["duration_s"] is not None
        assert json.loads(t["run_params"])["criteria"]["task_budget_s"] == 3.0
    # a rerun has nothing left to do
    again = runner.invoke(app, ["run", "-q", "-f", "json", "--ledger", study_ledger])
    assert again.exit_code == 0 and json.loads(again.stdout)["logged"] == 0


def _matches_serial(study_ledger: str, tmp_path, executor, limit: int) -> None:
    """Run the same first slots serially and with ``executor`` on a copy; same outcomes."""
    import shutil

    other = tmp_path / "copy.db"
    shutil.copy(study_ledger.removeprefix("sqlite:///"), other)
    url2 = f"sqlite:///{other}"
    with Ledger.open(study_ledger) as lg:
        run_plan(lg, plan_schedule(lg, limit=limit), SerialExecutor(), run_sim_trial)
    with Ledger.open(url2) as lg:
        run_plan(lg, plan_schedule(lg, limit=limit), executor, run_sim_trial)
        assert lg.verify().ok
    assert _outcomes(study_ledger) == _outcomes(url2)


def test_parallel_matches_serial(study_ledger, tmp_path):
    _matches_serial(study_ledger, tmp_path, ProcessExecutor(2), limit=6)


@pytest.mark.slow
def test_killed_run_resumes_without_loss_or_duplicates(study_ledger):
    cmd = [sys.executable, "-m", "mpreg.cli", "run", "--executor", "serial", "-q",
           "--ledger", study_ledger]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline:
        time.sleep(0.5)
        with Ledger.open(study_ledger) as lg:
            if lg.count() >= 3:
                break
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    with Ledger.open(study_ledger) as lg:
        partial = lg.count()
        assert 3 <= partial < 20 and lg.verify().ok
    res = runner.invoke(app, ["run", "--executor", "serial", "-q", "--ledger", study_ledger])
    assert res.exit_code == 0, res.output
    with Ledger.open(study_ledger) as lg:
        pid = lg.latest_protocol()["id"]
        trials = lg.trials()
        assert lg.verify().ok
        assert sorted(t["slot_id"] for t in trials) == [s["id"] for s in lg.slots(pid)]
        assert not lg.pending_slots(pid)


def _ledger_with(trained_study, tmp_path, protocol_text: str) -> str:
    """A copy of the trained template, amended to ``protocol_text`` and scheduled."""
    import shutil

    from mpreg.ledger.protocol import load_protocol, lock
    from mpreg.ledger.schedule import store_schedule

    db = tmp_path / "amended.db"
    shutil.copy(trained_study["template"], db)
    url = f"sqlite:///{db}"
    with Ledger.open(url) as lg:
        head = lg.latest_protocol()["id"]
        locked = lock(lg, load_protocol(protocol_text), amends_id=head, reason="test rule")
        store_schedule(lg, locked.id, locked.protocol)
    return url


def test_interruption_rule_record(trained_study, tmp_path, fast_protocol):
    """With `record`, a slot started but never logged becomes an aborted 'interrupted' trial."""
    text = fast_protocol() + '\n[interruption]\nrule = "record"\n'
    url = _ledger_with(trained_study, tmp_path, text)
    with Ledger.open(url) as lg:
        pid = lg.latest_protocol()["id"]
        first, second = lg.slots(pid)[:2]
        lg.mark_started([first["id"]])  # as if the runner was killed during this trial
        plan = plan_schedule(lg, limit=2)
        assert [s.slot_id for s in plan.interrupted] == [first["id"]]
        assert [s.slot_id for s in plan.specs] == [second["id"], lg.slots(pid)[2]["id"]]
        summary = run_plan(lg, plan, SerialExecutor(), run_sim_trial)
        assert summary.interrupted_recorded == 1 and summary.logged == 2
        rec = lg.trials()[0]
        assert rec["slot_id"] == first["id"] and rec["aborted"] and not rec["success"]
        assert rec["abort_reason"] == "interrupted"


def test_interruption_rule_rerun(study_ledger):
    with Ledger.open(study_ledger) as lg:
        pid = lg.latest_protocol()["id"]
        first = lg.slots(pid)[0]
        lg.mark_started([first["id"]])
        plan = plan_schedule(lg, limit=1)
        assert not plan.interrupted and plan.specs[0].slot_id == first["id"]
        summary = run_plan(lg, plan, SerialExecutor(), run_sim_trial)
        assert lg.slot_start_counts(pid)[first["id"]] == 2
        # the rerun's trial is logged for that slot, as a trial that ran (not 'interrupted')
        assert summary.logged == 1 and summary.interrupted_recorded == 0
        (rec,) = lg.trials()
        assert rec["slot_id"] == first["id"] and rec["protocol_id"] == pid
        assert (rec["setting"], rec["condition"], rec["seed"]) == (
            first["setting"], first["condition"], first["trial_seed"])  # fmt: skip
        assert rec["abort_reason"] != "interrupted" and rec["duration_s"] > 0
        assert first["id"] not in {s["id"] for s in lg.pending_slots(pid)}
        assert lg.verify().ok


def test_bad_checkpoint_hash_refused(study_ledger, tmp_path):
    with Ledger.open(study_ledger) as lg:
        shared = plan_schedule(lg, limit=1).specs[0]
    copy = private_checkpoint(study_ledger, shared.checkpoint_id, tmp_path / "private.pt")
    with Ledger.open(study_ledger) as lg:
        spec = plan_schedule(lg, limit=1).specs[0]
    assert spec.checkpoint_path == str(copy)  # tampered below, not the file other tests share
    with open(copy, "ab") as f:
        f.write(b"tampered")
    res = runner.invoke(app, ["run", "--executor", "serial", "-q", "--limit", "1",
                              "--ledger", study_ledger])  # fmt: skip
    assert res.exit_code == 2 and f"the ledger expects {spec.checkpoint_sha256[:12]}" in res.stderr
    with Ledger.open(study_ledger) as lg:
        assert lg.count() == 0


def test_no_schedule_and_unreachable_ledger(tmp_path):
    url = f"sqlite:///{tmp_path / 'empty.db'}"
    Ledger.init(url).close()
    res = runner.invoke(app, ["run", "-q", "--ledger", url])
    assert res.exit_code == 2 and "no locked protocol" in res.stderr
    res = runner.invoke(app, ["run", "-q", "--ledger", f"sqlite:///{tmp_path}/nope.db"])
    assert res.exit_code == 2 and "no ledger at" in res.stderr


@pytest.mark.slow
@pytest.mark.xdist_group("ray")  # one Ray cluster at a time (tests/runner/test_training_ray.py)
def test_ray_matches_serial(study_ledger, tmp_path):
    """A local Ray instance logs the same outcomes as a serial run for the same seeds."""
    from mpreg.runner.executors import RayExecutor

    _matches_serial(study_ledger, tmp_path, RayExecutor(workers=2), limit=4)


def test_adhoc_sweep(study_ledger):
    with Ledger.open(study_ledger) as lg:
        ck = next(c for c in lg.checkpoints() if c["setting"] == "neither")
    args = [
        "run",
        "--setting",
        "neither",
        "--condition",
        "pose",
        "--trials",
        "2",
        "--checkpoint",
        ck["sha256"][:16],
        "--seed",
        "40",
        "-q",
        "--ledger",
        study_ledger,
    ]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    with Ledger.open(study_ledger) as lg:
        trials = lg.trials()
    assert [(t["setting"], t["condition"], t["seed"], t["slot_id"]) for t in trials] == [
        ("neither", "pose", 40, None),
        ("neither", "pose", 41, None),
    ]
    bad = runner.invoke(
        app,
        [
            "run",
            "--setting",
            "full",
            "--condition",
            "pose",
            "--trials",
            "1",
            "--checkpoint",
            ck["sha256"],
            "--ledger",
            study_ledger,
        ],
    )
    assert bad.exit_code == 2 and "is for setting 'neither'" in bad.stderr
