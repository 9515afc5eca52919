"""A ledger on a real read-only mount (``mount --bind`` then ``remount,ro``: needs root, as in
CI's container) (issue 22, cause 7): every read command gives, byte for byte, what it gives on
a writable copy, for ledgers of schema 6, 4 and 2; write commands fail in one line naming the
read-only file system. (The chmod + unprivileged-user variant: test_faults.py.)"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mpreg.cli.main import app
from mpreg.data import data_path
from mpreg.ledger.store import Ledger

SAMPLE = str(data_path("sample", "sample_trials.csv"))
SMOKE = str(data_path("protocols", "smoke.toml"))


def cli(*args: str):
    return CliRunner().invoke(app, list(args))


def _mount_ro(src: Path, mnt: Path) -> None:
    for cmd in (["mount", "--bind", str(src), str(mnt)],
                ["mount", "-o", "remount,bind,ro", str(mnt)]):  # fmt: skip
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            subprocess.run(["umount", str(mnt)], capture_output=True)
            pytest.skip(f"a read-only bind mount needs root and CAP_SYS_ADMIN: {proc.stderr}")


@pytest.fixture
def ro_media(tmp_path, make_version):
    """(writable copy URL, read-only-mounted URL) of one ledger per schema version asked."""
    mounted: list[Path] = []

    def make(version: int) -> tuple[str, str]:
        src, mnt, rw = (tmp_path / f"{k}{version}" for k in ("src", "mnt", "rw"))
        for d in (src, mnt, rw):
            d.mkdir()
        url = f"sqlite:///{src / 'l.db'}"
        for args in (["replicate", "init", SMOKE], ["replicate", "schedule"],
                     ["ledger", "import", SAMPLE]):  # fmt: skip
            res = cli(*args, "--ledger", url)
            assert res.exit_code == 0, res.output
        cli("ledger", "correct", "3", "--exclude", "--reason", "r", "--operator", "o",
            "--ledger", url)  # fmt: skip
        if version < 6:
            with Ledger.open(url) as lg:
                make_version(lg, version)
        shutil.copy(src / "l.db", rw / "l.db")
        assert sorted(p.name for p in src.iterdir()) == ["l.db"]  # no -wal left
        _mount_ro(src, mnt)
        mounted.append(mnt)
        return f"sqlite:///{rw / 'l.db'}", f"sqlite:///{mnt / 'l.db'}"

    yield make
    for mnt in mounted:
        subprocess.run(["umount", str(mnt)], capture_output=True)


READS = [
    ["ledger", "verify"], ["ledger", "head", "--all"], ["ledger", "summary", "--format", "json"],
    ["ledger", "trials", "--format", "csv"], ["ledger", "corrections", "--format", "json"],
    ["ledger", "export"], ["replicate", "status", "--format", "json"],
    ["replicate", "check", "--format", "json"], ["replicate", "verdict", "--format", "json"],
    ["report", "--format", "json"],
]  # fmt: skip
WRITES = [
    ["ledger", "import", SAMPLE], ["ledger", "init"], ["ledger", "upgrade"],
    ["ledger", "correct", "1", "--exclude", "--reason", "r", "--operator", "o"],
]  # fmt: skip


@pytest.mark.parametrize("version", [6, 4, 2])
def test_read_commands_on_a_read_only_mount(ro_media, version):
    rw, ro = ro_media(version)
    for args in READS:
        want, got = cli(*args, "--ledger", rw), cli(*args, "--ledger", ro)
        assert "cannot open" not in got.stderr, (args, got.stderr)
        assert got.exit_code == want.exit_code and got.stdout == want.stdout.replace(rw, ro), (
            args, got.stderr,
        )  # fmt: skip
        assert got.exception is None or isinstance(got.exception, SystemExit), args
    for args in WRITES[: 1 if version < 6 else None]:
        res = cli(*args, "--ledger", ro)
        assert res.exit_code == 2 and res.stderr.count("\n") == 1, (args, res.output)
        assert "read-only file system" in res.stderr, (args, res.stderr)
