"""Mistakes caught by the ledger commands: an import run twice, a filter naming nothing, a
plain path for --ledger; `ledger export | head -1` ends quietly; wide tables stay readable."""

from __future__ import annotations

import subprocess
import sys

from typer.testing import CliRunner

from mpreg.cli.main import app
from mpreg.data import data_path
from mpreg.ledger.store import Ledger

SAMPLE = str(data_path("sample", "sample_trials.csv"))
runner = CliRunner()


def _mpreg(*args: str, env: dict | None = None):
    return runner.invoke(app, list(args), env=env)


def _ledger(tmp_path) -> str:
    url = f"sqlite:///{tmp_path / 'l.db'}"
    assert _mpreg("ledger", "init", "--ledger", url).exit_code == 0
    return url


def test_plain_path_is_a_sqlite_ledger(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    res = _mpreg("ledger", "init", "--ledger", "study.db")
    assert res.exit_code == 0, res.output
    assert (tmp_path / "study.db").is_file()
    assert _mpreg("ledger", "import", SAMPLE, "--ledger", "study.db").exit_code == 0
    with Ledger.open(f"sqlite:///{tmp_path / 'study.db'}") as lg:
        assert lg.count() == 100
    bad = _mpreg("ledger", "head", "--ledger", "sqlite:study.db")  # not a path, not a URL
    assert bad.exit_code == 2 and "Traceback" not in bad.output


def test_import_twice_is_refused_unless_allowed(tmp_path):
    url = _ledger(tmp_path)
    assert _mpreg("ledger", "import", SAMPLE, "--ledger", url).exit_code == 0
    with Ledger.open(url) as lg:
        head = lg.head()
    res = _mpreg("ledger", "import", SAMPLE, "--ledger", url)
    assert res.exit_code == 2
    assert res.stderr.strip().splitlines() == [
        "mpreg: error: sample_trials.csv: 100 of 100 rows are already in the ledger (first: "
        "line 2 = trial 1); nothing imported (--allow-duplicates imports them again)"
    ]
    with Ledger.open(url) as lg:
        assert lg.head() == head
    # an export imported back into its own ledger is the same rows again
    exported = tmp_path / "export.csv"
    assert _mpreg("ledger", "export", "--out", str(exported), "--ledger", url).exit_code == 0
    assert _mpreg("ledger", "import", str(exported), "--ledger", url).exit_code == 2
    # a file of which only some rows are new is refused too, naming the first old one
    lines = exported.read_text().splitlines()
    part = tmp_path / "part.csv"
    part.write_text("\n".join([lines[0], lines[5].replace(",seen,", ",unseen_pose,", 1),
                               lines[7]]) + "\n")  # fmt: skip
    res = _mpreg("ledger", "import", str(part), "--ledger", url)
    assert res.exit_code == 2 and "1 of 2 rows" in res.stderr and "line 3 = trial 7" in res.stderr
    ok = _mpreg("ledger", "import", SAMPLE, "--allow-duplicates", "--ledger", url)
    assert ok.exit_code == 0, ok.output
    with Ledger.open(url) as lg:
        assert lg.count() == 200 and lg.verify().ok


def test_unknown_filter_is_an_error(tmp_path):
    url = _ledger(tmp_path)
    assert _mpreg("ledger", "import", SAMPLE, "--ledger", url).exit_code == 0
    for opt, value in (("--setting", "fulll"), ("--condition", "seeen"), ("--runner", "robot")):
        res = _mpreg("ledger", "trials", opt, value, "--ledger", url)
        assert res.exit_code == 2, (opt, res.output)
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"mpreg: error: unknown {opt[2:]} ")
    # a known name with no trials is an empty listing, not an error
    res = _mpreg("ledger", "trials", "--runner", "sim", "-f", "json", "--ledger", url)
    assert res.exit_code == 0 and res.stdout.strip() == "[]"
    res = _mpreg("ledger", "trials", "--setting", "full", "-f", "json", "--ledger", url)
    assert res.exit_code == 0 and res.stdout.count('"setting": "full"') == 20


def test_export_into_a_closed_pipe_ends_quietly(tmp_path):
    url = _ledger(tmp_path)
    for _ in range(4):  # enough rows to overflow a pipe's buffer
        _mpreg("ledger", "import", SAMPLE, "--allow-duplicates", "--ledger", url)
    cmd = [sys.executable, "-m", "mpreg.cli", "ledger", "export", "-f", "json", "--ledger", url]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    first = proc.stdout.readline()
    proc.stdout.close()  # as `| head -1` does
    err = proc.stderr.read()
    rc = proc.wait()
    assert first == b"[\n"
    assert err == b"", err.decode()
    assert rc in (0, 1)


def test_wide_table_drops_to_one_block_per_row(tmp_path):
    url = _ledger(tmp_path)
    _mpreg("ledger", "import", SAMPLE, "--ledger", url)
    narrow = _mpreg("ledger", "trials", "--limit", "2", "--ledger", url, env={"COLUMNS": "80"})
    assert narrow.exit_code == 0
    out = narrow.stdout
    assert "…" not in out and "-- row 2 --" in out
    assert "effective_success  True" in out and "executed_jerk_rms  " in out
    assert max(len(ln) for ln in out.splitlines()) <= 80
    wide = _mpreg("ledger", "trials", "--limit", "2", "--ledger", url, env={"COLUMNS": "250"})
    assert "-- row" not in wide.stdout and "effective_success" in wide.stdout
    assert "…" not in wide.stdout
    summary = _mpreg("ledger", "summary", "--ledger", url, env={"COLUMNS": "80"})
    assert "┃ setting" in summary.stdout  # a table that fits stays a table


def test_report_prints_its_stages_on_stderr(tmp_path):
    res = _mpreg("report", "--paper", "--out", str(tmp_path / "r"), "-f", "json")
    assert res.exit_code == 0, res.output
    stages = [ln for ln in res.stderr.splitlines() if ln.startswith("[report] ")]
    assert [s.split(" (")[0] for s in stages] == [
        "[report] read 400 trials in 5 settings; analysing",
        f"[report] writing tables and figures to {tmp_path / 'r'}",
        "[report] done",
    ]
    quiet = _mpreg("report", "--paper", "-q", "-f", "json")
    assert "[report]" not in quiet.stderr


def test_duplicates_found_on_both_backends(ledger_url, tmp_path):
    """The API: an import run twice is refused, an export read back is found row for row
    (timestamps, metrics and notes as each backend returns them), and allowed when asked."""
    from mpreg.ledger.csvio import (
        duplicate_rows,
        export_rows,
        import_csv,
        read_trial_csv,
        write_export,
    )
    from mpreg.ledger.errors import LedgerError

    with Ledger.init(ledger_url) as lg:
        import_csv(lg, SAMPLE)
        exported = tmp_path / "export.csv"
        write_export(export_rows(lg), "csv", path=exported)
        rows = read_trial_csv(exported)
        found = duplicate_rows(lg, rows)
        assert [tid for _, tid in found] == [t["id"] for t in lg.trials()]
        try:
            import_csv(lg, SAMPLE)
            raise AssertionError("a second import was not refused")
        except LedgerError as exc:
            assert "100 of 100 rows are already in the ledger" in str(exc)
        assert lg.count() == 100
        import_csv(lg, exported, allow_duplicates=True)
        assert lg.count() == 200 and lg.verify().ok


def test_report_tables_keep_words_whole_at_80_columns():
    res = _mpreg("report", "--paper", "-q", env={"COLUMNS": "80"})
    assert res.exit_code == 0, res.output
    assert "…" not in res.stdout
    assert "│ curvature_only │ neither" in res.stdout  # the pairwise table, names whole
    assert max(len(ln) for ln in res.stdout.splitlines() if ln.startswith(("│", "┃"))) <= 80
