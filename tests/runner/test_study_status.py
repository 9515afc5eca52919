"""`replicate status` / runner.study.study_status: how far a locked study has got, from the
ledger alone, never showing an outcome; train_protocol trains run-major and resumes."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from mpreg.cli.main import app
from mpreg.ledger.errors import MpregError
from mpreg.ledger.protocol import load_protocol, lock
from mpreg.ledger.schedule import store_schedule
from mpreg.ledger.store import Ledger
from mpreg.runner.study import study_status, train_protocol

TWO_RUNS = {
    "training_runs_per_setting = 1": "training_runs_per_setting = 2\ntraining_seeds = [7, 8]"
}


class _Stop(Exception):
    """Raised from on_done to interrupt train_protocol part-way, as a kill would."""


def test_status_follows_a_study_trained_in_parts(trained_study, fast_protocol, tmp_path):
    url = f"sqlite:///{tmp_path / 'l.db'}"
    with Ledger.init(url) as lg:
        lp = lock(lg, load_protocol(fast_protocol(**TWO_RUNS)))
        st = study_status(lg)
    assert (st["trainings"]["expected"], st["trainings"]["registered"]) == (10, 0)
    assert st["protocol"]["sha256"] == lp.sha256 and st["next"].startswith("train")

    done: list[tuple[str, int]] = []

    def stop_after_three(name, seed, result):
        done.append((name, seed))
        if len(done) == 3:
            raise _Stop

    with pytest.raises(_Stop):  # an interrupted study: three trainings registered
        train_protocol(url, trained_study["demos"], tmp_path / "ck", iterations=3, deviation="test",
                       progress=False, on_done=stop_after_three)  # fmt: skip
    # run-major: every setting's first run comes before any second run
    assert done == [("full", 7), ("jerk_only", 7), ("curvature_only", 7)]
    with Ledger.open(url) as lg:
        st = study_status(lg)
        first = {(r["setting"], r["training_seed"]): r["checkpoint_id"]
                 for r in st["trainings"]["runs"] if r["checkpoint_id"]}  # fmt: skip
    assert st["trainings"]["registered"] == 3 and set(first) == set(done)
    assert [r["training_seed"] for r in st["trainings"]["runs"]] == [7] * 5 + [8] * 5

    ids = train_protocol(url, trained_study["demos"], tmp_path / "ck", iterations=3,
                         deviation="test", progress=False)  # fmt: skip
    with Ledger.open(url) as lg:
        st = study_status(lg)
        assert st["trainings"]["registered"] == 10 and st["next"].startswith("store the schedule")
        assert {k: v for k, v in first.items()} == {
            (r["setting"], r["training_seed"]): r["checkpoint_id"]
            for r in st["trainings"]["runs"] if (r["setting"], r["training_seed"]) in first
        }  # the three kept, not retrained  # fmt: skip
        assert sorted(ids) == sorted(r["checkpoint_id"] for r in st["trainings"]["runs"])
        slots = store_schedule(lg, lp.id, lp.protocol)
        st = study_status(lg)
    assert st["schedule"] == {"slots": len(slots), "expected": 20}
    assert st["trials"] == {"logged": 0, "pending": 20} and st["next"].startswith("run")

    r = CliRunner().invoke(app, ["replicate", "status", "--ledger", url, "-f", "json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout) == st
    assert "success" not in r.stdout  # never an outcome
    t = CliRunner().invoke(app, ["replicate", "status", "--ledger", url])
    assert "10 of 10 trainings registered" in t.stdout and "20 pending" in t.stdout


def test_status_without_a_locked_protocol_is_one_line(tmp_path):
    url = f"sqlite:///{tmp_path / 'empty.db'}"
    with Ledger.init(url) as lg, pytest.raises(MpregError):
        study_status(lg)
    r = CliRunner().invoke(app, ["replicate", "status", "--ledger", url])
    assert r.exit_code == 2 and len(r.stderr.strip().splitlines()) == 1
