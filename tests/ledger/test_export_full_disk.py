"""An export onto a full disk (issue 22, cause 8b: it named no file and left a 0-byte CSV):
a real small tmpfs as root; the error names the file, and nothing is left there, neither a
partial export nor a temporary file; an earlier export at that path is kept whole."""

from __future__ import annotations

import subprocess

import pytest
from typer.testing import CliRunner

from mpreg.cli.main import app
from mpreg.ledger.store import Ledger


@pytest.fixture
def small_disk(tmp_path):
    mnt = tmp_path / "disk"
    mnt.mkdir()
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mnt)],
                          capture_output=True, text=True)  # fmt: skip
    if proc.returncode != 0:
        pytest.skip(f"a small tmpfs needs root and CAP_SYS_ADMIN: {proc.stderr}")
    yield mnt
    subprocess.run(["umount", str(mnt)], capture_output=True)


@pytest.mark.parametrize("fmt", ["csv", "json"])
def test_export_onto_a_full_disk(sqlite_url, make_trial, small_disk, fmt):
    with Ledger.init(sqlite_url) as lg:
        lg.append_trials([make_trial(seed=i, note="n" * 2_000) for i in range(60)])
    out = small_disk / f"trials.{fmt}"
    out.write_text("an earlier export\n")
    res = CliRunner().invoke(app, ["ledger", "export", "--format", fmt, "--out", str(out),
                                   "--ledger", sqlite_url])  # fmt: skip
    assert res.exit_code == 2 and res.stderr.count("\n") == 1, res.output
    assert str(out) in res.stderr and "No space left" in res.stderr, res.stderr
    assert sorted(p.name for p in small_disk.iterdir()) == [out.name]  # no temporary left
    assert out.read_text() == "an earlier export\n"
    tiny = sqlite_url.replace("ledger.db", "tiny.db")  # what fits is written whole
    with Ledger.init(tiny) as lg:
        lg.append_trials([make_trial(seed=i) for i in range(2)])
    res = CliRunner().invoke(
        app, ["ledger", "export", "--format", fmt, "--out", str(out), "--ledger", tiny]
    )
    assert res.exit_code == 0, res.output
    assert out.read_text().count("seen") == 2 and sorted(p.name for p in small_disk.iterdir()) == [
        out.name
    ]
