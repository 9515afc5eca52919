"""Faults a ledger meets, really produced: a damaged file, a write lock held past the busy
timeout, a full disk, a refused constraint, bad URLs and a read-only medium. Each reaches the
user as one line naming the cause (exit 2; `verify` exits 1 on a damaged file), from every
command, and the ledger is left as it was."""

from __future__ import annotations

import csv
import hashlib
import json
import os
import shutil
import sqlite3
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import pytest
from sqlalchemy import event
from sqlalchemy.engine import Engine
from typer.testing import CliRunner

from mpreg.cli.main import app
from mpreg.data import data_path
from mpreg.ledger.errors import (
    ConstraintError,
    CorruptLedgerError,
    LedgerError,
    LedgerURLError,
    LockedError,
    ReadOnlyLedgerError,
    StorageError,
)
from mpreg.ledger.store import Ledger

runner = CliRunner()
SAMPLE = data_path("sample", "sample_trials.csv")
PROTOCOL = data_path("protocols", "smoke.toml")


def cli(*args: str):
    return runner.invoke(app, [str(a) for a in args])


def one_line(res, code: int, *words: str) -> None:
    """Exit ``code``, exactly one line on stderr containing ``words``, no traceback."""
    assert res.exit_code == code, (res.exit_code, res.output, repr(res.exception))
    assert res.stderr.count("\n") == 1 and "Traceback" not in res.output, res.stderr
    assert res.stderr.startswith("mpreg: "), res.stderr
    for w in words:
        assert w in res.stderr.lower(), res.stderr


def sample_ledger(tmp_path: Path) -> tuple[str, Path]:
    path = tmp_path / "l.db"
    url = f"sqlite:///{path}"
    assert cli("ledger", "init", "--ledger", url).exit_code == 0
    assert cli("ledger", "import", SAMPLE, "--ledger", url).exit_code == 0
    return url, path


def raw_head(path: Path) -> tuple[int, str]:
    """Trial count and last hash read with plain sqlite3 (no mpreg code involved)."""
    con = sqlite3.connect(path)
    try:
        n = con.execute("SELECT count(*) FROM trials").fetchone()[0]
        h = con.execute("SELECT hash FROM trials ORDER BY id DESC LIMIT 1").fetchone()[0]
    finally:
        con.close()
    return n, h


# --------------------------------------------------------------------------- ledger URLs
@pytest.mark.parametrize(
    ("url", "words"),
    [
        ("", ("empty",)),
        ("sqlite:///:memory:", ("in-memory",)),
        ("sqlite://", ("in-memory",)),
        ("not a url", ("not a valid ledger url",)),
        ("postgresql+psycopg://u@localhost:port/db", ("not a valid ledger url",)),
        ("mysql://x/y", ("unsupported ledger backend",)),
    ],
)
@pytest.mark.parametrize(
    "command",
    [("ledger", "init"), ("ledger", "head"), ("ledger", "verify"), ("replicate", "check"),
     ("report",)],
)  # fmt: skip
def test_bad_ledger_url_is_one_line(tmp_path, monkeypatch, url, words, command):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MPREG_LEDGER", raising=False)
    one_line(cli(*command, "--ledger", url), 2, *words)
    assert list(tmp_path.iterdir()) == []  # no default ledger created in its place


@pytest.mark.parametrize("url", ["", "sqlite:///:memory:", "sqlite://", "sqlite:///x?mode=memory"])
def test_api_refuses_empty_and_in_memory_urls(url):
    with pytest.raises(LedgerURLError):
        Ledger.init(url)


# ----------------------------------------------------------------------- a damaged file
def damage_page(path: Path, object_name: str) -> None:
    """Overwrite the b-tree header of ``object_name``'s root page (a real damaged file)."""
    con = sqlite3.connect(path)
    page_size = con.execute("PRAGMA page_size").fetchone()[0]
    (root,) = con.execute(
        "SELECT rootpage FROM sqlite_master WHERE name = ?", (object_name,)
    ).fetchone()
    con.close()
    assert not Path(f"{path}-wal").exists()  # closed cleanly: everything is in the file
    with path.open("r+b") as f:
        f.seek((root - 1) * page_size)
        f.write(b"\xff" * 8)


def test_verify_finds_a_damaged_index(tmp_path):
    """The chains read fine (no index is used), only SQLite's integrity check sees it."""
    url, path = sample_ledger(tmp_path)
    damage_page(path, "ix_trials_setting_condition")
    res = cli("ledger", "verify", "--ledger", url)
    assert res.exit_code == 1 and "damaged" in res.stderr, res.output
    assert res.stderr.count("\n") == 1
    with Ledger.open(url, read_only=True) as lg:
        vr = lg.verify()
    assert not vr.ok and vr.kind == "file" and "damaged" in vr.message


def test_writes_into_a_damaged_ledger_are_refused(tmp_path, make_trial):
    url, path = sample_ledger(tmp_path)
    damage_page(path, "ix_trials_setting_condition")
    before = raw_head(path)
    with Ledger.open(url) as lg:
        with pytest.raises(CorruptLedgerError, match="damaged"):
            lg.append_trial(make_trial())
    one_line(cli("ledger", "correct", "1", "--exclude", "--reason", "r", "--operator", "o",
                 "--ledger", url), 2, "damaged")  # fmt: skip
    one_line(cli("ledger", "import", SAMPLE, "--allow-duplicates", "--ledger", url), 2, "damaged")
    assert raw_head(path) == before


@pytest.mark.parametrize(
    ("command", "code"),
    [
        (("ledger", "head"), 2),
        (("ledger", "summary"), 2),
        (("ledger", "trials"), 2),
        (("ledger", "export"), 2),
        (("ledger", "verify"), 1),
        (("ledger", "import", SAMPLE), 2),
        (("ledger", "correct", "1", "--exclude", "--reason", "r", "--operator", "o"), 2),
        (("report", "--format", "json"), 2),
        (("replicate", "init", PROTOCOL), 2),
    ],
)
def test_damaged_trials_table_is_one_line_from_every_command(tmp_path, command, code):
    url, path = sample_ledger(tmp_path)
    damage_page(path, "trials")
    one_line(cli(*command, "--ledger", url), code, "damaged")


# ------------------------------------------------------------------ a held write lock
def hold_write_lock(path: Path) -> sqlite3.Connection:
    con = sqlite3.connect(path, isolation_level=None)
    con.execute("BEGIN IMMEDIATE")
    return con


@pytest.mark.parametrize(
    "command",
    [
        ("ledger", "import", SAMPLE, "--allow-duplicates"),  # the sample is in it already
        ("ledger", "correct", "1", "--exclude", "--reason", "r", "--operator", "o"),
        ("replicate", "init", PROTOCOL),
    ],
)
def test_lock_held_past_busy_timeout_is_one_line(tmp_path, monkeypatch, command):
    url, path = sample_ledger(tmp_path)
    before = raw_head(path)
    monkeypatch.setenv("MPREG_BUSY_TIMEOUT", "0.2")
    holder = hold_write_lock(path)
    try:
        res = cli(*command, "--ledger", url)
        assert cli("ledger", "head", "--ledger", url).exit_code == 0  # readers never wait
    finally:
        holder.rollback()
        holder.close()
    one_line(res, 2, "locked", "retry")
    assert raw_head(path) == before
    assert cli("ledger", "verify", "--ledger", url).exit_code == 0


def test_verify_does_not_wait_out_a_writer(tmp_path):
    """verify's refusal probe needs the write lock; behind a long write it gives up after a
    short wait (the trigger definitions, already checked, are SQLite's whole guard)."""
    url, path = sample_ledger(tmp_path)
    holder = hold_write_lock(path)
    try:
        t0 = time.monotonic()
        res = cli("ledger", "verify", "--ledger", url)
        waited = time.monotonic() - t0
    finally:
        holder.close()
    assert res.exit_code == 0 and res.stdout.startswith("ok 100:"), res.output
    assert 1.5 < waited < 30, waited


def test_api_raises_locked_error(tmp_path, monkeypatch, make_trial):
    monkeypatch.setenv("MPREG_BUSY_TIMEOUT", "0.1")
    url, path = sample_ledger(tmp_path)
    with Ledger.open(url) as lg:
        holder = hold_write_lock(path)
        try:
            with pytest.raises(LockedError, match="locked"):
                lg.append_trial(make_trial())
        finally:
            holder.close()
        lg.append_trial(make_trial())  # once released, the same ledger writes again
        assert lg.verify().ok and lg.count() == 101


def test_bad_busy_timeout_is_refused(tmp_path, monkeypatch):
    url, _ = sample_ledger(tmp_path)
    monkeypatch.setenv("MPREG_BUSY_TIMEOUT", "soon")
    one_line(cli("ledger", "head", "--ledger", url), 2, "mpreg_busy_timeout")


# ------------------------------------------------------------------------- a full disk
def cap_growth(dbapi_conn, _record) -> None:
    """SQLite's own size limit at the file's current size: the next page is 'disk full'."""
    if isinstance(dbapi_conn, sqlite3.Connection):
        pages = dbapi_conn.execute("PRAGMA page_count").fetchone()[0]
        dbapi_conn.execute(f"PRAGMA max_page_count = {pages}")


def big_csv(path: Path, rows: int = 1500) -> Path:
    with SAMPLE.open() as f:
        reader = csv.DictReader(f)
        fields, first = reader.fieldnames, next(reader)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        for i in range(rows):
            w.writerow({**first, "seed": 50_000 + i, "note": "n" * 1500})
    return path


def test_disk_full_is_one_line_and_writes_nothing(tmp_path):
    url, path = sample_ledger(tmp_path)
    before = raw_head(path)
    csv_path = big_csv(tmp_path / "big.csv")
    event.listen(Engine, "connect", cap_growth)
    try:
        res = cli("ledger", "import", csv_path, "--ledger", url)
    finally:
        event.remove(Engine, "connect", cap_growth)
    one_line(res, 2, "disk full", "nothing was written")
    assert raw_head(path) == before
    assert cli("ledger", "verify", "--ledger", url).exit_code == 0
    # with room again, the same import succeeds
    assert cli("ledger", "import", csv_path, "--ledger", url).exit_code == 0
    assert raw_head(path)[0] == before[0] + 1500


def test_api_raises_storage_error_when_full(tmp_path, make_trial):
    url, path = sample_ledger(tmp_path)
    with Ledger.open(url) as lg:
        with lg.engine.connect() as conn:  # the pooled connection the writes will use
            pages = conn.exec_driver_sql("PRAGMA page_count").scalar()
            conn.exec_driver_sql(f"PRAGMA max_page_count = {pages}")
        head = lg.head()
        with pytest.raises(StorageError, match="disk full"):
            lg.append_trials([make_trial(seed=i, note="x" * 2000) for i in range(400)])
        assert lg.head() == head and lg.verify().ok


# ------------------------------------------------------------------------ an I/O error
# A file the kernel refuses to read (read(2) fails with EINVAL): SQLite's SQLITE_IOERR_READ.
UNREADABLE = "/proc/self/clear_refs"


@pytest.mark.parametrize(
    "command", [("ledger", "head"), ("ledger", "verify"), ("ledger", "import", SAMPLE)]
)
def test_io_error_is_one_line(command):
    assert Path(UNREADABLE).exists()
    one_line(cli(*command, "--ledger", f"sqlite:///{UNREADABLE}"), 2, "i/o error", "check the disk")


def test_api_raises_storage_error_on_io_error():
    with pytest.raises(StorageError, match="I/O error"):
        Ledger.open(f"sqlite:///{UNREADABLE}")


def test_unreachable_server_is_one_line():
    """Nothing listens on port 1: the driver's connection error, in one line (and the
    password in the URL is not printed)."""
    res = cli("ledger", "head", "--ledger", "postgresql+psycopg://mpreg:s3cret@127.0.0.1:1/none")
    one_line(res, 2)
    assert "cannot reach" in res.stderr or "needs the driver" in res.stderr, res.stderr
    assert "s3cret" not in res.stderr


# ---------------------------------------------------------------- refused constraints
def test_constraint_failure_is_a_ledger_error(ledger_url, make_trial):
    """A trial naming a slot that does not exist: the database's foreign key refuses it."""
    with Ledger.init(ledger_url) as lg:
        lg.append_trial(make_trial())
        head = lg.head()
        with pytest.raises(LedgerError) as info:
            lg.append_trial(make_trial(seed=2, slot_id=999))
        assert isinstance(info.value, (ConstraintError, LedgerError))
        assert "\n" not in str(info.value)
        assert lg.head() == head and lg.verify().ok


# ------------------------------------------------------------------- a read-only medium
READER = textwrap.dedent("""
    import json, os, shutil, sys, tempfile
    from typer.testing import CliRunner
    from mpreg.cli.main import app
    import sqlite3, mpreg.ledger.migrations, sqlalchemy.pool
    commands, url = json.loads(sys.argv[1]), sys.argv[2]

    def run(cmds):
        return [[r.exit_code, r.stdout, r.stderr, repr(r.exception)]
                for r in (CliRunner().invoke(app, a) for a in cmds)]

    if os.geteuid() == 0:  # root ignores file modes: read as an unprivileged user, after a
        scratch = tempfile.mkdtemp()  # warm-up on a writable copy has imported every module
        copy = os.path.join(scratch, "copy.db")
        shutil.copy(url[len("sqlite:///"):], copy)
        run([["sqlite:///" + copy if x == url else x for x in a] for a in commands])
        shutil.rmtree(scratch)
        os.setgroups([])
        os.setgid(65534)
        os.setuid(65534)
    print(json.dumps(run(commands)))
""")


def run_unprivileged(commands: list[list[str]], url: str) -> list[list]:
    """Run CLI commands in a process that cannot write the ledger's file or folder."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, "-c", READER, json.dumps(commands), url],
        capture_output=True, text=True, env=env, timeout=300, cwd="/",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


@pytest.fixture
def read_only_ledger():
    """A ledger (the sample trials, one correction) in a folder nobody may write to."""
    folder = Path(tempfile.mkdtemp(prefix="mpreg-ro-"))
    folder.chmod(0o755)
    path = folder / "l.db"
    url = f"sqlite:///{path}"
    assert cli("ledger", "init", "--ledger", url).exit_code == 0
    assert cli("ledger", "import", SAMPLE, "--ledger", url).exit_code == 0
    cli("ledger", "correct", "3", "--exclude", "--reason", "r", "--operator", "o", "--ledger", url)
    quoted = cli("ledger", "head", "--ledger", url).stdout.strip()
    path.chmod(0o444)
    folder.chmod(0o555)
    try:
        yield url, path, quoted
    finally:
        folder.chmod(0o755)
        shutil.rmtree(folder)


def _digest(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


def test_read_commands_work_on_a_read_only_medium(read_only_ledger):
    url, path, quoted = read_only_ledger
    before = _digest(path.parent)
    res = run_unprivileged([
        ["ledger", "head", "--ledger", url],
        ["ledger", "verify", "--ledger", url, "--expect", quoted],
        ["ledger", "summary", "--format", "json", "--ledger", url],
        ["ledger", "trials", "--format", "csv", "--ledger", url],
        ["ledger", "corrections", "--format", "json", "--ledger", url],
        ["ledger", "export", "--ledger", url],
        ["ledger", "correct", "1", "--exclude", "--reason", "r", "--operator", "o",
         "--ledger", url],
        ["report", "--format", "json", "--ledger", url],
    ], url)  # fmt: skip
    for code, _out, err, exc in res[:6] + res[7:]:
        assert code == 0, (err, exc)
    assert sum(s["trials"] for s in json.loads(res[7][1])["settings"]) == 99
    assert res[0][1].strip() == quoted
    assert res[1][1].strip() == f"ok {quoted}"
    assert sum(r["trials"] for r in json.loads(res[2][1])) == 99
    assert len(res[5][1].strip().splitlines()) == 101
    code, _, err, _ = res[6]  # a write is refused in one line
    assert code == 2 and err.count("\n") == 1 and "read-only" in err, err
    assert _digest(path.parent) == before  # not a byte written, no -wal or -shm left


def test_older_ledger_read_only_is_migrated_in_memory(read_only_ledger, make_version):
    """A ledger from before the checkpoints' chain, on a read-only medium: read commands
    migrate a private copy; the file stays as it was, at its old version."""
    url, path, quoted = read_only_ledger
    path.parent.chmod(0o755)
    path.chmod(0o644)
    with Ledger.open(url) as lg:
        make_version(lg, 4)
    path.chmod(0o444)
    path.parent.chmod(0o555)
    before = _digest(path.parent)
    res = run_unprivileged([["ledger", "head", "--ledger", url],
                            ["ledger", "verify", "--ledger", url, "--expect", quoted]],
                           url)  # fmt: skip
    assert [r[0] for r in res] == [0, 0], res
    assert res[0][1].strip() == quoted and res[1][1].strip() == f"ok {quoted}"
    assert _digest(path.parent) == before


def test_api_read_only_refuses_writes(tmp_path, make_trial):
    url, path = sample_ledger(tmp_path)
    before = raw_head(path)
    with Ledger.open(url, read_only=True) as lg:
        assert lg.head() == before and lg.verify().ok
        with pytest.raises(ReadOnlyLedgerError):
            lg.append_trial(make_trial())
    assert raw_head(path) == before


def test_read_only_session_on_every_backend(ledger_url, make_trial):
    """Opened read-only, the database itself refuses a write (not only mpreg's check)."""
    with Ledger.init(ledger_url) as lg:
        lg.append_trial(make_trial())
        head = lg.head()
    with Ledger.open(ledger_url, read_only=True) as lg:
        assert lg.head() == head and lg.verify().ok
        with pytest.raises(ReadOnlyLedgerError):
            lg.append_trial(make_trial(seed=2))
        with pytest.raises(Exception) as info:  # straight to the database, past the API
            with lg.engine.begin() as conn:
                conn.exec_driver_sql("INSERT INTO ledger_meta VALUES ('x', 'y')")
        from mpreg.ledger.errors import database_error

        assert isinstance(database_error(info.value), ReadOnlyLedgerError), info.value
    with Ledger.open(ledger_url) as lg:
        assert lg.head() == head and "x" not in lg.meta()
