"""`mpreg ledger ...` through the CLI: the main-job path and one-line errors on bad input."""

from __future__ import annotations

import csv
import io
import json
import subprocess
import sys

import pytest
from typer.testing import CliRunner

from mpreg.cli.main import app
from mpreg.data import data_path
from mpreg.ledger.store import Ledger

runner = CliRunner()
SAMPLE = data_path("sample", "sample_trials.csv")


def invoke(*args: str):
    return runner.invoke(app, list(args))


def _ledger(tmp_path) -> str:
    url = f"sqlite:///{tmp_path / 'l.db'}"
    assert invoke("ledger", "init", "--ledger", url).exit_code == 0
    return url


def test_main_job_path(tmp_path):
    url = _ledger(tmp_path)
    res = invoke("ledger", "import", str(SAMPLE), "--ledger", url)
    assert res.exit_code == 0, res.output
    count, head = res.stdout.strip().split(":")
    assert count == "100"
    res = invoke("ledger", "verify", "--ledger", url, "--expect", f"{count}:{head}")
    assert res.exit_code == 0 and res.stdout.startswith("ok 100:")
    assert invoke("ledger", "head", "--ledger", url).stdout.strip() == f"{count}:{head}"
    res = invoke("ledger", "summary", "--ledger", url, "--format", "json")
    rows = json.loads(res.stdout)
    assert [r["setting"] for r in rows] == [
        "full",
        "jerk_only",
        "curvature_only",
        "neither",
        "generic",
    ]
    with SAMPLE.open() as f:
        expected = sum(r["success"] == "true" for r in csv.DictReader(f))
    assert sum(r["successes"] for r in rows) == expected
    assert sum(r["trials"] for r in rows) == 100


def test_export_imports_back(tmp_path):
    url = _ledger(tmp_path)
    invoke("ledger", "import", str(SAMPLE), "--ledger", url)
    out = tmp_path / "export.csv"
    assert invoke("ledger", "export", "--out", str(out), "--ledger", url).exit_code == 0
    url2 = f"sqlite:///{tmp_path / 'l2.db'}"
    invoke("ledger", "init", "--ledger", url2)
    res = invoke("ledger", "import", str(out), "--ledger", url2)
    assert res.exit_code == 0, res.output
    again = tmp_path / "again.csv"
    invoke("ledger", "export", "--out", str(again), "--ledger", url2)
    assert out.read_text() == again.read_text()
    res = invoke("ledger", "export", "--format", "json", "--ledger", url2)
    assert len(json.loads(res.stdout)) == 100


def test_parquet_export(tmp_path):
    pytest.importorskip("pyarrow", reason="parquet export is optional (mpreg[parquet])")
    import pandas as pd

    url = _ledger(tmp_path)
    invoke("ledger", "import", str(SAMPLE), "--ledger", url)
    out = tmp_path / "t.parquet"
    assert (
        invoke("ledger", "export", "-f", "parquet", "-o", str(out), "--ledger", url).exit_code == 0
    )
    assert len(pd.read_parquet(out)) == 100


def test_trials_listing_and_correct(tmp_path):
    url = _ledger(tmp_path)
    invoke("ledger", "import", str(SAMPLE), "--ledger", url)
    res = invoke(
        "ledger",
        "trials",
        "--setting",
        "neither",
        "--condition",
        "pose",
        "--format",
        "csv",
        "--ledger",
        url,
    )
    rows = list(csv.DictReader(io.StringIO(res.stdout)))
    assert len(rows) == 5 and {r["setting"] for r in rows} == {"neither"}
    tid = rows[0]["id"]
    res = invoke(
        "ledger",
        "correct",
        tid,
        "--exclude",
        "--reason",
        "fixture slipped",
        "--operator",
        "rev",
        "--ledger",
        url,
    )
    assert res.exit_code == 0, res.output
    res = invoke("ledger", "trials", "--setting", "neither", "-f", "json", "--ledger", url)
    excluded = [r for r in json.loads(res.stdout) if r["excluded"]]
    assert [str(r["id"]) for r in excluded] == [tid]
    res = invoke("ledger", "correct", tid, "--reason", "r", "--operator", "o", "--ledger", url)
    assert res.exit_code == 2 and "exactly one" in res.stderr
    # with a correction, `head` quotes both chains and `verify --expect` checks both
    quoted = invoke("ledger", "head", "--ledger", url).stdout.strip()
    trials_part, corr_part = quoted.split("+")
    assert corr_part.startswith("1:") and len(corr_part) == 2 + 64
    res = invoke("ledger", "verify", "--expect", quoted, "--ledger", url)
    assert res.exit_code == 0 and res.stdout.strip() == f"ok {quoted}"
    res = invoke("ledger", "verify", "--expect", f"{trials_part}+2:{'0' * 64}", "--ledger", url)
    assert res.exit_code == 1 and "expected at least 2" in res.stderr
    res = invoke("ledger", "corrections", "--format", "json", "--ledger", url)
    (corr,) = json.loads(res.stdout)
    assert corr["trial_id"] == int(tid) and corr["action"] == "exclude"
    assert corr["reason"] == "fixture slipped" and corr["hash"] == corr_part.split(":")[1]
    res = invoke("ledger", "corrections", "--format", "csv", "--ledger", url)
    (row,) = list(csv.DictReader(io.StringIO(res.stdout)))
    assert row["reason"] == "fixture slipped" and row["prev_hash"] == "0" * 64
    assert invoke("ledger", "corrections", "--ledger", url).exit_code == 0


def _csv(tmp_path, header: str, *rows: str):
    p = tmp_path / "in.csv"
    p.write_text("\n".join([header, *rows]) + "\n")
    return p


GOOD_HEADER = "setting,condition,seed,checkpoint,success,abort"
CK = "ab" * 32


@pytest.mark.parametrize(
    ("header", "row", "message"),
    [
        (GOOD_HEADER, f"fast,seen,1,{CK},true,false", "unknown setting 'fast'"),
        (GOOD_HEADER, f"full,space,1,{CK},true,false", "unknown condition 'space'"),
        (
            "setting,condition,seed,checkpoint,success",
            f"full,seen,1,{CK},true",
            "missing column(s): abort",
        ),
        (GOOD_HEADER + ",color", f"full,seen,1,{CK},true,false,red", "unknown column(s): color"),
        (GOOD_HEADER, f"full,seen,one,{CK},true,false", "seed must be an integer"),
        (GOOD_HEADER, f"full,seen,1,{CK},yes,false", "success must be true/false"),
        (GOOD_HEADER, f"full,seen,1,{CK},true,false,extra", "more fields than columns"),
    ],
)
def test_bad_csv_one_line_and_ledger_unchanged(tmp_path, header, row, message):
    url = _ledger(tmp_path)
    invoke("ledger", "import", str(SAMPLE), "--ledger", url)
    with Ledger.open(url) as lg:
        before = lg.head()
    bad = _csv(tmp_path, header, f"full,seen,7,{CK},true,false", row)
    res = invoke("ledger", "import", str(bad), "--ledger", url)
    assert res.exit_code == 2
    assert message in res.stderr and res.stderr.count("\n") == 1, res.stderr
    assert "Traceback" not in res.output
    with Ledger.open(url) as lg:
        assert lg.head() == before


def test_bad_locations_and_files(tmp_path):
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"\x00garbage" * 500)
    cases = [
        (["ledger", "head", "--ledger", f"sqlite:///{junk}"], "cannot open ledger"),
        (["ledger", "init", "--ledger", f"sqlite:///{tmp_path}/no/dir/l.db"], "does not exist"),
        (["ledger", "head", "--ledger", f"sqlite:///{tmp_path}/absent.db"], "no ledger at"),
        (
            ["ledger", "import", str(tmp_path / "none.csv"), "--ledger", _ledger(tmp_path)],
            "no such file",
        ),
        (
            ["ledger", "verify", "--expect", "abc", "--ledger", f"sqlite:///{tmp_path}/l.db"],
            "COUNT:HASH",
        ),
    ]
    for args, message in cases:
        res = invoke(*args)
        assert res.exit_code == 2, (args, res.output)
        assert message in res.stderr and res.stderr.count("\n") == 1, res.stderr


def test_newer_schema_is_refused_by_cli(tmp_path):
    url = _ledger(tmp_path)
    with Ledger.open(url) as lg, lg.engine.begin() as conn:
        conn.exec_driver_sql("UPDATE ledger_meta SET value='99' WHERE key='schema_version'")
    res = invoke("ledger", "summary", "--ledger", url)
    assert res.exit_code == 2 and "newer than this mpreg supports" in res.stderr


def test_verify_failure_exit_code(tmp_path):
    url = _ledger(tmp_path)
    invoke("ledger", "import", str(SAMPLE), "--ledger", url)
    with Ledger.open(url) as lg, lg.engine.begin() as conn:
        conn.exec_driver_sql("DROP TRIGGER trials_no_update")
        conn.exec_driver_sql("UPDATE trials SET seed = 5 WHERE id = 17")
    res = invoke("ledger", "verify", "--ledger", url)
    assert res.exit_code == 1 and "first bad trial: 17" in res.stderr


def test_env_var_selects_ledger(tmp_path, monkeypatch):
    url = _ledger(tmp_path)
    monkeypatch.setenv("MPREG_LEDGER", url)
    assert runner.invoke(app, ["ledger", "head"]).stdout.startswith("0:")


def test_help_imports_nothing_heavy():
    code = (
        "import sys, runpy\n"
        "sys.argv = ['mpreg', '--help']\n"
        "from mpreg.cli.main import app\n"
        "try:\n    app()\nexcept SystemExit:\n    pass\n"
        "heavy = [m for m in ('torch', 'mujoco', 'matplotlib', 'statsmodels', 'pandas',"
        " 'gymnasium', 'datasette', 'playwright')"
        " if m in sys.modules]\n"
        "print('HEAVY', heavy)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    assert out.strip().endswith("HEAVY []"), out
