"""`mpreg run` on a blinded study shows no outcome per arm unless --unblind, and an unblinded
run records in each trial it logs (its note, in the hash chain) that its outcome was seen."""

from __future__ import annotations

import json
import shutil

import pytest
from typer.testing import CliRunner

from mpreg.cli.main import app
from mpreg.ledger.protocol import load_protocol, lock, locked_protocol
from mpreg.ledger.schedule import store_schedule
from mpreg.ledger.store import Ledger

BLINDING = '\n[blinding]\nenabled = {}\ncode_length = 4\ndescription = "codes"\n'


def _study(trained_study, tmp_path, fast_protocol, blinded: bool) -> tuple[str, set[str]]:
    """The trained study's checkpoints under an amended protocol that is blinded or not
    (the shipped smoke protocol is blinded by default), its schedule stored."""
    db = tmp_path / "ledger.db"
    shutil.copy(trained_study["template"], db)
    url = f"sqlite:///{db}"
    with Ledger.open(url) as lg:
        first = locked_protocol(lg)
        proto = load_protocol(fast_protocol() + BLINDING.format(str(blinded).lower()))
        lp = lock(lg, proto, amends_id=first.id, reason="state the blinding")
        store_schedule(lg, lp.id, lp.protocol)
        codes = {s["blind_code"] for s in lg.slots(lp.id)}
    return url, codes


@pytest.fixture
def blinded_ledger(trained_study, tmp_path, fast_protocol):
    return _study(trained_study, tmp_path, fast_protocol, blinded=True)


def _run(url: str, *extra: str):
    env = {"MPREG_PROGRESS_EVERY_PCT": "50"}  # plain progress lines (stderr is no terminal)
    res = CliRunner().invoke(
        app,
        ["run", "--executor", "serial", "--limit", "4", "-f", "json", *extra, "--ledger", url],
        env=env,
    )
    assert res.exit_code == 0, res.output
    return res


def test_blinded_run_shows_no_outcomes(blinded_ledger):
    url, codes = blinded_ledger
    res = _run(url)
    doc = json.loads(res.stdout)
    assert doc["logged"] == 4 and doc["blinded"] is True
    assert "successes" not in doc and sum(doc["trials"].values()) == 4
    progress = [ln for ln in res.stderr.splitlines() if ln.startswith("trials")]
    assert progress and progress[-1].startswith("trials 100% 4/4")
    for ln in progress:  # trials done and rate only: no "CODE s/n" per arm
        assert not any(code in ln for code in codes), ln
    assert "--unblind to look" in res.stderr
    with Ledger.open(url) as lg:
        assert all(not (t["note"] or "").startswith("unblinded") for t in lg.trials())
    res = CliRunner().invoke(app, ["replicate", "check", "-f", "json", "--ledger", url])
    assert "unblinded" not in {d["kind"] for d in json.loads(res.stdout)["deviations"]}
    table = CliRunner().invoke(app, ["run", "--limit", "1", "-q", "-f", "table", "--ledger", url])
    assert table.exit_code == 0 and "successes" not in table.stdout


def test_unblinded_run_shows_and_records_it(blinded_ledger):
    url, codes = blinded_ledger
    _run(url, "--limit", "2", "-q")  # two trials logged blind first
    res = _run(url, "--unblind")
    doc = json.loads(res.stdout)
    assert doc["blinded"] is False and set(doc["successes"]) <= codes
    assert sum(doc["successes"].values()) <= doc["logged"] == 4
    last = [ln for ln in res.stderr.splitlines() if ln.startswith("trials")][-1]
    assert any(f"{code} " in last for code in doc["trials"]), last
    with Ledger.open(url) as lg:
        trials = lg.trials()
        assert lg.verify().ok
    notes = [t["note"] or "" for t in trials]
    assert [n.startswith("unblinded: ") for n in notes] == [False, False, True, True, True, True]
    assert "mpreg run --unblind" in notes[-1]
    # replicate check reports the look, naming exactly those trials
    res = CliRunner().invoke(app, ["replicate", "check", "-f", "json", "--ledger", url])
    devs = [d for d in json.loads(res.stdout)["deviations"] if d["kind"] == "unblinded"]
    assert [(d["severity"], d["trials"]) for d in devs] == [
        ("warning", [t["id"] for t in trials[2:]])
    ]


def test_unblinded_study_shows_outcomes_without_a_note(trained_study, tmp_path, fast_protocol):
    url, _ = _study(trained_study, tmp_path, fast_protocol, blinded=False)
    res = _run(url, "-q")
    doc = json.loads(res.stdout)
    assert doc["blinded"] is False and sum(doc["trials"].values()) == 4
    assert set(doc["successes"]) == set(doc["trials"])
    with Ledger.open(url) as lg:
        assert all(t["note"] is None for t in lg.trials())
