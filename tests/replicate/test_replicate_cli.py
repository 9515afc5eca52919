"""`mpreg replicate ...` through typer's CliRunner on the real app."""

from __future__ import annotations

import json

import pytest
from replicate_synth import Study, protocol_text
from typer.testing import CliRunner

from mpreg.cli.main import app
from mpreg.data import data_path
from mpreg.ledger.protocol import load_protocol, protocol_sha256


@pytest.fixture
def runner():
    return CliRunner()


def _run(runner, *args):
    return runner.invoke(app, ["replicate", *args])


def test_init_prints_sha_and_refuses_edits(runner, tmp_path):
    url = f"sqlite:///{tmp_path / 'l.db'}"
    smoke = data_path("protocols", "smoke.toml")
    r = _run(runner, "init", str(smoke), "--ledger", url)
    assert r.exit_code == 0, r.output
    assert r.stdout.strip() == protocol_sha256(load_protocol(smoke))
    edited = tmp_path / "edited.toml"
    edited.write_text(smoke.read_text().replace("dwell_s = 0.5", "dwell_s = 0.75"))
    r = _run(runner, "init", str(edited), "--ledger", url)
    assert r.exit_code == 2 and "--amends 1" in r.stderr
    r = _run(runner, "init", str(edited), "--ledger", url, "--amends", "1", "--reason",
             "dwell", "--format", "json")  # fmt: skip
    assert r.exit_code == 0, r.output
    info = json.loads(r.stdout)
    assert (info["id"], info["amends_id"], info["amendment_reason"]) == (2, 1, "dwell")
    r = _run(runner, "check", "--ledger", url, "--format", "json")
    kinds = {d["kind"] for d in json.loads(r.stdout)["deviations"]}
    assert "amendment" in kinds


def test_init_reports_validation_error(runner, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(protocol_text(**{"settings.full.weights.jerk": -0.1}))
    r = _run(runner, "init", str(bad), "--ledger", f"sqlite:///{tmp_path / 'l.db'}")
    assert r.exit_code == 2
    assert "settings.full.weights.jerk: must be a number >= 0" in r.stderr


def test_schedule_check_verdict(runner, tmp_path):
    url = f"sqlite:///{tmp_path / 'l.db'}"
    proto = tmp_path / "p.toml"
    proto.write_text(protocol_text())
    assert _run(runner, "init", str(proto), "--ledger", url).exit_code == 0
    r = _run(runner, "schedule", "--ledger", url, "--format", "json")
    assert r.exit_code == 0, r.output
    sched = json.loads(r.stdout)
    assert len(sched["slots"]) == 80 and sched["blinded"]
    assert "setting" not in sched["slots"][0]
    r = _run(runner, "schedule", "--ledger", url, "--format", "json", "--unblind")
    unb = json.loads(r.stdout)["slots"]
    assert [{k: v for k, v in s.items() if k != "setting"} for s in unb] == sched["slots"]
    assert {s["setting"] for s in unb} == set(load_protocol(proto).setting_names)
    # nothing run yet: violations, exit 1
    r = _run(runner, "check", "--ledger", url)
    assert r.exit_code == 1 and "missing_trials" in r.stdout
    r = _run(runner, "verdict", "--ledger", url)
    assert r.exit_code == 1 and "--allow-deviations" in r.stderr

    # fill the ledger as a runner would
    from mpreg.ledger.protocol import locked_protocol
    from mpreg.ledger.store import Ledger

    st = Study.__new__(Study)
    st.ledger = Ledger.open(url)
    st.locked = locked_protocol(st.ledger)
    st.protocol, st.pid = st.locked.protocol, st.locked.id
    st.slots, st.ckpt = st.ledger.slots(st.pid), {}
    st.append(st.records())
    st.ledger.close()

    r = _run(runner, "check", "--ledger", url, "--format", "json")
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["violations"] == 0
    r = _run(runner, "check", "--ledger", url)
    assert r.exit_code == 0 and "conforms" in r.stdout
    r = _run(runner, "verdict", "--ledger", url, "--format", "json")
    assert r.exit_code == 0, r.output
    v = json.loads(r.stdout)
    assert v["hypotheses"][0]["name"] == "primary"
    assert v["hypotheses"][0]["estimate"] == pytest.approx(0.0)  # every other trial succeeds
    r = _run(runner, "verdict", "--ledger", url)
    assert r.exit_code == 0 and "primary" in r.stdout and "consistent" in r.stdout


def test_verdict_allow_deviations_prints_them(runner, study):
    study.append(study.records()[:-2])
    r = _run(runner, "verdict", "--ledger", study.url, "--allow-deviations")
    assert r.exit_code == 0, r.output
    assert "missing_trials" in r.stdout and "--allow-deviations" in r.stdout
    r = _run(runner, "verdict", "--ledger", study.url, "--allow-deviations", "--format", "json")
    assert json.loads(r.stdout)["violations"] == 2


def test_check_warnings_only_exit_zero(runner, make_study):
    st = make_study(protocol_text(**{"design.observation": "state"}))
    st.append(st.records())
    r = _run(runner, "check", "--ledger", st.url, "--format", "json")
    assert r.exit_code == 0
    out = json.loads(r.stdout)
    assert out["violations"] == 0 and out["warnings"] == 1
    assert out["deviations"][0]["kind"] == "inert_condition"


def test_power_cli(runner, tmp_path):
    r = _run(runner, "power", "--format", "json", "--ledger", f"sqlite:///{tmp_path / 'no.db'}")
    assert r.exit_code == 0, r.output
    res = json.loads(r.stdout)
    two = next(f for f in res["figures"] if f["sidedness"] == "two-sided")
    assert two["value"] == pytest.approx(0.144, abs=0.001)
    r = _run(runner, "power", "--protocol", str(data_path("protocols", "paper-replication.toml")))
    assert r.exit_code == 0 and "one-sided" in r.stdout and "two-sided" in r.stdout
    r = _run(runner, "power", "--p0", "0.5", "--p1", "0.6", "--n", "100", "--format", "json")
    res = json.loads(r.stdout)
    assert res["trials_per_arm"] == 100 and res["p0"] == 0.5
    assert res["source"] == "given on the command line"
