"""Full-fidelity, self-verifying archives of a ledger: what a study publishes for its audit.

An archive (``mpreg ledger export --archive FILE``) is one file:

    mpreg-ledger-archive/1\\n
    {manifest: canonical JSON on one line}\\n
    sha256:<hex of the two lines above and the database bytes>\\n
    <the ledger's SQLite database: SQLite's backup API, or a PostgreSQL ledger's rows copied>

The database carries every table, stored hash and timestamp, the protocol texts, the slots
and the checkpoint records; the manifest names its source (password masked), when it was
made, the library versions, the schema version, the database's size and sha256, and every
chain's head. Reading an archive checks the container first (header, canonical manifest,
the file's sha256, the database's size and sha256), so any edited byte is refused in one
line before SQLite sees the database; `verify_archive` then recomputes the chains and
compares them with the manifest's heads and with heads quoted elsewhere (``--expect-file``).
Readers (`opened_archive`) work on a private temporary copy: the archive is never written.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mpreg.ledger.errors import LedgerError, display_url

MAGIC = b"mpreg-ledger-archive/1\n"
FORMAT = "mpreg-ledger-archive/1"
MAX_MANIFEST_BYTES = 1 << 20


class ArchiveError(LedgerError):
    """An archive that cannot be read or does not verify (one line)."""


@dataclass(frozen=True)
class Archive:
    """An archive opened for reading: a temporary SQLite copy and the archive's manifest."""

    path: Path
    url: str  # sqlite:/// URL of the private temporary copy
    manifest: dict[str, Any]

    @property
    def source(self) -> str:
        """The ledger the archive was exported from, as outputs name it (password masked)."""
        return str(self.manifest["source"])


def _canonical(manifest: dict[str, Any]) -> bytes:
    """The manifest's one canonical serialisation (any other bytes are an edit)."""
    return json.dumps(manifest, sort_keys=True, separators=(",", ":"), ensure_ascii=True).encode()


def export_archive(url: str, path: str | Path, created_at: str | None = None) -> dict[str, Any]:
    """Write a self-verifying archive of the SQLite ledger at ``url`` to ``path`` (atomically:
    a temporary file, then a rename); returns the manifest. A ledger that does not verify is
    refused (an archive vouches for what it holds)."""
    import sqlite3
    from datetime import UTC, datetime

    from mpreg.ledger.store import Ledger
    from mpreg.ledger.version import library_versions

    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    with (
        Ledger.open_for_reading(url, verify=False) as lg,
        tempfile.TemporaryDirectory(dir=out.parent, prefix=".archive-") as tmp,
    ):
        res = lg.verify()
        if not res.ok:
            raise ArchiveError(
                f"ledger {lg.shown_url} does not verify ({res.message}); not archived"
            )
        heads = lg.head_lines()
        schema = lg.meta().get("schema_version")
        source = lg.shown_url
        db = Path(tmp) / "ledger.db"
        src = lg.location.path  # the URL as this open parsed it
        if src is None:  # PostgreSQL: every row of every table into a fresh SQLite ledger
            _copy_into_sqlite(lg, db)
            conn_dst = sqlite3.connect(db)
            try:
                conn_dst.execute("PRAGMA journal_mode=DELETE")
            finally:
                conn_dst.close()
        else:
            conn_src = sqlite3.connect(f"file:{src}?mode=ro", uri=True)
            conn_dst = sqlite3.connect(db)
            try:
                conn_src.backup(conn_dst)
                conn_dst.execute("PRAGMA journal_mode=DELETE")  # one self-contained file
            finally:
                conn_dst.close()
                conn_src.close()
        data = db.read_bytes()
        manifest = {
            "format": FORMAT,
            "source": source,
            "created_at": created_at or datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "libraries": library_versions(),
            "schema_version": schema,
            "heads": heads,
            "sqlite_bytes": len(data),
            "sqlite_sha256": hashlib.sha256(data).hexdigest(),
        }
        head = MAGIC + _canonical(manifest) + b"\n"
        digest = hashlib.sha256(head + data).hexdigest()
        part = Path(tmp) / "archive"
        with open(part, "wb") as f:
            f.write(head + f"sha256:{digest}\n".encode() + data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(part, out)
    return manifest


def _copy_into_sqlite(lg: Any, db: Path) -> None:
    """Copy every row of every table of a (PostgreSQL) ledger, as stored, into a new SQLite
    ledger of the same schema version; the copy must verify to the same heads."""
    from sqlalchemy import delete, select

    from mpreg.ledger import schema as S
    from mpreg.ledger.store import Ledger

    with Ledger.init(f"sqlite:///{db}") as dst, lg.engine.connect() as src:
        with dst.engine.begin() as conn:
            conn.execute(delete(S.ledger_meta))  # the source's own metadata, not the new file's
            for table in S.metadata.sorted_tables:
                order = list(table.primary_key.columns)
                rows = [dict(r) for r in src.execute(select(table).order_by(*order)).mappings()]
                if rows:
                    conn.execute(table.insert(), rows)
        copied = dst.head_lines()
    if copied != lg.head_lines():
        raise ArchiveError(
            f"ledger {display_url(lg.url)}: its SQLite copy does not reproduce its heads; "
            "not archived"
        )


def read_archive(path: str | Path) -> tuple[dict[str, Any], bytes]:
    """The manifest and database bytes of an archive whose container checks out; anything
    else (not an archive, truncated, any edited byte) raises ArchiveError in one line."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise ArchiveError(f"cannot read archive {p}: {exc.strerror or exc}") from None
    bad = f"archive {p} is edited or damaged"
    if not raw.startswith(MAGIC):
        raise ArchiveError(
            f"{p} is not an mpreg ledger archive (no {MAGIC.decode().strip()} header)"
        )
    end = raw.find(b"\n", len(MAGIC), len(MAGIC) + MAX_MANIFEST_BYTES)
    if end < 0:
        raise ArchiveError(f"{bad}: its manifest line is missing or truncated")
    line = raw[len(MAGIC) : end]
    try:
        manifest = json.loads(line)
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise ArchiveError(f"{bad}: its manifest is not valid JSON") from None
    if not isinstance(manifest, dict) or _canonical(manifest) != line:
        raise ArchiveError(f"{bad}: its manifest is not the canonical JSON it was written as")
    hash_end = raw.find(b"\n", end + 1, end + 80)
    stated = raw[end + 1 : hash_end] if hash_end > 0 else b""
    if not stated.startswith(b"sha256:") or len(stated) != 71:
        raise ArchiveError(f"{bad}: its sha256 line is missing or malformed")
    data = raw[hash_end + 1 :]
    if hashlib.sha256(raw[: end + 1] + data).hexdigest().encode() != stated[7:]:
        raise ArchiveError(f"{bad}: its bytes do not hash to the sha256 it records")
    if manifest.get("format") != FORMAT:
        raise ArchiveError(f"archive {p}: unknown format {manifest.get('format')!r}")
    if len(data) != manifest.get("sqlite_bytes") or (
        hashlib.sha256(data).hexdigest() != manifest.get("sqlite_sha256")
    ):
        raise ArchiveError(f"{bad}: its database does not match the manifest's size and sha256")
    return manifest, data


@contextmanager
def opened_archive(path: str | Path) -> Iterator[Archive]:
    """An archive whose container checks out, as a temporary SQLite copy (removed on exit):
    readers open ``archive.url``; the archive file itself is only ever read."""
    manifest, data = read_archive(path)
    tmp = tempfile.mkdtemp(prefix="mpreg-archive-")
    try:
        db = Path(tmp) / "ledger.db"
        db.write_bytes(data)
        yield Archive(Path(path), f"sqlite:///{db}", manifest)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


@dataclass(frozen=True)
class ArchiveVerdict:
    """What `verify_archive` found: ok, one line saying why not, and the quoted head."""

    ok: bool
    message: str
    quoted: str
    manifest: dict[str, Any]


def verify_archive(path: str | Path, expect: list[str] | None = None) -> ArchiveVerdict:
    """Verify an archive: its container (`read_archive`), the database (integrity, every
    chain, the append-only guard), the manifest's heads, and any heads quoted elsewhere."""
    from mpreg.ledger.errors import CorruptLedgerError
    from mpreg.ledger.store import Ledger

    with opened_archive(path) as arc:
        try:
            with Ledger.open_for_reading(arc.url, verify=True) as lg:
                res = lg.verify(expect=list(expect or ()))
                lines = lg.head_lines()
        except CorruptLedgerError as exc:
            return ArchiveVerdict(False, str(exc).replace(arc.url, str(path)), "", arc.manifest)
        if not res.ok:
            where = f" (first bad trial: {res.first_bad_id})" if res.first_bad_id else ""
            return ArchiveVerdict(False, f"{res.message}{where}", "", arc.manifest)
        if lines != arc.manifest.get("heads"):
            return ArchiveVerdict(
                False, "the database's heads differ from those its manifest records", "",
                arc.manifest,
            )  # fmt: skip
        return ArchiveVerdict(True, "", lines[0], arc.manifest)


@contextmanager
def archive_ledger(path: str | Path) -> Iterator[Any]:
    """A `Ledger` over an archive's private copy, opened as read commands open a ledger
    (``open_for_reading(verify=True)``), for `replicate check` and `verdict`."""
    from mpreg.ledger.store import Ledger

    with opened_archive(path) as arc, Ledger.open_for_reading(arc.url, verify=True) as lg:
        yield lg
