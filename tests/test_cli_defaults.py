"""One default ledger, one clock and one version for every command: `mpreg --version` works and
`mpreg train` honours $MPREG_LEDGER like every other command."""

from __future__ import annotations

import re
import subprocess
import sys
from datetime import UTC, datetime
from pathlib import Path

import typer
from typer.testing import CliRunner

from mpreg.cli.main import app
from mpreg.ledger.defaults import DEFAULT_URL, LEDGER_ENV

CLI_DIR = Path(__file__).resolve().parents[1] / "cli"


def _commands(cmd, path=()):
    for name, sub in sorted((getattr(cmd, "commands", None) or {}).items()):
        yield (*path, name), sub
        yield from _commands(sub, (*path, name))


def test_version_prints_the_package_version():
    from importlib.metadata import version

    r = subprocess.run(
        [sys.executable, "-m", "mpreg.cli", "--version"], capture_output=True, text=True
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == version("mpreg") and r.stderr == ""


def test_every_ledger_option_has_the_one_default_and_the_env_var():
    root = typer.main.get_command(app)
    seen = 0
    for path, cmd in _commands(root):
        for p in getattr(cmd, "params", []):
            if "--ledger" not in getattr(p, "opts", []):
                continue
            seen += 1
            if path == ("report",):  # None: $MPREG_LEDGER is read at open, so that a ledger
                assert p.default is None  # in the environment does not clash with --paper
                continue
            assert p.envvar == LEDGER_ENV, path
            assert p.default in (None, DEFAULT_URL), (path, p.default)
    assert seen >= 15
    for f in sorted(CLI_DIR.glob("*.py")):  # no second spelling of the default anywhere
        assert "sqlite:///mpreg.db" not in f.read_text(), f.name


def test_every_format_option_has_the_one_default():
    """sqlite-utils' rule: one output option, one default (a table), for every command that
    prints data; a script asks for ``--format json``. ``ledger export``'s --format is the
    type of the file it writes (csv, json or parquet: no table), not this option."""
    from mpreg.cli.common import DEFAULT_FORMAT

    root = typer.main.get_command(app)
    seen = set()
    for path, cmd in _commands(root):
        for p in getattr(cmd, "params", []):
            if "--format" not in getattr(p, "opts", []) or path == ("ledger", "export"):
                continue
            seen.add(" ".join(path))
            assert "-f" in p.opts, path
            assert getattr(p.default, "value", p.default) == DEFAULT_FORMAT.value, (path, p.default)
    # the three that printed JSON by default take the one default now, with the others
    assert {"run", "replay", "demos info", "rehearse", "serve", "report", "quickstart"} <= seen
    assert len(seen) >= 19
    given = {  # the default is spelled once, in cli/common.py: each command names it
        (f.name, d)
        for f in sorted(CLI_DIR.glob("*.py"))
        for d in re.findall(r": \w*FormatOpt = ([\w.]+(?:\([\w.]+\))?)", f.read_text())
    }
    assert len({f for f, _ in given}) >= 8
    assert {d for _, d in given} == {"DEFAULT_FORMAT", "ReportFormat(DEFAULT_FORMAT.value)"}


def test_train_registers_in_the_env_ledger(tmp_path, monkeypatch):
    from mpreg.ledger.store import Ledger
    from mpreg.sim.demos import record_demos

    demos = tmp_path / "demos"
    record_demos(demos, 1, seed=0)
    url = f"sqlite:///{tmp_path / 'env.db'}"
    Ledger.init(url).close()
    args = ["train", "--setting", "full", "--seed", "0", "--preset", "smoke", "--iterations",
            "2", "--demos", str(demos), "--out", str(tmp_path / "run"), "-q"]  # fmt: skip
    r = CliRunner().invoke(app, args, env={LEDGER_ENV: url})
    assert r.exit_code == 0, r.output
    sha = r.stdout.strip().splitlines()[-1].split("\t")[1]
    with Ledger.open(url) as lg:
        row = lg.checkpoint(sha)
    assert row is not None and row["setting"] == "full"


def test_one_clock_and_one_version():
    from mpreg.ledger import clock, store, version
    from mpreg.policy import checkpoint

    assert store.utcnow is clock.utcnow
    assert store.software_version is version.software_version
    assert checkpoint.software_version is version.software_version
    now = clock.utcnow()
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{6}Z", now)
    assert clock.format_utc(datetime(999, 1, 2, 3, 4, 5, 6)) == "0999-01-02T03:04:05.000006Z"
    assert clock.format_utc(datetime(2026, 1, 1, tzinfo=UTC)) == "2026-01-01T00:00:00.000000Z"


def test_report_reads_the_env_ledger(tmp_path, make_trial):
    import json

    from mpreg.ledger.store import Ledger

    url = f"sqlite:///{tmp_path / 'env.db'}"
    with Ledger.init(url) as lg:
        lg.append_trials([make_trial(seed=i) for i in range(2)])
    r = CliRunner().invoke(app, ["report", "-f", "json"], env={LEDGER_ENV: url})
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["scope"]["recorded"] == 2
    r = CliRunner().invoke(app, ["report", "--paper", "-f", "json"], env={LEDGER_ENV: url})
    assert r.exit_code == 0, r.output
