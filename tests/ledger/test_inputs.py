"""Inputs that must be refused in one line, before anything is written or run (issue 22,
causes 9 and 10): unbounded designs, non-finite power inputs, SQLite URL options, a directory
as the ledger, an empty $MPREG_LEDGER, a binary --expect-file."""

from __future__ import annotations

import json
import re

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from mpreg.cli.main import app
from mpreg.data import data_path
from mpreg.ledger.errors import MpregError
from mpreg.ledger.protocol_parse import SCHEDULE_SLOTS_MAX, load_protocol
from mpreg.ledger.store import Ledger

SMOKE = data_path("protocols", "smoke.toml").read_text(encoding="utf-8")
SAMPLE = str(data_path("sample", "sample_trials.csv"))


def cli(*args: str, env: dict | None = None):
    return CliRunner().invoke(app, list(args), env=env)


def _design(trials_per_cell: int, runs: int = 1) -> str:
    text = re.sub(r"(?m)^trials_per_cell = .*$", f"trials_per_cell = {trials_per_cell}", SMOKE)
    return re.sub(r"(?m)^training_runs_per_setting = .*$", f"training_runs_per_setting = {runs}",
                  text)  # fmt: skip


@settings(max_examples=60, deadline=None)
@given(st.one_of(st.integers(1, 50), st.integers(1, 10**12)))
def test_designs_are_bounded_when_parsed(n):
    """Cause 9: a design is refused when parsed (so it can never be locked) iff its schedule
    would exceed SCHEDULE_SLOTS_MAX slots; what is accepted has a schedule that size."""
    cells = 5 * 4  # smoke.toml: 5 settings x 4 conditions
    if n * cells > SCHEDULE_SLOTS_MAX:
        with pytest.raises(MpregError, match="design.trials_per_cell"):
            load_protocol(_design(n))
    else:
        p = load_protocol(_design(n))
        assert len(p.settings) * len(p.conditions) * p.design.trials_per_cell == n * cells


def test_an_unbounded_design_is_refused_at_lock_time(tmp_path, sqlite_url):
    path = tmp_path / "p.toml"
    path.write_text(_design(100_000_000))
    res = cli("replicate", "init", str(path), "--ledger", sqlite_url)
    assert res.exit_code == 2 and "<= 1000000" in res.stderr, res.output
    path.write_text(_design(60_000))  # under the bound per cell, over it in all
    res = cli("replicate", "init", str(path), "--ledger", sqlite_url)
    assert res.exit_code == 2 and "at most 1000000" in res.stderr, res.output
    assert res.stderr.count("\n") == 1
    path.write_text(_design(1, runs=10**9))
    res = cli("replicate", "init", str(path), "--ledger", sqlite_url)
    assert res.exit_code == 2 and "training_runs_per_setting" in res.stderr, res.output


@pytest.mark.parametrize("option", ["--icc", "--p0", "--p1", "--alpha",
                                    "--between-run-variance"])  # fmt: skip
@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_power_refuses_non_finite_numbers(option, value):
    """Cause 10: --icc nan was read as rho = 0 and wrote a bare NaN into the JSON."""
    res = cli("replicate", "power", option, value, "--format", "json")
    assert res.exit_code == 2 and res.stderr.count("\n") == 1, res.output
    assert option.lstrip("-").replace("-", "_")[:3] in res.stderr.replace("-", "_"), res.stderr
    assert res.stdout == ""


def test_power_json_is_strict_json():
    res = cli("replicate", "power", "--icc", "0.05", "--format", "json")
    assert res.exit_code == 0, res.output
    json.loads(res.stdout, parse_constant=lambda c: pytest.fail(f"bare {c} in the JSON"))


@pytest.mark.parametrize("query", ["?timeout=abc", "?mode=ro", "?timeout=5", "?immutable=1",
                                   "?cache=shared"])  # fmt: skip
def test_sqlite_url_options_are_refused(sqlite_url, query):
    """Cause 10: ?timeout=abc was a traceback, ?mode=ro on import wrote anyway."""
    Ledger.init(sqlite_url).close()
    for args in (["ledger", "import", SAMPLE], ["ledger", "verify"], ["ledger", "head"]):
        res = cli(*args, "--ledger", sqlite_url + query)
        assert res.exit_code == 2 and "takes no ?options" in res.stderr, (args, res.output)
        assert res.exception is None or isinstance(res.exception, SystemExit)
    with Ledger.open(sqlite_url, read_only=True) as lg:
        assert lg.count() == 0


def test_a_directory_is_not_a_ledger(tmp_path):
    for args in (["ledger", "init"], ["ledger", "verify"], ["ledger", "import", SAMPLE]):
        res = cli(*args, "--ledger", f"sqlite:///{tmp_path}")
        assert res.exit_code == 2 and "is a directory, not a ledger file" in res.stderr, (
            args, res.output,
        )  # fmt: skip


@pytest.mark.parametrize("value", ["", "   "])
def test_an_empty_mpreg_ledger_is_refused_like_an_empty_option(tmp_path, monkeypatch, value):
    """Cause 10: an empty $MPREG_LEDGER silently meant ./mpreg.db."""
    monkeypatch.chdir(tmp_path)
    for args in (["ledger", "init"], ["ledger", "head"]):
        res = cli(*args, env={"MPREG_LEDGER": value})
        assert res.exit_code == 2 and "empty" in res.stderr, (args, res.output)
    assert list(tmp_path.iterdir()) == []
    res = cli("ledger", "head", "--ledger", "")
    assert res.exit_code == 2 and "empty" in res.stderr


def test_a_binary_expect_file_is_one_line(sqlite_url, tmp_path):
    Ledger.init(sqlite_url).close()
    junk = tmp_path / "heads.bin"
    junk.write_bytes(bytes(range(256)) * 4)
    res = cli("ledger", "verify", "--ledger", sqlite_url, "--expect-file", str(junk))
    assert res.exit_code == 2 and "is not UTF-8 text" in res.stderr, res.output
    assert res.stderr.count("\n") == 1
    res = cli("ledger", "verify", "--ledger", sqlite_url, "--expect-file", str(tmp_path))
    assert res.exit_code == 2 and "cannot read it" in res.stderr, res.output


def test_replicate_status_csv_carries_the_progress(sqlite_url):
    """Cause 10: `replicate status --format csv` carried only the trainings table."""
    import csv
    import io

    for args in (["replicate", "init", str(data_path("protocols", "smoke.toml"))],
                 ["replicate", "schedule"]):  # fmt: skip
        assert cli(*args, "--ledger", sqlite_url).exit_code == 0
    res = cli("replicate", "status", "--format", "csv", "--ledger", sqlite_url)
    assert res.exit_code == 0, res.output
    rows = list(csv.DictReader(io.StringIO(res.stdout)))
    doc = json.loads(cli("replicate", "status", "--format", "json", "--ledger", sqlite_url).stdout)
    assert rows and all(int(r["slots_stored"]) == doc["schedule"]["slots"] for r in rows)
    assert all(int(r["trials_pending"]) == doc["trials"]["pending"] for r in rows)
    assert rows[0]["next"] == doc["next"]
