"""No command prints or writes a ledger's password: a password-bearing PostgreSQL URL through
every ledger, report and replicate command (success and error paths), every stdout, stderr and
file written is searched for it."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from mpreg.data import data_path
from mpreg.ledger.errors import display_url

PG_URL = os.environ.get("MPREG_TEST_POSTGRES_URL")
SECRET = "Sekr1t-pw-41"


def test_display_url_masks_every_form_of_password():
    for url in (
        f"postgresql+psycopg://alice:{SECRET}@db.example:5432/lab",
        f"postgresql://alice:{SECRET}@db.example/lab?sslmode=require",
        f"postgresql+psycopg://alice:{SECRET}@/lab?host=/tmp",
    ):
        shown = display_url(url)
        assert SECRET not in shown and "alice" in shown and "***" in shown
    assert display_url("sqlite:///x/ledger.db") == "sqlite:///x/ledger.db"


def _mpreg(*args: str, cwd: Path):
    """The command in-process, through the same one-line error handler a user gets."""
    from typer.testing import CliRunner

    from mpreg.cli.main import app

    old = Path.cwd()
    os.chdir(cwd)
    try:
        res = CliRunner().invoke(app, list(args), env={"MPREG_LEDGER": "", "COLUMNS": "200"})
    finally:
        os.chdir(old)
    assert res.exception is None or isinstance(res.exception, SystemExit), (args, res.exception)
    return res


@pytest.mark.slow
@pytest.mark.postgres
def test_no_output_file_or_error_holds_the_password(tmp_path):
    if not PG_URL:
        pytest.skip("no PostgreSQL server: set MPREG_TEST_POSTGRES_URL (.ci/run does)")
    from tests.conftest import _reset_postgres

    _reset_postgres(PG_URL)
    user, rest = PG_URL.split("://", 1)[1].split("@", 1)
    scheme = PG_URL.split("://", 1)[0]
    url = f"{scheme}://{user.split(':')[0]}:{SECRET}@{rest}"  # the server trusts loopback
    out = tmp_path / "out"
    smoke = str(data_path("protocols", "smoke.toml"))
    sample = str(data_path("sample", "sample_trials.csv"))
    L = ("--ledger", url)
    runs = [
        ("ledger", "init", *L),
        ("report", *L, "--format", "json"),  # error: no trials yet
        ("replicate", "check", *L),  # error: no locked protocol
        ("replicate", "verdict", *L),
        ("replicate", "status", *L),
        ("ledger", "import", sample, *L),
        ("ledger", "init", *L),
        ("ledger", "verify", *L),
        ("ledger", "head", "--all", *L),
        ("ledger", "summary", *L),
        ("ledger", "trials", *L, "--format", "csv"),
        ("ledger", "corrections", *L),
        ("ledger", "export", "--out", str(out / "export.csv"), *L),
        ("ledger", "export", "--archive", str(out / "l.mpreg-archive"), *L),
        ("ledger", "verify", "--archive", str(out / "l.mpreg-archive")),
        ("report", "--archive", str(out / "l.mpreg-archive"), "--format", "json"),
        ("ledger", "verify", "--expect", "3:" + "0" * 64, *L),  # error: wrong head
        ("report", *L, "--out", str(out / "report"), "--format", "json"),
        ("report", *L, "--format", "table"),
        ("report", *L, "--format", "markdown"),
        ("replicate", "power", "--icc-from-ledger", *L),  # error: one run per setting
        ("replicate", "init", smoke, *L),
        ("report", *L),  # error: no trial belongs to the locked protocol
        ("replicate", "check", *L, "--format", "json"),
        ("replicate", "verdict", *L, "--format", "json"),
        ("replicate", "status", *L, "--format", "json"),
        ("train", "--locked", *L, "--out", str(out / "ck"), "-q"),  # error: no --demos, unpinned
    ]
    seen_errors, leaks = 0, []
    for args in runs:
        res = _mpreg(*args, cwd=tmp_path)
        for name, stream in (("stdout", res.stdout), ("stderr", res.stderr)):
            leaks += [(args[:2], name, ln) for ln in stream.splitlines() if SECRET in ln]
        assert "Traceback" not in res.stderr, (args, res.stderr)
        seen_errors += res.exit_code != 0
    written = [p for p in tmp_path.rglob("*") if p.is_file()]
    leaks += [(str(p), "file") for p in written if SECRET.encode() in p.read_bytes()]
    assert not leaks
    assert seen_errors >= 6  # the error paths above did run
    assert any(p.name == "report.json" for p in written)
