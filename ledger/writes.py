"""What every ledger write shares: the next id, the hash-chain fields of a new record, and
the read-back inside the write's transaction (a row a trigger's ``RAISE(IGNORE)`` or a
PostgreSQL ``DO INSTEAD NOTHING`` rule dropped, or one stored otherwise than hashed, fails
the write).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.engine import Connection

from mpreg.ledger import schema as S
from mpreg.ledger.chain import GENESIS, record_hash, trial_hash
from mpreg.ledger.errors import LedgerError, display_url


def next_id(conn: Connection, table: Any) -> int:
    """The next id of ``table`` (ids are dense, from 1), read inside a write transaction."""
    return int(conn.execute(select(func.coalesce(func.max(table.c.id), 0))).scalar_one()) + 1


def not_stored(table: str, why: str, url: str) -> LedgerError:
    """The error for a write the database did not keep as written (a trigger's
    ``RAISE(IGNORE)``, a ``DO INSTEAD NOTHING`` rule, a trigger that alters the row)."""
    return LedgerError(
        f"ledger {display_url(url)}: the database did not store the {table} written ({why}): "
        f"a trigger or rule on {table} drops or alters writes; nothing was written (run "
        "`mpreg ledger verify`)"
    )


def confirm(conn: Connection, tbl: Any, first: int, want: Sequence[str] | int, url: str) -> None:
    """Read back, inside the write's transaction, the rows just inserted from id ``first``:
    they must all be there (``want``: their count, or the hashes they must carry)."""
    n = want if isinstance(want, int) else len(want)
    cols = [tbl.c.id] if isinstance(want, int) else [tbl.c.id, tbl.c.hash]
    got = conn.execute(
        select(*cols).where(tbl.c.id >= first).where(tbl.c.id < first + n).order_by(tbl.c.id)
    ).fetchall()  # fmt: skip
    if [int(r[0]) for r in got] != list(range(first, first + n)):
        raise not_stored(tbl.name, f"{len(got)} of {n} rows found after the insert", url)
    if not isinstance(want, int) and [r[1] for r in got] != list(want):
        raise not_stored(tbl.name, "a row read back does not carry its hash", url)


def confirm_trials(
    conn: Connection, first: tuple[int, str] | None, hashes: Sequence[str], url: str
) -> None:
    """Read back the trials just inserted (``first``: the first id and the hash before it):
    every id with the hash it was given, in order, and the new head's content recomputed (it
    must be stored exactly as it was hashed)."""
    if first is None:
        return
    start, prev = first
    t = S.trials.c
    got = conn.execute(
        select(t.id, t.prev_hash, t.hash).where(t.id >= start).where(t.id < start + len(hashes))
        .order_by(t.id)
    ).fetchall()  # fmt: skip
    if len(got) != len(hashes):
        raise not_stored("trials", f"{len(got)} of {len(hashes)} rows found after the insert", url)
    for (rid, p, h), want in zip(got, hashes, strict=True):
        if p != prev or h != want:
            raise not_stored("trials", f"trial {rid} read back with another hash", url)
        prev = want
    head = conn.execute(select(S.trials).where(t.id == got[-1][0])).one()._mapping
    if trial_hash(head["prev_hash"], head) != head["hash"]:
        raise not_stored("trials", f"trial {head['id']} read back differs from what was hashed",
                          url)  # fmt: skip


def chained(conn: Connection, tbl: Any, row: Mapping[str, Any]) -> dict[str, str]:
    """``prev_hash`` and ``hash`` of a new checkpoint or protocol row on its table's chain."""
    last = conn.execute(select(tbl.c.hash).order_by(tbl.c.id.desc()).limit(1)).first()
    prev = last[0] if last is not None and last[0] else GENESIS
    return {"prev_hash": prev, "hash": record_hash(tbl.name, prev, row)}
