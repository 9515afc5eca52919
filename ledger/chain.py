"""The hash chains: each trial's (and each correction's) hash covers its canonical content and
the previous hash; a correction's also covers the hash of the trial it corrects. Checkpoints
and locked protocols have a chain each (``record_hash``), which binds a checkpoint's sha256
and a protocol's text and sha256 to their ids."""

from __future__ import annotations

import hashlib
import itertools
import json
import math
from collections.abc import Mapping, Sequence
from typing import Any

from sqlalchemy import Float

from mpreg.ledger.schema import (
    CORRECTION_HASHED_COLUMNS,
    HASHED_COLUMNS,
    RECORD_HASHED_COLUMNS,
    trials,
)

GENESIS = "0" * 64


_BOOL_POS = tuple(i for i, n in enumerate(HASHED_COLUMNS) if n in ("success", "aborted"))
_FLOAT_POS = tuple(i for i, n in enumerate(HASHED_COLUMNS) if isinstance(trials.c[n].type, Float))
_dumps = json.JSONEncoder(separators=(",", ":"), ensure_ascii=True, default=str).encode


def canonical_bytes(row: Mapping[str, Any] | Sequence[Any]) -> bytes:
    """Canonical serialisation of a trial's hashed columns, in schema order.

    JSON with floats in shortest round-trip form (``repr``), booleans as JSON booleans, and
    timestamps as the ledger's canonical UTC text, so SQLite and PostgreSQL hash alike.
    """
    if isinstance(row, Mapping):
        values = [row.get(n) for n in HASHED_COLUMNS]
    else:  # already the hashed columns' values, in schema order
        values = list(row)
    for i in _BOOL_POS:
        if values[i] is not None:
            values[i] = bool(values[i])
    return _dumps(values).encode()


def trial_hash(prev_hash: str, row: Mapping[str, Any] | Sequence[Any]) -> str:
    """sha256 over the previous hash and the row's canonical content."""
    h = hashlib.sha256(prev_hash.encode("ascii"))
    h.update(b"\n")
    h.update(canonical_bytes(row))
    return h.hexdigest()


def signed_zero_match(prev_hash: str, row: Mapping[str, Any], want: str) -> bool:
    """Whether ``want`` is the hash of ``row`` with the sign of some of its zero floats flipped.

    SQLite stores a REAL -0.0 as the integer 0 and reads it back as 0.0. Before
    ``ledger.records`` wrote every zero metric as 0.0, a trial logged with a -0.0 metric was
    hashed over ``-0.0`` and stored as 0.0, so its stored content no longer reproduced its
    hash. The sign of a zero is not a value the ledger holds (-0.0 == 0.0), so a row whose
    hash is reproduced with either sign of each zero float is the row that was hashed. Only
    the signs of zeros vary (at most 2**8 candidates, tried only for a row that does not
    match as stored): no number, text or flag can differ from what was hashed.
    """
    values = [row.get(n) for n in HASHED_COLUMNS]
    zeros = [i for i in _FLOAT_POS if type(values[i]) is float and values[i] == 0.0]
    for k in range(1, len(zeros) + 1):
        for flipped in itertools.combinations(zeros, k):
            alt = list(values)
            for i in flipped:
                alt[i] = math.copysign(0.0, -math.copysign(1.0, values[i]))
            if trial_hash(prev_hash, alt) == want:
                return True
    return False


_CORR_BOOL = CORRECTION_HASHED_COLUMNS.index("new_success")


def correction_hash(prev_hash: str, row: Mapping[str, Any], trial_hash_: str) -> str:
    """sha256 over the previous correction hash, the correction's canonical content and the
    hash of the trial it corrects (so it names exactly that record)."""
    values = [row.get(n) for n in CORRECTION_HASHED_COLUMNS]
    if values[_CORR_BOOL] is not None:
        values[_CORR_BOOL] = bool(values[_CORR_BOOL])
    h = hashlib.sha256(prev_hash.encode("ascii"))
    h.update(b"\ncorrection\n")
    h.update(_dumps([*values, trial_hash_]).encode())
    return h.hexdigest()


def record_hash(table: str, prev_hash: str, row: Mapping[str, Any]) -> str:
    """sha256 over the previous hash of ``table``'s chain (``checkpoints`` or ``protocols``)
    and the row's canonical content (its pinned columns, booleans as JSON booleans)."""
    cols = RECORD_HASHED_COLUMNS[table]
    values = [row.get(n) for n in cols]
    if "external" in cols:
        i = cols.index("external")
        if values[i] is not None:
            values[i] = bool(values[i])
    h = hashlib.sha256(prev_hash.encode("ascii"))
    h.update(f"\n{table}\n".encode("ascii"))
    h.update(_dumps(values).encode())
    return h.hexdigest()
