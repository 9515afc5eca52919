"""A locked protocol's schedule and its slot claims: which runner runs which slot, once.

``add_slots`` stores a protocol's schedule; runners ``claim_slot`` before a rollout, in one
serialised write transaction that checks the slot has no trial and no live claim
(``ledger.claims``) and appends the claim and the slot's start together, so N runners on one
schedule run each slot exactly once; ``held_slots`` and ``interrupted_slots`` say which
slots another live runner holds and which were started and never finished. `Ledger` keeps
these as its methods (``ledger.add_slots(...)`` etc.).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

from sqlalchemy import func, select

from mpreg.ledger import schema as S
from mpreg.ledger.claims import Claimant, claim_is_live
from mpreg.ledger.errors import LedgerError
from mpreg.ledger.writes import confirm, next_id

if TYPE_CHECKING:
    from mpreg.ledger.store import Ledger


def add_slots(ledger: Ledger, protocol_id: int, slot_rows: Iterable[Mapping[str, Any]]) -> int:
    """Store a protocol's schedule (refused if it already has one)."""
    with ledger._write() as conn:
        have = conn.execute(
            select(func.count()).select_from(S.slots)
            .where(S.slots.c.protocol_id == protocol_id)
        ).scalar_one()  # fmt: skip
        if have:
            raise LedgerError(f"protocol {protocol_id} already has a schedule")
        start = next_id(conn, S.slots)
        rows = [
            {**dict(r), "id": start + i, "protocol_id": protocol_id}
            for i, r in enumerate(slot_rows)
        ]
        if rows:
            conn.execute(S.slots.insert(), rows)
            confirm(conn, S.slots, start, len(rows), ledger.url)
    return len(rows)


def slots(ledger: Ledger, protocol_id: int) -> list[dict[str, Any]]:
    """A protocol's schedule, in run order."""
    with ledger.engine.connect() as conn:
        rows = conn.execute(
            select(S.slots).where(S.slots.c.protocol_id == protocol_id)
            .order_by(S.slots.c.position)
        ).fetchall()  # fmt: skip
    return [dict(r._mapping) for r in rows]


def pending_slots(ledger: Ledger, protocol_id: int) -> list[dict[str, Any]]:
    """Slots of a protocol's schedule that have no trial logged yet, in run order."""
    done = select(S.trials.c.slot_id).where(S.trials.c.slot_id.is_not(None))
    with ledger.engine.connect() as conn:
        rows = conn.execute(
            select(S.slots).where(S.slots.c.protocol_id == protocol_id)
            .where(S.slots.c.id.not_in(done)).order_by(S.slots.c.position)
        ).fetchall()  # fmt: skip
    return [dict(r._mapping) for r in rows]


def mark_started(ledger: Ledger, slot_ids: Sequence[int], host: str | None = None) -> None:
    """Record that these slots' trials are starting, without claiming them (runners use
    ``claim_slot``, which checks and records both in one transaction)."""
    with ledger._write() as conn:
        start = next_id(conn, S.slot_starts)
        now = ledger.now()
        conn.execute(
            S.slot_starts.insert(),
            [{"id": start + i, "slot_id": sid, "started_at": now, "host": host}
             for i, sid in enumerate(slot_ids)],
        )  # fmt: skip
        confirm(conn, S.slot_starts, start, len(slot_ids), ledger.url)


def claim_slot(
    ledger: Ledger, slot_id: int, claimant: Claimant, start: bool = True, reclaim: bool = False
) -> bool:
    """Claim a slot for ``claimant`` (and, with ``start``, mark its rollout started).

    One serialised write transaction checks that the slot has no trial and no live claim
    (``ledger.claims``) and appends the claim, so of N runners claiming one slot exactly
    one gets True. ``start=False`` claims a slot only to record its interruption.
    """
    with ledger._write() as conn:
        logged = select(S.trials.c.id).where(S.trials.c.slot_id == slot_id)
        if conn.execute(logged).first() is not None:
            return False
        last = conn.execute(
            select(S.slot_claims).where(S.slot_claims.c.slot_id == slot_id)
            .order_by(S.slot_claims.c.id.desc()).limit(1)
        ).first()  # fmt: skip
        if last is not None and claim_is_live(last._mapping, claimant, reclaim):
            return False
        now = ledger.now()
        claim_id = next_id(conn, S.slot_claims)
        conn.execute(
            S.slot_claims.insert().values(
                id=claim_id, slot_id=slot_id, claimed_at=now,
                purpose="run" if start else "record", **claimant.row(),
            )
        )  # fmt: skip
        confirm(conn, S.slot_claims, claim_id, 1, ledger.url)
        if start:
            start_id = next_id(conn, S.slot_starts)
            conn.execute(
                S.slot_starts.insert().values(
                    id=start_id, slot_id=slot_id, started_at=now, host=claimant.host,
                )
            )  # fmt: skip
            confirm(conn, S.slot_starts, start_id, 1, ledger.url)
    return True


def slot_trial(ledger: Ledger, slot_id: int) -> int | None:
    """The id of the trial logged for a slot, or None."""
    stmt = select(S.trials.c.id).where(S.trials.c.slot_id == slot_id)
    with ledger.engine.connect() as conn:
        row = conn.execute(stmt).first()
    return None if row is None else int(row[0])


def slot_claims(ledger: Ledger, protocol_id: int) -> list[dict[str, Any]]:
    """Every claim on a protocol's slots, oldest first."""
    stmt = (
        select(S.slot_claims)
        .join(S.slots, S.slots.c.id == S.slot_claims.c.slot_id)
        .where(S.slots.c.protocol_id == protocol_id)
        .order_by(S.slot_claims.c.id)
    )  # fmt: skip
    with ledger.engine.connect() as conn:
        return [dict(r._mapping) for r in conn.execute(stmt)]


def open_claims(ledger: Ledger, protocol_id: int) -> dict[int, dict[str, Any]]:
    """The latest claim of each slot that has no trial yet."""
    done = select(S.trials.c.slot_id).where(S.trials.c.slot_id.is_not(None))
    stmt = (
        select(S.slot_claims)
        .join(S.slots, S.slots.c.id == S.slot_claims.c.slot_id)
        .where(S.slots.c.protocol_id == protocol_id)
        .where(S.slot_claims.c.slot_id.not_in(done))
        .order_by(S.slot_claims.c.id)
    )  # fmt: skip
    with ledger.engine.connect() as conn:
        return {int(r.slot_id): dict(r._mapping) for r in conn.execute(stmt)}


def held_slots(
    ledger: Ledger, protocol_id: int, claimant: Claimant | None = None, reclaim: bool = False
) -> set[int]:
    """Slots with no trial that another live runner holds (``claimant``: who asks)."""
    me = claimant or Claimant.current()
    return {
        sid for sid, c in open_claims(ledger, protocol_id).items()
        if c["token"] != me.token and claim_is_live(c, me, reclaim)
    }  # fmt: skip


def interrupted_slots(
    ledger: Ledger, protocol_id: int, claimant: Claimant | None = None, reclaim: bool = False
) -> list[int]:
    """Slots whose rollout started but that have no trial and no live claim: interrupted.

    A start without any claim (written before schema version 4, or by ``mark_started``)
    has no runner left to finish it. A slot a live runner holds is not interrupted.
    """
    done = select(S.trials.c.slot_id).where(S.trials.c.slot_id.is_not(None))
    stmt = (
        select(S.slot_starts.c.slot_id).distinct()
        .join(S.slots, S.slots.c.id == S.slot_starts.c.slot_id)
        .where(S.slots.c.protocol_id == protocol_id)
        .where(S.slot_starts.c.slot_id.not_in(done))
        .order_by(S.slot_starts.c.slot_id)
    )  # fmt: skip
    with ledger.engine.connect() as conn:
        started = [int(r[0]) for r in conn.execute(stmt)]
    me = claimant or Claimant.current()
    claims = open_claims(ledger, protocol_id) if started else {}
    return [
        sid for sid in started
        if sid not in claims or not claim_is_live(claims[sid], me, reclaim)
    ]  # fmt: skip


def slot_start_counts(ledger: Ledger, protocol_id: int) -> dict[int, int]:
    """How many times each slot of a protocol was started (more than once: rerun)."""
    stmt = (
        select(S.slot_starts.c.slot_id, func.count())
        .join(S.slots, S.slots.c.id == S.slot_starts.c.slot_id)
        .where(S.slots.c.protocol_id == protocol_id)
        .group_by(S.slot_starts.c.slot_id)
    )  # fmt: skip
    with ledger.engine.connect() as conn:
        return {int(a): int(b) for a, b in conn.execute(stmt)}
