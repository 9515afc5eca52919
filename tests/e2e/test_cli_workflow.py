"""The README's step-by-step replication through the CLI, at a tiny size."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from mpreg.cli.main import app
from mpreg.data import data_path
from mpreg.ledger.store import Ledger

runner = CliRunner()


def ok(*args: str):
    res = runner.invoke(app, list(args))
    assert res.exit_code == 0, (args, res.output)
    return res


@pytest.mark.slow
def test_step_by_step(tmp_path):
    url = f"sqlite:///{tmp_path / 'study.db'}"
    ok("ledger", "init", "--ledger", url)
    sha = ok("replicate", "init", str(data_path("protocols", "smoke.toml")), "--ledger", url)
    assert len(sha.stdout.strip().split()[-1]) == 64
    demos = tmp_path / "demos"
    ok("demos", "record", "--n", "2", "--out", str(demos), "--no-progress")
    ids = ok(
        "train",
        "--locked",
        "--demos",
        str(demos),
        "--ledger",
        url,
        "--iterations",
        "3",
        "--deviation",
        "e2e: 3 iterations",
        "--workers",
        "2",
        "--out",
        str(tmp_path / "ck"),
        "-q",
    ).stdout.split()
    assert len(ids) == 5
    # training again is a no-op: every (setting, seed) is registered with the right weights
    again = ok("train", "--locked", "--demos", str(demos), "--ledger", url, "-q").stdout.split()
    assert again == ids
    ok("replicate", "schedule", "--ledger", url)
    ok("run", "--limit", "3", "--workers", "1", "-q", "--ledger", url)
    with Ledger.open(url) as lg:
        assert lg.count() == 3
        cks = lg.checkpoints()
    assert {c["setting"] for c in cks} == {"full", "jerk_only", "curvature_only", "neither",
                                           "generic"}  # fmt: skip
    res = runner.invoke(app, ["replicate", "check", "--format", "json", "--ledger", url])
    assert res.exit_code == 1  # 17 slots are still missing: a violation until they are run
    kinds = {d["kind"] for d in json.loads(res.stdout)["deviations"]}
    assert "missing_trials" in kinds
