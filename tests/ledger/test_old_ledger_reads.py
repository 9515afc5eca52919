"""Every read command on a copy of each committed older-schema ledger (``fixtures/schemaN.db``,
written by that schema's own code): it answers as it does on an upgraded copy of the same
file, never with a database error, and leaves the file's bytes as they were. Such reads go
through a migrated in-memory copy (``migrations.migrated_copy``); a read that holds one
connection while it takes another (``report``'s scope reading the protocols) failed there with
"cannot start a transaction within a transaction" while the copy was one shared connection."""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mpreg.cli.main import app
from mpreg.ledger.store import Ledger

FIXTURES = Path(__file__).parent / "fixtures"
OLD = (1, 2, 3, 4, 5, 6)

# the fixtures' locked protocol text is "old protocol text\n" (make_old_ledger.py), not TOML:
# the commands that need the protocol's content refuse it, on an upgraded copy just the same
NEEDS_PROTOCOL = "protocol is not valid TOML"
READS: list[tuple[tuple[str, ...], int, str | None]] = [
    (("ledger", "trials"), 0, None),
    (("ledger", "trials", "--format", "json"), 0, None),
    (("ledger", "corrections"), 0, None),
    (("ledger", "summary", "--format", "csv"), 0, None),
    (("ledger", "head", "--all"), 0, None),
    (("ledger", "verify"), 0, None),
    (("ledger", "export"), 0, None),
    (("report", "--all-trials", "--format", "json"), 0, None),
    (("report", "--format", "json"), 2, NEEDS_PROTOCOL),
    (("replicate", "check", "--format", "json"), 1, NEEDS_PROTOCOL),  # exit 1: a violation
    (("replicate", "status"), 2, NEEDS_PROTOCOL),
    (("replicate", "verdict"), 1, "protocol violation"),
    (("replicate", "verdict", "--allow-deviations"), 2, NEEDS_PROTOCOL),
    (("replicate", "export"), 2, NEEDS_PROTOCOL),
]


def _digest(folder: Path) -> dict[str, str]:
    """Each .db file's bytes and any write-ahead log that is not empty (a reader of a WAL
    ledger leaves an empty -wal and a -shm index: no data)."""
    return {
        p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())
        if p.suffix == ".db" or (p.name.endswith("-wal") and p.stat().st_size)
    }  # fmt: skip


def _run(args: tuple[str, ...], url: str) -> tuple[int, str, str]:
    """Exit code, stdout and stderr of one command, the ledger's URL written as LEDGER."""
    res = CliRunner().invoke(app, [*args, "--ledger", url])
    return res.exit_code, res.stdout.replace(url, "LEDGER"), res.stderr.replace(url, "LEDGER")


@pytest.mark.parametrize("version", OLD)
def test_every_read_command_reads_an_old_ledger_without_writing_it(tmp_path, version):
    old_dir, new_dir = tmp_path / "old", tmp_path / "upgraded"
    for d in (old_dir, new_dir):
        d.mkdir()
        shutil.copy(FIXTURES / f"schema{version}.db", d / "ledger.db")
    old, new = f"sqlite:///{old_dir / 'ledger.db'}", f"sqlite:///{new_dir / 'ledger.db'}"
    assert Ledger.upgrade(new)[0] == version
    before = _digest(old_dir)
    for args, code, says in READS:
        got, want = _run(args, old), _run(args, new)
        assert "database error" not in got[2] and "Traceback" not in got[1] + got[2], (args, got)
        assert got[0] == code, (args, got)
        if says:
            assert says in got[1] + got[2], (args, got)
        # an old ledger read through its migrated copy answers as its upgraded copy does
        assert got[:2] == want[:2], (args, got, want)
        assert _digest(old_dir) == before, args  # not a byte written, nothing migrated


@pytest.mark.parametrize("version", OLD)
def test_a_read_may_hold_two_connections_to_a_migrated_copy(tmp_path, version):
    """The root cause itself: two connections open at once on the in-memory copy, each in its
    own read transaction (they were one SQLite connection: the second BEGIN failed)."""
    path = tmp_path / "ledger.db"
    shutil.copy(FIXTURES / f"schema{version}.db", path)
    with Ledger.open(f"sqlite:///{path}", read_only=True) as lg:
        assert lg.upgraded_from == version
        with lg.engine.connect() as a:
            n = a.exec_driver_sql("SELECT COUNT(*) FROM trials").scalar()
            with lg.engine.connect() as b:
                assert b.exec_driver_sql("SELECT COUNT(*) FROM trials").scalar() == n == 6
                assert len(lg.protocols()) == 1  # a third, from the ledger's own API
            assert a.exec_driver_sql("SELECT COUNT(*) FROM corrections").scalar() == 2
