"""`mpreg replicate` as a researcher reads it: power by training runs by default, the
deviations of a verdict at the top, a schedule's summary, an amendment's message."""

from __future__ import annotations

import csv
import io
import json

import pytest
from replicate_synth import Study, protocol_text
from typer.testing import CliRunner

from mpreg.analysis import power as P
from mpreg.cli.main import app
from mpreg.data import data_path

runner = CliRunner()


def _invoke(*args: str, code: int = 0):
    res = runner.invoke(app, list(args), env={"COLUMNS": "80"})
    assert res.exit_code == code, res.output
    return res


def test_power_of_a_protocol_with_training_runs_is_clustered_by_default(tmp_path):
    url = f"sqlite:///{tmp_path / 'p.db'}"
    _invoke("replicate", "init", str(data_path("protocols", "sim-replication-v3.toml")),
            "--ledger", url)  # fmt: skip
    doc = json.loads(_invoke("replicate", "power", "--ledger", url, "-f", "json").stdout)
    by = doc["clustering_by_icc"]
    assert [c["icc"] for c in by] == [0.0, 0.02, 0.05, 0.1, 0.2]
    assert {(c["runs_per_setting"], c["trials_per_run"]) for c in by} == {(3, 64)}
    one = [next(f["value"] for f in c["figures"] if f["sidedness"] == "one-sided") for c in by]
    assert one == sorted(one, reverse=True)  # more between-run correlation, less power
    # at ICC 0 the clustered figure is the unclustered one; at 0.05 it is the design effect's
    unclustered = next(f for f in doc["figures"] if f["sidedness"] == "one-sided"
                       and f["figure"].startswith("power"))  # fmt: skip
    assert one[0] == pytest.approx(unclustered["value"])
    assert one[2] == pytest.approx(P.power_at(0.53, 0.63, 192 / (1 + 63 * 0.05), 0.05,
                                              "one-sided"))  # fmt: skip
    rows = list(csv.DictReader(io.StringIO(
        _invoke("replicate", "power", "--ledger", url, "-f", "csv").stdout)))  # fmt: skip
    assert [float(r["icc"]) for r in rows] == [c["icc"] for c in by]
    table = _invoke("replicate", "power", "--ledger", url).stdout
    assert "3 training runs x 64 trials per" in table.splitlines()[0]
    assert "power per arm by between-run ICC" in table
    # --independent: the unclustered reading, asked for by name
    ind = json.loads(
        _invoke("replicate", "power", "--independent", "--ledger", url, "-f", "json").stdout
    )
    assert "clustering_by_icc" not in ind and ind["figures"] == doc["figures"]


def test_power_of_a_one_run_protocol_is_unclustered(tmp_path):
    proto = tmp_path / "smoke.toml"
    proto.write_text(data_path("protocols", "smoke.toml").read_text())
    doc = json.loads(_invoke("replicate", "power", "--protocol", str(proto), "-f", "json").stdout)
    assert "clustering_by_icc" not in doc and doc["effects"]


def test_verdict_with_deviations_says_so_first(tmp_path):
    st = Study(tmp_path)
    recs = st.records()
    st.append(recs[:-1] + [dict(recs[0], slot_id=None, seed=1)])  # missing + extra
    out = _invoke("replicate", "verdict", "--allow-deviations", "--ledger", st.url).stdout
    first = out.splitlines()[0]
    assert first.startswith("deviations: ") and "--allow-deviations" in first
    assert "violation(s)" in first and "(listed at the end)" in first
    assert "kind" in out.split("success per setting", 1)[1]  # the list itself is still there
    st.ledger.close()


def test_schedule_prints_a_summary_unless_all(tmp_path):
    st = Study(tmp_path)
    out = _invoke("replicate", "schedule", "--ledger", st.url).stdout
    assert "80 slots in" in out and "--all lists them" in out
    codes = {s["blind_code"] for s in st.slots}
    conditions = {s["condition"] for s in st.slots}
    body = [ln for ln in out.splitlines() if ln.startswith("│")]
    assert len(body) == len(codes) * len(conditions)
    assert all(str(80 // len(body)) in ln.split("│")[3] for ln in body)  # slots per group
    every = _invoke("replicate", "schedule", "--all", "--ledger", st.url).stdout
    assert every.count("-- row ") == 80  # at 80 columns, one block per slot
    js = json.loads(_invoke("replicate", "schedule", "-f", "json", "--ledger", st.url).stdout)
    assert len(js["slots"]) == 80  # data formats always carry every slot
    st.ledger.close()


def test_amendment_message_reads_naturally(tmp_path):
    st = Study(tmp_path, schedule=False)
    st.ledger.close()
    amended = tmp_path / "amended.toml"
    amended.write_text(protocol_text(**{"design.trials_per_cell": 6}))
    res = _invoke("replicate", "init", str(amended), "--amends", "1", "--reason", "more trials",
                  "--ledger", st.url)  # fmt: skip
    assert "locked protocol 2, amending protocol 1: " in res.stderr
