"""Trainings are claimed like slots: N `train --locked` processes on one ledger (SQLite on one
machine, PostgreSQL shared) train and register each (setting, training seed) exactly once; a
killed trainer's claim is freed and the next trainer resumes its `last.pt`; the lock's demos,
budget and device are checked before any training."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mpreg.cli.main import app
from mpreg.ledger.claims import Claimant
from mpreg.ledger.errors import MpregError
from mpreg.ledger.protocol import load_protocol, lock, locked_protocol
from mpreg.ledger.store import Ledger
from mpreg.ledger.training_claims import claim_training, held_trainings, training_claims
from mpreg.policy.train import LAST
from mpreg.runner.study import train_protocol

from .conftest import fast_protocol_text

ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
TWO_RUNS = {
    "training_runs_per_setting = 1": "training_runs_per_setting = 2\ntraining_seeds = [7, 8]"
}


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "mpreg.cli", *args]


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> Path:
    from mpreg.sim.demos import record_demos

    out = tmp_path_factory.mktemp("demos") / "demos"
    record_demos(out, n=2, seed=0)
    return out


def _locked(url: str, **replace: str) -> int:
    with Ledger.init(url) as lg:
        return lock(lg, load_protocol(fast_protocol_text(**replace))).id


def _registered(url: str) -> Counter:
    with Ledger.open(url) as lg:
        assert lg.verify().ok
        return Counter((c["setting"], c["training_seed"]) for c in lg.checkpoints())


def test_claims_are_exclusive_and_die_with_their_trainer(ledger_url):
    pid = _locked(ledger_url)
    a, b = Claimant.current(), Claimant.current()  # two sessions of this process
    w = {"bc": 0.0}
    with Ledger.open(ledger_url) as lg:
        assert claim_training(lg, pid, "full", 0, w, a)
        assert claim_training(lg, pid, "full", 0, w, a)  # one's own claim holds
        assert not claim_training(lg, pid, "full", 0, w, b)  # a live claim is exclusive
        assert held_trainings(lg, pid, b) == {("full", 0)}
        proc = subprocess.Popen([sys.executable, "-c", "pass"])
        proc.wait()
        dead = Claimant(a.host, proc.pid, "1")  # this host, a process that has ended
        assert claim_training(lg, pid, "neither", 0, w, dead)
        assert claim_training(lg, pid, "neither", 0, w, b)  # freed by its trainer's death
        remote = Claimant("another-host", 1, None)
        assert claim_training(lg, pid, "generic", 0, w, remote)
        assert not claim_training(lg, pid, "generic", 0, w, b)  # cannot tell: live
        assert claim_training(lg, pid, "generic", 0, w, b, reclaim=True)
        claims = training_claims(lg, pid)
    assert [(c["setting"], c["token"]) for c in claims] == [
        ("full", a.token), ("neither", dead.token), ("neither", b.token),
        ("generic", remote.token), ("generic", b.token),
    ]  # fmt: skip


@pytest.mark.slow
def test_three_trainers_finish_one_protocol_together(ledger_url, demos, tmp_path):
    """Three `mpreg train --locked` processes at once (SQLite: one machine; PostgreSQL: as
    on several): every (setting, seed) trained and registered exactly once."""
    pid = _locked(ledger_url, **TWO_RUNS)
    args = ["train", "--locked", "--demos", str(demos), "--ledger", ledger_url, "--out",
            str(tmp_path / "ck"), "--iterations", "5", "--deviation", "test", "-q"]  # fmt: skip
    procs = [subprocess.Popen(_cli(*args), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, env=ENV) for _ in range(3)]  # fmt: skip
    outs = [p.communicate(timeout=600) for p in procs]
    for p, (_out, err) in zip(procs, outs, strict=True):
        assert p.returncode == 0, err
        assert "Traceback" not in err
    reg = _registered(ledger_url)
    assert len(reg) == 10 and set(reg.values()) == {1}
    with Ledger.open(ledger_url) as lg:
        claims = training_claims(lg, pid)
        ids = {c["id"] for c in lg.checkpoints()}
    assert Counter((c["setting"], c["training_seed"]) for c in claims) == reg  # claimed once
    assert len({c["token"] for c in claims}) >= 2  # the trainers really shared the work
    printed = [int(i) for out, _ in outs for i in out.split()]
    assert set(printed) == ids  # each prints what is registered when it ends


@pytest.mark.slow
def test_killed_trainer_loses_nothing_and_the_next_resumes_it(ledger_url, demos, tmp_path):
    pid = _locked(ledger_url)
    out = tmp_path / "ck"
    args = ["train", "--locked", "--demos", str(demos), "--ledger", ledger_url, "--out",
            str(out), "-q"]  # fmt: skip
    proc = subprocess.Popen(_cli(*args), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, env=ENV)  # fmt: skip
    first = out / "full" / "seed0" / LAST  # the smoke preset writes it at iteration 20 of 40
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None and not first.exists():
        time.sleep(0.2)
    assert proc.poll() is None, proc.communicate()[1]
    os.kill(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=60)
    with Ledger.open(ledger_url) as lg:
        killed = training_claims(lg, pid)
        assert held_trainings(lg, pid, Claimant.current()) == set()  # its claims died with it
    assert [c["setting"] for c in killed] == ["full"]  # it held the run it was training
    done: dict[tuple[str, int], int] = {}
    train_protocol(ledger_url, demos, out, progress=False,
                   on_done=lambda n, s, r: done.__setitem__((n, s), r.resumed_from))  # fmt: skip
    assert done[("full", 0)] == 20  # resumed, not started over
    assert all(v == 0 for k, v in done.items() if k != ("full", 0))
    reg = _registered(ledger_url)
    assert len(reg) == 5 and set(reg.values()) == {1}


def test_ensembles_claim_each_member(ledger_url, demos, tmp_path):
    # the protocol declares the mode trained (design.training_mode): --ensemble 2 agrees
    mode = 'policy_preset = "smoke"\ntraining_mode = "ensemble"\nensemble_size = 2'
    pid = _locked(ledger_url, **TWO_RUNS, **{'policy_preset = "smoke"': mode})
    ids = train_protocol(ledger_url, demos, tmp_path / "ck", iterations=3, deviation="test",
                         ensemble=2, progress=False)  # fmt: skip
    assert len(ids) == 10
    with Ledger.open(ledger_url) as lg:
        cks = lg.checkpoints()
        claims = training_claims(lg, pid)
    modes = Counter(c["config"]["training_mode"]["size"] for c in cks)
    assert modes == {2: 10}  # each setting's two seeds trained together
    assert set(_registered(ledger_url).values()) == {1} and len(claims) == 10
    assert all(c["config"]["deviations"] == ["iterations 3 instead of 40: test"] for c in cks)


def test_the_lock_is_checked_before_any_training(sqlite_url, demos, tmp_path):
    from mpreg.policy.data import load_demo_set

    sha = load_demo_set(demos).sha256
    _locked(sqlite_url, **{'demos_sha256 = "any"': f'demos_sha256 = "{"0" * 64}"'})
    out = tmp_path / "ck"
    base = ["train", "--locked", "--demos", str(demos), "--ledger", sqlite_url, "--out",
            str(out), "-q"]  # fmt: skip
    r = CliRunner().invoke(app, base)
    assert r.exit_code == 2 and "pins demonstrations 000000000000" in r.stderr
    assert sha[:12] in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not out.exists()

    url2 = f"sqlite:///{tmp_path / 'b.db'}"
    _locked(url2, **{'demos_sha256 = "any"': f'demos_sha256 = "{sha}"'})
    base[base.index(sqlite_url)] = url2
    for extra, want in (
        (["--iterations", "1"], "trains 40 iterations, not 1"),
        (["--preset", "cpu"], "names preset 'smoke', not 'cpu'"),
        (["--device", "cuda"], "requested by --device but CUDA is not available"),
    ):
        if "cuda" in extra and __import__("torch").cuda.is_available():
            continue
        r = CliRunner().invoke(app, base + extra)
        assert r.exit_code == 2 and want in r.stderr, r.stderr
        assert "Traceback" not in r.stderr and not out.exists()
    r = CliRunner().invoke(app, ["train", "--demos", str(demos), "--setting", "full", "--seed",
                                 "0", "--ensemble", "2"])  # fmt: skip
    assert r.exit_code == 2 and "only apply with --locked" in r.stderr
    # the device a locked protocol's preset asks for: refused saying who asked and what to do
    with Ledger.open(url2) as lg:
        protocol = locked_protocol(lg).protocol
    import dataclasses

    from mpreg.runner.study import locked_config

    paper = dataclasses.replace(protocol, design=dataclasses.replace(
        protocol.design, policy_preset="paper", observation="image"))  # fmt: skip
    if not __import__("torch").cuda.is_available():
        with pytest.raises(MpregError, match="requested by the locked protocol's preset 'paper'"
                           ".*--device cpu"):  # fmt: skip
            locked_config(paper, demos)
    # --device with --locked is honoured and recorded as a deviation
    cfg, dev, _ = locked_config(paper, demos, device="cpu")
    assert cfg.device == "cpu" and dev == ["device 'cpu' instead of the preset's 'cuda'"]
    cfg, dev, _ = locked_config(protocol, demos, device="cpu")
    assert dev == [] and cfg.device == "cpu"  # the preset's own device: no deviation
