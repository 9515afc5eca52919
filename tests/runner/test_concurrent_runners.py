"""Several runners on one schedule: atomic slot claims, each slot run once; killing a run ends
its workers; a slot is marked started only once its checkpoint has been checked and loaded."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mpreg.cli.main import app
from mpreg.data import data_path
from mpreg.ledger.claims import Claimant, process_alive, process_start
from mpreg.ledger.store import Ledger
from mpreg.runner.plan import plan_schedule

from .conftest import private_checkpoint

runner = CliRunner()
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "mpreg.cli", *args]


def _scheduled_ledger(url: str) -> tuple[Ledger, int]:
    """A ledger with the smoke protocol locked and scheduled (no checkpoints needed)."""
    from mpreg.ledger.protocol import load_protocol, lock
    from mpreg.ledger.schedule import store_schedule

    lg = Ledger.init(url)
    locked = lock(lg, load_protocol(data_path("protocols", "smoke.toml").read_text()))
    store_schedule(lg, locked.id, locked.protocol)
    return lg, locked.id


def _gone_claimant(host: str) -> Claimant:
    """A claimant on this host whose process has exited (and been reaped)."""
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(0.2)"])
    start = process_start(proc.pid)
    proc.wait()
    return Claimant(host=host, pid=proc.pid, pid_start=start)


def test_claims_are_exclusive_until_the_claimant_is_gone(ledger_url):
    lg, pid = _scheduled_ledger(ledger_url)
    with lg:
        s1, s2, s3, s4 = (s["id"] for s in lg.slots(pid)[:4])
        me, other = Claimant.current(), Claimant.current()  # two runners in live processes
        assert lg.claim_slot(s1, me)
        assert not lg.claim_slot(s1, other)  # held by a live runner
        assert not lg.claim_slot(s1, me)  # never started twice by its holder either
        assert lg.held_slots(pid, other) == {s1} and lg.held_slots(pid, me) == set()
        assert lg.interrupted_slots(pid, other) == []  # running, not interrupted

        dead = _gone_claimant(me.host)
        assert lg.claim_slot(s2, dead)
        assert lg.interrupted_slots(pid, me) == [s2]  # started, claimant gone, no trial
        assert lg.claim_slot(s2, other)  # a gone runner's slot is taken over ...
        assert lg.slot_start_counts(pid)[s2] == 2  # ... and the rerun is visible

        # a reused pid is not the claimant: the process start time differs
        reused = Claimant(host=me.host, pid=os.getpid(), pid_start="not-this-process")
        assert lg.claim_slot(s3, reused) and lg.claim_slot(s3, other)

        far = Claimant(host="another-host.invalid", pid=1, pid_start=None)
        assert lg.claim_slot(s4, far)
        assert not lg.claim_slot(s4, me)  # cannot be checked from here: held
        assert s4 in lg.held_slots(pid, me) and s4 not in lg.held_slots(pid, me, reclaim=True)
        assert lg.claim_slot(s4, me, reclaim=True)  # the user states that runner is gone

        # a logged slot can never be claimed again, whoever holds or held it
        t = {"setting": "full", "condition": "seen", "seed": 1, "checkpoint": "c" * 64,
             "success": True, "abort": False, "runner": "sim", "slot_id": s1,
             "protocol_id": pid}  # fmt: skip
        lg.append_trial(t)
        assert not lg.claim_slot(s1, _gone_claimant(me.host), reclaim=True)
        assert s1 not in lg.held_slots(pid, other)
        claims = lg.slot_claims(pid)
        assert [c["slot_id"] for c in claims] == [s1, s2, s2, s3, s3, s4, s4]
        assert {c["purpose"] for c in claims} == {"run"}
        assert lg.verify().ok


def test_process_alive():
    me = os.getpid()
    assert process_alive(me, process_start(me)) and process_alive(me, None)
    gone = _gone_claimant("h")
    assert not process_alive(gone.pid, gone.pid_start) and not process_alive(0, None)


def _copy_to(url: str, template_url: str) -> str:
    """The template study (protocol, checkpoints) in a fresh ledger at ``url``, scheduled."""
    from mpreg.ledger.protocol import load_protocol, lock, locked_protocol
    from mpreg.ledger.schedule import store_schedule

    with Ledger.open(template_url) as src, Ledger.init(url) as dst:
        for ck in src.checkpoints():
            dst.register_checkpoint(
                ck["sha256"], ck["setting"], ck["training_seed"], ck["demos_sha256"],
                ck["weights"], ck["config"], ck["iterations"], ck["path"],
                ck["software_version"],
            )  # fmt: skip
        lock(dst, load_protocol(src.latest_protocol()["text"]))
        locked = locked_protocol(dst)
        store_schedule(dst, locked.id, locked.protocol)
    return url


@pytest.fixture
def shared_study(ledger_url, study_ledger, trained_study):
    """The scheduled smoke study on SQLite (one machine) or PostgreSQL (several machines)."""
    if ledger_url.startswith("sqlite"):
        return study_ledger
    return _copy_to(ledger_url, f"sqlite:///{trained_study['template']}")


@pytest.mark.slow
def test_three_runners_finish_one_schedule_together(shared_study):
    """Three `mpreg run` processes at once: none crashes, every slot runs exactly once."""
    procs = [
        subprocess.Popen(
            _cli("run", "--executor", "serial", "-q", "-f", "json", "--ledger", shared_study),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=ENV,
        )  # fmt: skip
        for _ in range(3)
    ]
    outs = [p.communicate(timeout=600) for p in procs]
    for p, (_out, err) in zip(procs, outs, strict=True):
        assert p.returncode == 0, err
        assert "Traceback" not in err and "IntegrityError" not in err
    logged = [json.loads(out)["logged"] for out, _ in outs]
    with Ledger.open(shared_study) as lg:
        pid = lg.latest_protocol()["id"]
        slots = [s["id"] for s in lg.slots(pid)]
        trials = lg.trials()
        claims = lg.slot_claims(pid)
        assert lg.verify().ok
        assert sorted(t["slot_id"] for t in trials) == slots  # every slot, once
        assert lg.slot_start_counts(pid) == dict.fromkeys(slots, 1)  # each rollout once
        assert not lg.pending_slots(pid)
    assert sum(logged) == len(slots) == 20
    assert Counter(c["slot_id"] for c in claims) == Counter(slots)
    assert len({c["token"] for c in claims}) >= 2  # the runners really shared the work


def _children(parent: int) -> list[tuple[int, str | None]]:
    """Processes whose parent is ``parent`` (pid, start time), from /proc."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == parent:
            out.append((int(entry.name), fields[19]))
    return out


@pytest.mark.slow
@pytest.mark.parametrize("how", ["SIGTERM", "SIGINT", "SIGKILL"])
def test_killing_a_parallel_run_ends_its_workers(study_ledger, how):
    proc = subprocess.Popen(
        _cli("run", "--workers", "2", "-q", "--ledger", study_ledger),
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ENV,
    )  # fmt: skip
    deadline = time.monotonic() + 300
    workers: list[tuple[int, str | None]] = []
    while time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.5)
        with Ledger.open(study_ledger) as lg:
            started = len(lg.slot_claims(lg.latest_protocol()["id"]))
        workers = [c for c in _children(proc.pid) if c[1] is not None]
        if started >= 3 and len(workers) >= 2:  # both workers busy with trials
            break
    assert proc.poll() is None and len(workers) >= 2, "the run never got going"
    os.kill(proc.pid, getattr(signal, how))
    _, err = proc.communicate(timeout=120)
    want = {"SIGTERM": 143, "SIGINT": 130, "SIGKILL": -signal.SIGKILL}[how]
    assert proc.returncode == want, err
    assert "Traceback" not in err
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline and any(process_alive(p, s) for p, s in workers):
        time.sleep(0.2)
    assert not [p for p, s in workers if process_alive(p, s)], "workers outlived the run"
    with Ledger.open(study_ledger) as lg:
        assert lg.verify().ok
        pid = lg.latest_protocol()["id"]
        # nothing is held by the dead run: the next runner can take every unlogged slot
        assert lg.held_slots(pid) == set()
        assert len(lg.pending_slots(pid)) == 20 - lg.count()


def test_refused_checkpoint_leaves_no_started_slot(trained_study, tmp_path, fast_protocol):
    """Under `record`, a run refused for a bad checkpoint must not leave a slot that a later
    run logs as an 'interrupted' failure: nothing ran."""
    from mpreg.ledger.protocol import load_protocol, lock
    from mpreg.ledger.schedule import store_schedule

    db = tmp_path / "record.db"
    shutil.copy(trained_study["template"], db)
    url = f"sqlite:///{db}"
    with Ledger.open(url) as lg:
        text = fast_protocol() + '\n[interruption]\nrule = "record"\n'
        head = lg.latest_protocol()["id"]
        locked = lock(lg, load_protocol(text), amends_id=head, reason="record interruptions")
        store_schedule(lg, locked.id, locked.protocol)
        shared = plan_schedule(lg, limit=1).specs[0]
    shared_bytes = Path(shared.checkpoint_path).read_bytes()
    copy = private_checkpoint(url, shared.checkpoint_id, tmp_path / "private.pt")
    with Ledger.open(url) as lg:
        spec = plan_schedule(lg, limit=1).specs[0]
    assert spec.slot_id == shared.slot_id and spec.checkpoint_path == str(copy)
    with open(copy, "ab") as f:  # the file changed after it was registered
        f.write(b"tampered")
    res = runner.invoke(app, ["run", "--workers", "2", "-q", "--limit", "1",
                              "--ledger", url])  # fmt: skip
    assert res.exit_code == 2 and f"the ledger expects {spec.checkpoint_sha256[:12]}" in res.stderr
    assert Path(shared.checkpoint_path).read_bytes() == shared_bytes  # never touched
    with Ledger.open(url) as lg:
        assert lg.count() == 0
        assert lg.slot_start_counts(locked.id) == {} and lg.slot_claims(locked.id) == []
        plan = plan_schedule(lg, limit=1)
        assert plan.interrupted == [] and len(plan.specs) == 1


def test_migration_adds_slot_claims(ledger_url):
    """Migration 3 -> 4 gives a ledger without slot_claims the append-only table (twice: no
    harm), after which claims work and verify sees every trigger."""
    from sqlalchemy.exc import DBAPIError

    from mpreg.ledger.migrations import MIGRATIONS

    lg, pid = _scheduled_ledger(ledger_url)
    with lg:
        with lg.engine.begin() as conn:  # what version 3 had (its triggers go with it)
            conn.exec_driver_sql("DROP TABLE slot_claims")
        assert not lg.verify().ok  # triggers missing
        for _ in range(2):
            with lg.engine.begin() as conn:
                MIGRATIONS[3](conn)
                MIGRATIONS[5](conn)  # the INSERT guard of schema 6 on the new table
        assert lg.verify().ok
        assert lg.claim_slot(lg.slots(pid)[0]["id"], Claimant.current())
        with pytest.raises(DBAPIError, match="append-only"), lg.engine.begin() as conn:
            conn.exec_driver_sql("DELETE FROM slot_claims")


SLEEPER = """
import time


def nap(spec):
    t0 = time.time()
    time.sleep(spec.seed / 1000)
    return {"index": spec.index, "t0": t0, "t1": time.time()}
"""


@pytest.mark.slow
def test_pool_hands_out_a_trial_as_soon_as_any_worker_is_free(tmp_path, monkeypatch):
    """While a long first trial runs, the other worker goes through the short ones (results
    still in plan order), and never more trials run than there are workers."""
    import importlib

    from mpreg.runner.executors import ProcessExecutor
    from mpreg.runner.plan import TrialSpec

    (tmp_path / "mpreg_test_sleeper.py").write_text(SLEEPER)
    monkeypatch.syspath_prepend(str(tmp_path))  # spawned workers get the same sys.path
    nap = importlib.import_module("mpreg_test_sleeper").nap
    naps = [2500, 100, 100, 100, 100, 100]
    specs = [
        TrialSpec(index=i, setting="s", condition="c", seed=ms, checkpoint_path="",
                  checkpoint_sha256="", checkpoint_id=0)
        for i, ms in enumerate(naps)
    ]  # fmt: skip
    handed: list[int] = []
    ex = ProcessExecutor(2)
    try:
        out = list(ex.run(specs, nap, submit_hook=lambda s: handed.append(s.index)))
    finally:
        ex.close()
    assert [s.index for s, _ in out] == [r["index"] for _, r in out] == list(range(6))
    rec = [r for _, r in out]
    assert all(r["t0"] < rec[0]["t1"] for r in rec[1:])  # none waited for the long one
    for r in rec:  # at most two running at any moment
        assert sum(o["t0"] <= r["t0"] < o["t1"] for o in rec) <= 2
    assert handed == list(range(6))
