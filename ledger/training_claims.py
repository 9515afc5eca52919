"""Training claims: which trainer trains a locked protocol's (setting, training seed).

Trainings are claimed as slots are (``ledger.claims``): before it trains a run, a trainer
appends a ``training_claims`` row in one serialised write transaction (SQLite ``BEGIN
IMMEDIATE``; PostgreSQL the ledger's advisory lock) that first checks the run has no
registered checkpoint (same setting, training seed and weights, not external) and no live
claim. So any number of ``mpreg train --locked`` processes on one ledger, on one machine
(SQLite) or several (PostgreSQL), train and register each run exactly once. A claim is live
while the claiming process runs (same host: pid and process start time; another host: until
the user says its trainer is gone, ``reclaim``); a dead trainer's run can be claimed again,
and the next trainer resumes its ``last.pt`` when it shares the output folder.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any

from sqlalchemy import select
from sqlalchemy.engine import Connection

from mpreg.ledger import schema as S
from mpreg.ledger.claims import Claimant, claim_is_live
from mpreg.ledger.clock import utcnow


def weights_match(declared: Mapping[str, float], stored: Mapping[str, float] | None) -> bool:
    """Whether stored loss weights are the declared ones (every declared term, to 1e-12)."""
    if stored is None:
        return False
    return all(
        math.isclose(float(stored.get(k, math.nan)), float(v), rel_tol=0, abs_tol=1e-12)
        for k, v in declared.items()
    )


def _registered(conn: Connection, setting: str, seed: int, weights: Mapping[str, float]) -> bool:
    """Whether a checkpoint of (setting, seed) with these weights is registered (not external)."""
    c = S.checkpoints
    rows = conn.execute(
        select(c.c.weights_json)
        .where(c.c.setting == setting, c.c.training_seed == int(seed), c.c.external.is_(False))
    ).fetchall()  # fmt: skip
    return any(weights_match(weights, json.loads(r[0]) if r[0] else None) for r in rows)


def _latest(conn: Connection, protocol_id: int, setting: str, seed: int) -> Any:
    t = S.training_claims
    return conn.execute(
        select(t)
        .where(t.c.protocol_id == protocol_id, t.c.setting == setting,
               t.c.training_seed == int(seed))
        .order_by(t.c.id.desc()).limit(1)
    ).first()  # fmt: skip


def claim_training(
    ledger: Any,
    protocol_id: int,
    setting: str,
    seed: int,
    weights: Mapping[str, float],
    claimant: Claimant,
    reclaim: bool = False,
) -> bool:
    """Claim the training of (setting, seed) under ``protocol_id`` for ``claimant``.

    True when the claim was appended (the caller trains and registers it); False when the run
    is registered already or another live trainer holds it. Of N trainers claiming one run at
    once, exactly one gets True. Claiming a run one already holds returns True again.
    """
    with ledger._write() as conn:
        if _registered(conn, setting, seed, weights):
            return False
        last = _latest(conn, protocol_id, setting, seed)
        if last is not None:
            if last.token == claimant.token:
                return True
            if claim_is_live(last._mapping, claimant, reclaim):
                return False
        t = S.training_claims
        conn.execute(
            t.insert().values(
                id=ledger._next_id(conn, t), protocol_id=protocol_id, setting=setting,
                training_seed=int(seed), claimed_at=utcnow(), **claimant.row(),
            )
        )  # fmt: skip
    return True


def training_claims(ledger: Any, protocol_id: int) -> list[dict[str, Any]]:
    """Every training claim under a protocol, oldest first."""
    t = S.training_claims
    stmt = select(t).where(t.c.protocol_id == protocol_id).order_by(t.c.id)
    with ledger.engine.connect() as conn:
        return [dict(r._mapping) for r in conn.execute(stmt)]


def held_trainings(
    ledger: Any, protocol_id: int, claimant: Claimant, reclaim: bool = False
) -> set[tuple[str, int]]:
    """(setting, seed) runs whose latest claim is another live trainer's (registered or not)."""
    latest: dict[tuple[str, int], dict[str, Any]] = {}
    for c in training_claims(ledger, protocol_id):
        latest[(c["setting"], int(c["training_seed"]))] = c
    return {run for run, c in latest.items()
            if c["token"] != claimant.token and claim_is_live(c, claimant, reclaim)}  # fmt: skip
