"""The reconstructed study v3 ledger (docs/results/reconstruct_ledger.py) holds exactly the
published trials, attached to the locked v3 protocol, and conforms as the original did."""

from __future__ import annotations

import csv
import json
from collections import Counter
from pathlib import Path

import pytest

from mpreg.ledger.errors import MpregError
from mpreg.ledger.store import Ledger

RESULTS = Path(__file__).resolve().parents[2] / "docs" / "results"


def test_reconstruction_holds_the_published_runs(v3_url):
    ledger = Ledger.open(v3_url, read_only=True)
    assert ledger.verify().ok
    trials = ledger.trials()
    assert len(trials) == 960
    assert all(t["protocol_id"] == 1 and t["slot_id"] is not None for t in trials)
    ckpt = {int(c["id"]): c["sha256"][:12] for c in ledger.checkpoints()}
    got = Counter()
    n = Counter()
    for t in trials:
        got[ckpt[int(t["checkpoint_id"])]] += int(bool(t["effective_success"]))
        n[ckpt[int(t["checkpoint_id"])]] += 1
    with (RESULTS / "training_runs.csv").open() as f:
        published = list(csv.DictReader(f))
    assert len(published) == 15
    for row in published:
        assert got[row["checkpoint"]] == int(row["successes"])
        assert n[row["checkpoint"]] == int(row["trials"])
    quoted = json.loads((RESULTS / "status.json").read_text())["protocol"]
    lp = ledger.protocols()[0]
    assert lp["sha256"] == quoted["sha256"] and lp["locked_at"] == quoted["locked_at"]


def test_reconstruction_conforms_as_the_original(v3_url):
    from mpreg.analysis.conformance import check

    ledger = Ledger.open(v3_url, read_only=True)
    kinds = sorted((d.kind, d.severity) for d in check(ledger))
    published = json.loads((RESULTS / "check.json").read_text())["deviations"]
    assert kinds == sorted((d["kind"], d["severity"]) for d in published)


def test_reconstruction_refuses_an_existing_file(tmp_path):
    from tests.analysis.conftest import v3_reconstruct

    path = tmp_path / "x.db"
    path.write_text("keep")
    with pytest.raises(MpregError, match="exists"):
        v3_reconstruct(path)
    assert path.read_text() == "keep"
