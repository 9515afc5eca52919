"""Ledgers written by the code of every earlier schema version (``fixtures/schemaN.db``, made by
``fixtures/make_old_ledger.py`` from git history): today's code reads them without writing a
byte, refuses to write them until they are upgraded, upgrades them only explicitly and only
once they verify, and keeps every trial's and correction's hash and the head. A forged schema
version (the structure of one version, the number of another) is refused, not migrated."""

from __future__ import annotations

import hashlib
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mpreg.cli.main import app
from mpreg.data import data_path
from mpreg.ledger import schema as S
from mpreg.ledger.errors import OutdatedLedgerError, UnverifiedLedgerError
from mpreg.ledger.store import Ledger

FIXTURES = Path(__file__).parent / "fixtures"
OLD = (1, 2, 3, 4, 5, 6)


def _copy(tmp_path: Path, version: int) -> tuple[str, Path]:
    path = tmp_path / f"schema{version}.db"
    shutil.copy(FIXTURES / f"schema{version}.db", path)
    return f"sqlite:///{path}", path


def _digest(folder: Path) -> dict[str, str]:
    """The ledger files' content: each .db file's bytes, and any write-ahead log that is not
    empty (a reader of a WAL ledger leaves an empty -wal and a -shm index: no data)."""
    return {
        p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())
        if p.suffix == ".db" or (p.name.endswith("-wal") and p.stat().st_size)
    }  # fmt: skip


def _raw(path: Path, sql: str) -> list[tuple]:
    con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        return con.execute(sql).fetchall()
    finally:
        con.close()


def _hashes(path: Path, version: int) -> dict[str, list[tuple]]:
    out = {"trials": _raw(path, "SELECT id, prev_hash, hash FROM trials ORDER BY id")}
    if version >= 2:
        out["corrections"] = _raw(path, "SELECT id, prev_hash, hash FROM corrections ORDER BY id")
    return out


def cli(*args: str):
    return CliRunner().invoke(app, list(args))


@pytest.mark.parametrize("version", OLD)
def test_old_ledger_is_read_without_writing(tmp_path, version):
    url, path = _copy(tmp_path, version)
    before = _digest(tmp_path)
    (n, h), = _raw(path, "SELECT count(*), (SELECT hash FROM trials ORDER BY id DESC LIMIT 1) "
                         "FROM trials")  # fmt: skip
    with Ledger.open(url, read_only=True) as lg:
        assert lg.head() == (n, h)
        assert lg.verify().ok
        assert len(lg.trials()) == 6 and lg.summary()[0]["excluded"] == 1
    res = cli("ledger", "verify", "--ledger", url)
    assert res.exit_code == 0 and res.stdout.startswith(f"ok {n}:{h}"), res.output
    assert cli("ledger", "head", "--ledger", url).stdout.startswith(f"{n}:{h}")
    assert _digest(tmp_path) == before  # verify and reads wrote nothing, migrated nothing
    assert _raw(path, "SELECT value FROM ledger_meta WHERE key = 'schema_version'") == [
        (str(version),)
    ]


@pytest.mark.parametrize("version", OLD)
def test_old_ledger_is_upgraded_only_explicitly_keeping_every_hash(tmp_path, version, make_trial):
    url, path = _copy(tmp_path, version)
    before, hashes = _digest(tmp_path), _hashes(path, version)
    with pytest.raises(OutdatedLedgerError, match="mpreg ledger upgrade"):
        Ledger.open(url)  # a write command: refused, the file untouched
    res = cli("ledger", "import", str(data_path("sample", "sample_trials.csv")), "--ledger", url)
    assert res.exit_code == 2 and "mpreg ledger upgrade" in res.stderr, res.output
    res = cli("ledger", "init", "--ledger", url)
    assert res.exit_code == 2 and "mpreg ledger upgrade" in res.stderr, res.output
    assert _digest(tmp_path) == before
    res = cli("ledger", "upgrade", "--ledger", url)
    assert res.exit_code == 0, res.output
    assert f"from schema version {version} to {S.SCHEMA_VERSION}" in res.stderr
    assert _hashes(path, version) == hashes  # every trial and correction hash, and the heads
    with Ledger.open(url) as lg:
        assert lg.meta()["schema_version"] == str(S.SCHEMA_VERSION)
        assert lg.verify().ok
        quoted = lg.head_lines()
        if version == 1:  # corrections gain a chain equal to the one version 2 writes
            assert all(c["hash"] for c in lg.corrections())
        lg.append_trial(make_trial(seed=99))
        assert lg.verify(expect=quoted).ok
    res = cli("ledger", "upgrade", "--ledger", url)  # again: nothing to do
    assert res.exit_code == 0 and "nothing to do" in res.stderr


def test_helper_strips_a_ledger_to_the_old_codes_structure(tmp_path, make_version):
    """``make_version`` (conftest; used for PostgreSQL) gives the tables, columns and
    triggers the old code itself wrote."""

    def structure(path: Path) -> set:
        rows = _raw(path, "SELECT type, name, tbl_name FROM sqlite_master "
                          "WHERE name NOT LIKE 'sqlite_%'")  # fmt: skip
        cols = {(t, c[1]) for (_, t, _) in rows if _ == "table"
                for c in _raw(path, f"PRAGMA table_info({t})")}  # fmt: skip
        return set(rows) | cols

    for version in OLD:
        url = f"sqlite:///{tmp_path / f'made{version}.db'}"
        with Ledger.init(url) as lg:
            make_version(lg, version)
        assert structure(tmp_path / f"made{version}.db") == structure(
            FIXTURES / f"schema{version}.db"
        ), version


def _swap_checkpoints_raw(path: Path) -> None:
    """Swap two checkpoints' sha256 behind the triggers, with plain sqlite3 (a hostile user)."""
    con = sqlite3.connect(path)
    ((sql_u,),) = con.execute("SELECT sql FROM sqlite_master WHERE name = 'checkpoints_no_update'")
    con.execute("DROP TRIGGER checkpoints_no_update")
    a, b = (r[0] for r in con.execute("SELECT sha256 FROM checkpoints ORDER BY id"))
    con.execute("UPDATE checkpoints SET sha256 = ? WHERE id = 1", ("0" * 64,))
    con.execute("UPDATE checkpoints SET sha256 = ? WHERE id = 2", (a,))
    con.execute("UPDATE checkpoints SET sha256 = ? WHERE id = 1", (b,))
    con.execute(sql_u)
    con.commit()
    con.close()


def _set_version(path: Path, version: int) -> None:
    con = sqlite3.connect(path)
    con.execute("UPDATE ledger_meta SET value = ? WHERE key = 'schema_version'", (str(version),))
    con.commit()
    con.close()


@pytest.mark.parametrize("forged", [1, 2, 3, 4])
def test_forged_schema_version_does_not_launder_tampering(tmp_path, forged):
    """Cause 2: swap two checkpoints' sha256 (verify catches it), then declare an older
    version: verify still fails and writes nothing; upgrade refuses and changes nothing;
    reads refuse rather than read a copy re-chained over the tampering."""
    url, path = _copy(tmp_path, 5)
    with Ledger.open(url, read_only=True) as lg:
        ck_head = lg.head_lines()[3]
    Ledger.upgrade(url)
    _swap_checkpoints_raw(path)
    res = cli("ledger", "verify", "--ledger", url)
    assert res.exit_code == 1 and "checkpoint" in res.stderr, res.output
    _set_version(path, forged)
    before = _digest(tmp_path)
    for _ in range(2):
        res = cli("ledger", "verify", "--ledger", url)
        assert res.exit_code == 1 and "FAILED" in res.stderr, res.output
        assert "version number was altered" in res.stderr, res.stderr
    res = cli("ledger", "upgrade", "--ledger", url)
    assert res.exit_code != 0 and "does not verify" in res.stderr, res.output
    with pytest.raises(UnverifiedLedgerError):
        Ledger.open(url, read_only=True)
    assert _digest(tmp_path) == before
    # put the number back: the swap is still there to be found
    _set_version(path, S.SCHEMA_VERSION)
    res = cli("ledger", "verify", "--ledger", url, "--expect", ck_head)
    assert res.exit_code == 1 and "checkpoint" in res.stderr, res.output


def test_forged_structure_is_caught_by_a_quoted_head(tmp_path):
    """What the chain alone cannot see: a checkpoint swapped in a version-4 ledger (which had
    no checkpoints' chain) before its upgrade is chained as found; the checkpoints' head
    quoted before catches it (README: guarantees)."""
    url, path = _copy(tmp_path, 4)
    good = tmp_path / "good.db"
    shutil.copy(path, good)
    Ledger.upgrade(f"sqlite:///{good}")
    with Ledger.open(f"sqlite:///{good}", read_only=True) as lg:
        quoted = lg.head_lines()
    _swap_checkpoints_raw(path)
    Ledger.upgrade(url)
    with Ledger.open(url, read_only=True) as lg:
        assert lg.verify().ok  # the chain alone: consistent
        res = lg.verify(expect=quoted)
        assert not res.ok and res.kind == "expect", res


UPGRADER = """
import sys
from typer.testing import CliRunner
from mpreg.cli.main import app
from mpreg.data import data_path
r = CliRunner().invoke(app, ["ledger", sys.argv[1], "--ledger", sys.argv[2]])
sys.stdout.write(f"{r.exit_code}|{r.stderr.strip()}")
"""


def test_concurrent_verify_and_upgrade_of_an_old_ledger(tmp_path):
    """Cause 8a: four processes at once (two verify, two upgrade) on a ledger that needs
    migrating: all succeed, the upgrade is applied once, the ledger verifies."""
    url, path = _copy(tmp_path, 3)
    hashes = _hashes(path, 3)
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", UPGRADER, cmd, url], stdout=subprocess.PIPE, text=True
        )  # fmt: skip
        for cmd in ("upgrade", "verify", "upgrade", "verify")
    ]
    outs = [p.communicate(timeout=300)[0] for p in procs]
    assert all(o.startswith("0|") for o in outs), outs
    assert sum("upgraded from schema version 3" in o for o in outs) == 1, outs
    assert _hashes(path, 3) == hashes
    with Ledger.open(url) as lg:
        assert lg.verify().ok and lg.meta()["schema_version"] == str(S.SCHEMA_VERSION)
