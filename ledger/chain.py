"""The hash chain: each trial's hash covers its canonical content and the previous hash."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from typing import Any

from mpreg.ledger.schema import HASHED_COLUMNS

GENESIS = "0" * 64


def _norm(value: Any) -> Any:
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if isinstance(value, int):
        return value
    if isinstance(value, float):
        return repr(value)
    return str(value)


def canonical_bytes(row: Mapping[str, Any]) -> bytes:
    """Canonical serialisation of a trial's hashed columns (booleans as JSON, floats by repr)."""
    content = []
    for name in HASHED_COLUMNS:
        value = row.get(name)
        if name in ("success", "aborted") and value is not None:
            value = bool(value)
        content.append(_norm(value))
    return json.dumps(content, separators=(",", ":"), ensure_ascii=True).encode()


def trial_hash(prev_hash: str, row: Mapping[str, Any]) -> str:
    """sha256 over the previous hash and the row's canonical content."""
    h = hashlib.sha256(prev_hash.encode("ascii"))
    h.update(b"\n")
    h.update(canonical_bytes(row))
    return h.hexdigest()
