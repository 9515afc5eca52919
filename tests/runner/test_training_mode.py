"""A protocol declares how its runs are trained (`design.training_mode`, solo when absent):
`train --locked` trains that mode (another only with `--deviation`), and `replicate check`
reports, per registered checkpoint, a mode other than the lock's (violation) and every
recorded training deviation (warning naming its reason). Real smoke trainings, SQLite."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from mpreg.analysis.conformance import VIOLATION, WARNING, check
from mpreg.cli.main import app
from mpreg.ledger.errors import MpregError
from mpreg.ledger.protocol import canonical_text, load_protocol, lock, protocol_sha256
from mpreg.ledger.store import Ledger
from mpreg.runner.study import train_protocol

from .conftest import fast_protocol_text

TWO_RUNS = {
    "training_runs_per_setting = 1": "training_runs_per_setting = 2\ntraining_seeds = [7, 8]"
}
ENSEMBLE_2 = 'policy_preset = "smoke"\ntraining_mode = "ensemble"\nensemble_size = 2'


def _text(ensemble: bool) -> str:
    extra = {'policy_preset = "smoke"': ENSEMBLE_2} if ensemble else {}
    return fast_protocol_text(**TWO_RUNS, **extra)


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    from mpreg.sim.demos import record_demos

    out = tmp_path_factory.mktemp("demos") / "demos"
    record_demos(out, n=2, seed=0)
    return out


def _locked(tmp_path, ensemble: bool) -> str:
    url = f"sqlite:///{tmp_path / 'l.db'}"
    with Ledger.init(url) as lg:
        lock(lg, load_protocol(_text(ensemble)))
    return url


def _mode_findings(url: str) -> list[tuple[str, str]]:
    with Ledger.open(url) as lg:
        return [(d.severity, d.message) for d in check(lg) if d.kind == "training_mode"]


def test_the_key_is_optional_and_canonical_only_when_set():
    solo, ens = load_protocol(_text(False)), load_protocol(_text(True))
    assert solo.design.training_mode is None and solo.design.mode == "solo"
    assert "training_mode" not in canonical_text(solo)  # absent: the text as before
    assert (ens.design.mode, ens.design.ensemble_size) == ("ensemble", 2)
    assert load_protocol(canonical_text(ens)) == ens
    assert protocol_sha256(ens) != protocol_sha256(solo)
    explicit = load_protocol(_text(False).replace(
        'policy_preset = "smoke"', 'policy_preset = "smoke"\ntraining_mode = "solo"'))  # fmt: skip
    assert explicit.design.mode == "solo" and protocol_sha256(explicit) != protocol_sha256(solo)
    for bad, msg in (
        ('training_mode = "ensemble"', "design.ensemble_size: missing"),
        ("ensemble_size = 2", 'only applies with training_mode = "ensemble"'),
        ('training_mode = "batched"', "design.training_mode: must be one of solo, ensemble"),
        ('training_mode = "ensemble"\nensemble_size = 1', "must be an integer >= 2"),
    ):
        with pytest.raises(MpregError, match=msg):
            load_protocol(_text(False).replace(
                'policy_preset = "smoke"', f'policy_preset = "smoke"\n{bad}'))  # fmt: skip


def test_declared_ensemble_is_trained_and_conforms(tmp_path, demos):
    url = _locked(tmp_path, ensemble=True)
    ids = train_protocol(
        url, demos, tmp_path / "ck", iterations=3, deviation="short test", progress=False
    )  # fmt: skip  (no ensemble given: the protocol's 2)
    assert len(ids) == 10
    with Ledger.open(url) as lg:
        cks = lg.checkpoints()
    assert {c["config"]["training_mode"]["size"] for c in cks} == {2}
    found = _mode_findings(url)
    assert not [m for s, m in found if s == VIOLATION]
    warned = [m for s, m in found if s == WARNING]
    assert len(warned) == 10  # one per registered checkpoint, naming the reason
    assert all(m.endswith("recorded deviation: iterations 3 instead of 40: short test")
               for m in warned)  # fmt: skip
    # a mode that contradicts the lock: refused in one line before any training
    args = ["train", "--locked", "--demos", str(demos), "--ledger", url, "--out",
            str(tmp_path / "x"), "--ensemble", "1", "-q"]  # fmt: skip
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().count("\n") == 0
    assert "trains ensemble 2, not solo" in r.stderr and "--deviation" in r.stderr
    assert not (tmp_path / "x").exists()


def test_solo_training_of_an_ensemble_protocol_is_a_violation(tmp_path, demos):
    url = _locked(tmp_path, ensemble=True)
    train_protocol(url, demos, tmp_path / "ck", iterations=2, ensemble=1,
                   deviation="no batching here", progress=False)  # fmt: skip
    found = _mode_findings(url)
    bad = [m for s, m in found if s == VIOLATION]
    assert len(bad) == 10
    assert all("trained solo, the protocol trains ensemble of up to 2" in m for m in bad)
    reasons = {m.split("recorded deviation: ")[1] for s, m in found if s == WARNING}
    assert reasons == {"iterations 2 instead of 40: no batching here",
                       "solo instead of ensemble 2: no batching here"}  # fmt: skip
    res = CliRunner().invoke(app, ["replicate", "check", "--format", "json", "--ledger", url])
    assert res.exit_code == 1
    kinds = {(d["kind"], d["severity"]) for d in json.loads(res.stdout)["deviations"]}
    assert {("training_mode", VIOLATION), ("training_mode", WARNING)} <= kinds


def test_ensemble_training_of_an_undeclared_protocol_is_a_violation(tmp_path, demos):
    url = _locked(tmp_path, ensemble=False)
    with pytest.raises(MpregError, match="trains solo, not ensemble 2"):  # absent = solo
        train_protocol(url, demos, tmp_path / "ck", ensemble=2, progress=False)
    train_protocol(url, demos, tmp_path / "ck", iterations=2, ensemble=2, deviation="speed",
                   progress=False)  # fmt: skip
    bad = [m for s, m in _mode_findings(url) if s == VIOLATION]
    assert len(bad) == 10
    assert all(m.endswith("trained ensemble 2, the protocol trains solo "
                          "(design.training_mode not declared)") for m in bad)  # fmt: skip
