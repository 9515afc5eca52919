"""Checkpoints in the ledger: registered by content hash (sha256), found by id, hash or a
unique hash prefix, and resolved for a trial (an unknown sha256 is registered as external).
`Ledger` keeps these as its methods (``ledger.register_checkpoint(...)`` etc.).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from sqlalchemy import select
from sqlalchemy.engine import Connection

from mpreg.ledger import schema as S
from mpreg.ledger.errors import LedgerError
from mpreg.ledger.records import check_row, to_int
from mpreg.ledger.writes import chained, confirm, next_id

if TYPE_CHECKING:
    from mpreg.ledger.store import Ledger


def register_checkpoint(
    ledger: Ledger,
    sha256: str,
    setting: str,
    training_seed: int | None = None,
    demos_sha256: str | None = None,
    weights: Mapping[str, float] | None = None,
    config: Mapping[str, Any] | None = None,
    iterations: int | None = None,
    path: str | None = None,
    software_version: str | None = None,
    external: bool = False,
) -> int:
    """Register a checkpoint by content hash; re-registering the same content is a no-op."""
    sha256 = sha256.strip().lower()
    if len(sha256) != 64 or any(c not in "0123456789abcdef" for c in sha256):
        raise LedgerError(f"checkpoint sha256 must be 64 hex digits, got {sha256!r}")
    row = {
        "sha256": sha256,
        "setting": setting,
        "training_seed": training_seed,
        "demos_sha256": demos_sha256,
        "weights_json": json.dumps(dict(weights), sort_keys=True) if weights else None,
        "config_json": json.dumps(config, sort_keys=True, default=str) if config else None,
        "iterations": iterations,
        "path": path,
        "software_version": software_version,
        "external": bool(external),
    }
    if training_seed is not None:
        row["training_seed"] = to_int(training_seed, "training_seed", 0, S.SEED_MAX)
    if iterations is not None:
        row["iterations"] = to_int(iterations, "iterations", 0, S.ID_MAX)
    check_row(S.checkpoints, row)
    with ledger._write() as conn:
        return register_row(ledger, conn, row)


def register_row(ledger: Ledger, conn: Connection, row: dict[str, Any]) -> int:
    """Register a checked row inside the write ``conn``; the id of the same sha256 if stored."""
    existing = conn.execute(
        select(S.checkpoints).where(S.checkpoints.c.sha256 == row["sha256"])
    ).first()
    if existing is not None:
        ex = existing._mapping
        if ex["setting"] != row["setting"]:
            raise LedgerError(
                f"checkpoint {row['sha256'][:12]} is registered for setting "
                f"{ex['setting']!r}, not {row['setting']!r}"
            )
        return int(ex["id"])
    new_id = next_id(conn, S.checkpoints)
    full = {**row, "id": new_id, "registered_at": ledger.now()}
    fields = chained(conn, S.checkpoints, full)
    conn.execute(S.checkpoints.insert().values(**full, **fields))
    confirm(conn, S.checkpoints, new_id, [fields["hash"]], ledger.url)
    return new_id


def checkpoint(ledger: Ledger, ref: int | str) -> dict[str, Any] | None:
    """A checkpoint by id or sha256 (or a unique sha256 prefix of 8+ digits)."""
    with ledger.engine.connect() as conn:
        return find_checkpoint(conn, ref)


def find_checkpoint(conn: Connection, ref: int | str) -> dict[str, Any] | None:
    """A checkpoint by id, sha256 or unique 8+ digit prefix (None when none matches)."""
    c = S.checkpoints.c
    if isinstance(ref, int) or (
        isinstance(ref, str) and ref.strip().isdigit() and len(ref.strip()) < 8
    ):
        if isinstance(ref, str) and not ref.strip().isascii():
            return None
        if not 1 <= int(ref) <= S.ID_MAX:
            return None
        row = conn.execute(select(S.checkpoints).where(c.id == int(ref))).first()
    else:
        ref = str(ref).strip().lower()
        if len(ref) == 64:
            row = conn.execute(select(S.checkpoints).where(c.sha256 == ref)).first()
        elif len(ref) >= 8:
            rows = conn.execute(select(S.checkpoints).where(c.sha256.like(ref + "%"))).fetchall()
            if len(rows) > 1:
                raise LedgerError(f"checkpoint prefix {ref!r} is ambiguous")
            row = rows[0] if rows else None
        else:
            row = None
    return checkpoint_dict(row) if row is not None else None


def checkpoints(ledger: Ledger) -> list[dict[str, Any]]:
    """All registered checkpoints, oldest first."""
    with ledger.engine.connect() as conn:
        rows = conn.execute(select(S.checkpoints).order_by(S.checkpoints.c.id)).fetchall()
    return [checkpoint_dict(r) for r in rows]


def resolve_checkpoint(ledger: Ledger, conn: Connection, rec: dict[str, Any]) -> int:
    """The checkpoint id of a trial record (an unknown sha256 is registered as external)."""
    ref = rec.pop("_checkpoint_ref")
    found = find_checkpoint(conn, ref)
    if found is not None:
        if found["setting"] != rec["setting"]:
            raise LedgerError(
                f"checkpoint {found['sha256'][:12]} belongs to setting {found['setting']!r}, "
                f"not {rec['setting']!r}"
            )
        return int(found["id"])
    ref_s = str(ref).strip().lower()
    if len(ref_s) == 64 and all(c in "0123456789abcdef" for c in ref_s):
        return register_row(
            ledger,
            conn,
            {"sha256": ref_s, "setting": rec["setting"], "training_seed": None,
             "demos_sha256": None, "weights_json": None, "config_json": None,
             "iterations": None, "path": None, "software_version": None, "external": True},
        )  # fmt: skip
    raise LedgerError(f"unknown checkpoint {ref!r} (give a registered id or a sha256)")


def checkpoint_dict(row: Any) -> dict[str, Any]:
    """A checkpoint row as the API gives it: weights and config decoded, external a bool."""
    d = dict(row._mapping)
    d["weights"] = json.loads(d.pop("weights_json")) if d.get("weights_json") else None
    d["config"] = json.loads(d.pop("config_json")) if d.get("config_json") else None
    d["external"] = bool(d["external"])
    return d
