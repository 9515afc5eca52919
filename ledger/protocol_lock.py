"""Locking a protocol in the ledger, and reading locked ones back.

``lock`` stores the canonical text and its sha256 (a first protocol, or an amendment of the
one in force, with a reason); ``locked_protocol`` returns a stored one parsed again.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from mpreg.ledger.errors import MpregError
from mpreg.ledger.protocol_canonical import canonical_text, protocol_sha256
from mpreg.ledger.protocol_model import Protocol
from mpreg.ledger.protocol_parse import load_protocol


@dataclass(frozen=True)
class LockedProtocol:
    """A protocol as stored in the ledger: its row id, hash, lock time and parsed content."""

    id: int
    sha256: str
    locked_at: str
    text: str
    protocol: Protocol
    amends_id: int | None = None
    amendment_reason: str | None = None


def _locked(row: Mapping[str, Any]) -> LockedProtocol:
    return LockedProtocol(
        id=int(row["id"]),
        sha256=row["sha256"],
        locked_at=row["locked_at"],
        text=row["text"],
        protocol=load_protocol(row["text"] if "\n" in row["text"] else row["text"] + "\n"),
        amends_id=row.get("amends_id"),
        amendment_reason=row.get("amendment_reason"),
    )


def locked_protocol(ledger: Any, protocol_id: int | None = None) -> LockedProtocol:
    """The locked protocol with this id, or the one in force (the latest); errors if none."""
    rows = ledger.protocols()
    if not rows:
        raise MpregError("no protocol is locked in this ledger (run `mpreg replicate init`)")
    if protocol_id is None:
        return _locked(rows[-1])
    for r in rows:
        if int(r["id"]) == protocol_id:
            return _locked(r)
    raise MpregError(f"no locked protocol with id {protocol_id}")


def lock(
    ledger: Any,
    protocol: Protocol,
    amends_id: int | None = None,
    reason: str | None = None,
) -> LockedProtocol:
    """Lock a protocol in the ledger: the first one, or an amendment of the one in force.

    Refused: a second protocol without ``amends_id`` (an edited protocol is an amendment), an
    amendment without a reason, an amendment of a protocol that is not the one in force, and
    a text identical to one already locked.
    """
    text = canonical_text(protocol)
    sha = protocol_sha256(text)
    rows = ledger.protocols()
    for r in rows:
        if r["sha256"] == sha:
            raise MpregError(f"this protocol is already locked (id {r['id']}, sha256 {sha})")
    if amends_id is None:
        if reason:
            raise MpregError("--reason is for amendments: give --amends ID too")
        if rows:
            head = rows[-1]
            raise MpregError(
                f"protocol {head['id']} ({head['title']} v{head['version']}, "
                f"{head['sha256'][:12]}) is locked and cannot change; an edited protocol is an "
                f"amendment: pass --amends {head['id']} --reason TEXT"
            )
    else:
        if not rows:
            raise MpregError(f"--amends {amends_id}: no protocol is locked yet")
        if int(rows[-1]["id"]) != amends_id:
            ids = {int(r["id"]) for r in rows}
            if amends_id not in ids:
                raise MpregError(f"--amends {amends_id}: no locked protocol with that id")
            raise MpregError(
                f"--amends {amends_id}: protocol {rows[-1]['id']} is the one in force; "
                "amend that one"
            )
        if reason is None or not reason.strip():
            raise MpregError("an amendment needs a reason (--reason TEXT)")
    new_id = ledger.lock_protocol(
        text,
        sha,
        protocol.title,
        protocol.version,
        protocol.setting_names,
        protocol.condition_names,
        amends_id=amends_id,
        amendment_reason=reason.strip() if reason else None,
    )
    return locked_protocol(ledger, new_id)
