"""Records in, stored values out: the coercion of what users, CSV files and runners hand the
ledger, and every check on it, in one place.

A value is refused here, with a ``LedgerError`` naming the field, or it is one that SQLite and
PostgreSQL both store unchanged: the limits are the schema's (``ledger/schema.py``: integer
ranges, ``String(n)`` lengths, ``TEXT_MAX_CHARS``, no NUL), checked once before any write, so
no driver error (and no backend difference) reaches a user.

One value grammar on every path (CSV, CLI options, the Python API), nothing trimmed or
reinterpreted on the way in:

- an integer given as text is ASCII digits with an optional leading ``-``: no ``+``, no
  surrounding whitespace, no ``_`` separators, no other scripts' digits (``int()`` takes
  ``'+5'``, ``' 5'``, ``'1_0'`` and ``'١٢'``; the ledger does not);
- a number given as text is a decimal (``-1.5``, ``.5``, ``2e-3``): the same exclusions,
  and no ``nan``/``inf`` (``float()`` takes ``' 1_0 '`` as 10.0);
- a boolean given as text is ``true``/``false``/``1``/``0`` (any case), nothing around it;
- a text is stored exactly as given; empty means none where the field may be empty, and a
  text of only whitespace is refused (it would read as present but says nothing);
- names (setting, condition, runner, phase) must match exactly.
"""

from __future__ import annotations

import functools
import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import BigInteger, Float, Integer, String, Table, Text

from mpreg.ledger import schema as S
from mpreg.ledger.errors import LedgerError
from mpreg.ledger.vocabulary import METRICS, PHASES, RUNNERS

TRIAL_FIELDS = frozenset({
    "setting", "condition", "seed", "checkpoint", "checkpoint_id", "runner", "operator",
    "started_at", "ended_at", "success", "abort", "aborted", "abort_reason", "note",
    "phase_reached", "software_version", "protocol_id", "slot_id", "run_params", *METRICS,
})  # fmt: skip
_INT_TEXT = re.compile(r"-?[0-9]+")  # ASCII digits only: int() also reads '+5', ' 5', '1_0'
_FLOAT_TEXT = re.compile(r"-?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][-+]?[0-9]+)?")
_NONNEG = frozenset(S.NONNEGATIVE_METRICS)


class InvalidRecordError(LedgerError):
    """A record refused before any write; ``row`` is its 1-based place in a batch (or None)."""

    def __init__(self, message: str, row: int | None = None) -> None:
        super().__init__(message)
        self.row = row


@dataclass(frozen=True)
class Vocabulary:
    """The setting and condition names valid for new trials."""

    settings: tuple[str, ...]
    conditions: tuple[str, ...]


def _show(value: Any, limit: int = 40) -> str:
    """A value's repr for an error message, cut short so the message stays one short line."""
    r = repr(value)
    return r if len(r) <= limit else f"{r[: limit - 7]}...{r[-4:]} ({len(str(value))} chars)"


def _max_len(table: Table, name: str) -> int:
    """The most characters a text column holds: its String(n), or TEXT_MAX_CHARS."""
    length = getattr(table.c[name].type, "length", None)
    return int(length) if length else S.TEXT_MAX_CHARS


# ------------------------------------------------------------------ scalar coercion
def to_bool(value: Any, field: str) -> bool:
    """true/false or 1/0 (bool, int or text) as a bool."""
    if isinstance(value, bool):
        return value
    if isinstance(value, int) and value in (0, 1):
        return bool(value)
    if isinstance(value, str):
        v = value.lower()
        if v in ("true", "1"):
            return True
        if v in ("false", "0"):
            return False
    raise LedgerError(f"{field} must be true/false or 1/0, got {_show(value)}")


def to_int(value: Any, field: str, lo: int = -S.INT64_MAX - 1, hi: int = S.INT64_MAX) -> int:
    """An integer in ``lo..hi`` from an int, an integral float or ASCII-digit text."""
    if isinstance(value, bool):
        raise LedgerError(f"{field} must be an integer, got {value!r}")
    if isinstance(value, int):
        out = value
    elif isinstance(value, float):
        if not value.is_integer():
            raise LedgerError(f"{field} must be an integer, got {value!r}")
        out = int(value)
    elif isinstance(value, str):
        s = value
        if not _INT_TEXT.fullmatch(s):
            raise LedgerError(
                f"{field} must be an integer (ASCII digits, optional leading '-', nothing "
                f"around them), got {_show(value)}"
            )
        if len(s.lstrip("+-").lstrip("0")) > 19:  # beyond any limit; skip the big conversion
            raise LedgerError(f"{field} must be between {lo} and {hi}, got {_show(value)}")
        out = int(s)
    elif hasattr(type(value), "__index__"):  # numpy integers and the like
        out = int(value.__index__())
    else:
        raise LedgerError(f"{field} must be an integer, got {_show(value)}")
    if not lo <= out <= hi:
        raise LedgerError(f"{field} must be between {lo} and {hi}, got {_show(out)}")
    return out


def to_float(value: Any, field: str, nonnegative: bool = False) -> float | None:
    """A finite float (None for a missing value); NaN and infinities are refused, not dropped."""
    if value is None or (isinstance(value, str) and value == ""):
        return None
    if isinstance(value, str) and value.lower().lstrip("+-") in ("nan", "inf", "infinity"):
        raise LedgerError(f"{field} must be a finite number, got {_show(value)}")
    if isinstance(value, bool) or (isinstance(value, str) and not _FLOAT_TEXT.fullmatch(value)):
        raise LedgerError(
            f"{field} must be a number (a decimal such as -1.5 or 2e-3, nothing around it), "
            f"got {_show(value)}"
        )
    try:
        out = float(value)
    except OverflowError:
        raise LedgerError(f"{field} must be a finite number, got {_show(value)}") from None
    except (TypeError, ValueError):
        raise LedgerError(f"{field} must be a number, got {_show(value)}") from None
    if not math.isfinite(out):
        raise LedgerError(f"{field} must be a finite number, got {_show(value)}")
    if nonnegative and out < 0:
        raise LedgerError(f"{field} must not be negative, got {out!r}")
    return out if out != 0.0 else 0.0  # -0.0 reads back from SQLite as 0.0


def check_text(value: str, field: str, max_chars: int = S.TEXT_MAX_CHARS) -> str:
    """Refuse text that a backend would reject or alter: too long, NUL, not valid UTF-8."""
    if len(value) > max_chars:
        raise LedgerError(f"{field} is longer than {max_chars} characters ({len(value)})")
    for ch in S.FORBIDDEN_CHARS:
        if ch in value:
            raise LedgerError(f"{field} contains a NUL character, which the ledger cannot store")
    if not value.isascii():
        try:
            value.encode("utf-8")
        except UnicodeEncodeError:
            raise LedgerError(
                f"{field} is not valid Unicode text (it has a lone surrogate)"
            ) from None
    return value


def to_text(value: Any, field: str, max_chars: int = S.TEXT_MAX_CHARS) -> str | None:
    """Text exactly as given (None for a missing or empty value), checked against the
    limits; a text of only whitespace is refused, not stored and not dropped."""
    if value is None:
        return None
    s = value if type(value) is str else str(value)
    if s == "":
        return None
    if s.strip() == "":
        raise LedgerError(
            f"{field} is only whitespace ({_show(s)}): leave it empty for none, or write text"
        )
    return check_text(s, field, max_chars)


def to_name(value: Any, field: str) -> str:
    """A name (setting, condition, runner) exactly as given: no whitespace trimmed."""
    return value if type(value) is str else str(value)


def to_json_text(value: Any, field: str = "run_params") -> str | None:
    """Run parameters as canonical JSON text (a dict is serialised with sorted keys)."""
    if value is None or value == "":
        return None
    if isinstance(value, str):
        try:
            value = json.loads(value)
        except json.JSONDecodeError:
            raise LedgerError(f"{field} must be JSON") from None
    out = json.dumps(value, sort_keys=True, separators=(",", ":"), default=str)
    return check_text(out, field)  # ASCII (escaped) JSON: only the length can fail


def normalise_time(value: Any, field: str = "time") -> str | None:
    """Parse an ISO-8601 time (naive means UTC) into the canonical UTC text form."""
    if value is None or value == "":
        return None
    if isinstance(value, datetime):
        dt = value
    else:
        try:
            dt = datetime.fromisoformat(str(value).strip().replace("Z", "+00:00"))
        except ValueError:
            raise LedgerError(f"{field} is not an ISO-8601 time: {_show(value)}") from None
    if dt.tzinfo is None:
        dt = dt.replace(tzinfo=UTC)
    try:
        dt = dt.astimezone(UTC)
    except OverflowError:
        raise LedgerError(f"{field} is out of range: {_show(value)}") from None
    # the year zero-padded (strftime's %Y is not, before 1000): the text reads back as ISO
    return f"{dt.year:04d}" + dt.strftime("-%m-%dT%H:%M:%S.%fZ")


# --------------------------------------------------------------------- whole records
@functools.cache
def _column_checks(table: Table) -> tuple[tuple[str, str, int], ...]:
    """(column, kind, limit) for every column of ``table`` whose values have limits."""
    out = []
    for col in table.columns:
        t = col.type
        if isinstance(t, BigInteger):
            out.append((col.name, "int", S.INT64_MAX))
        elif isinstance(t, Integer):
            out.append((col.name, "int", S.INT32_MAX))
        elif isinstance(t, Float):
            out.append((col.name, "float", 0))
        elif isinstance(t, String | Text):
            out.append((col.name, "text", _max_len(table, col.name)))
    return tuple(out)


def check_row(table: Table, row: Mapping[str, Any]) -> None:
    """Refuse a row for ``table`` holding a value some backend cannot store as given."""
    for name, kind, limit in _column_checks(table):
        v = row.get(name)
        if v is None or isinstance(v, bool):
            continue
        if kind == "int" and isinstance(v, int) and not -limit - 1 <= v <= limit:
            raise LedgerError(f"{name} must be between {-limit - 1} and {limit}, got {_show(v)}")
        if kind == "float" and isinstance(v, float) and not math.isfinite(v):
            raise LedgerError(f"{name} must be a finite number, got {v!r}")
        if kind == "text" and isinstance(v, str):
            check_text(v, name, limit)


_TRIAL_TEXT = {n: _max_len(S.trials, n) for n in ("operator", "abort_reason", "note")}
_VERSION = _max_len(S.trials, "software_version")


def validate_trial(
    record: Mapping[str, Any], vocab: Vocabulary, software_version: str
) -> dict[str, Any]:
    """Check and normalise one trial record into the values stored (``software_version`` when
    the record names none); raises ``LedgerError`` naming the bad field."""
    extra = record.keys() - TRIAL_FIELDS
    if extra:
        raise LedgerError(f"unknown trial field(s): {', '.join(sorted(extra))}")
    for field in ("setting", "condition", "seed", "success"):
        if record.get(field) in (None, ""):
            raise LedgerError(f"trial is missing {field}")
    setting = to_name(record["setting"], "setting")
    condition = to_name(record["condition"], "condition")
    if setting not in vocab.settings:
        raise LedgerError(f"unknown setting {_show(setting)} (valid: {', '.join(vocab.settings)})")
    if condition not in vocab.conditions:
        raise LedgerError(
            f"unknown condition {_show(condition)} (valid: {', '.join(vocab.conditions)})"
        )
    aborted_raw = record.get("aborted", record.get("abort", False))
    success = to_bool(record["success"], "success")
    aborted = to_bool(aborted_raw if aborted_raw not in (None, "") else False, "abort")
    if success and aborted:
        raise LedgerError("a trial cannot both succeed and abort (an abort is a failure)")
    runner = to_name(record.get("runner") or "import", "runner")
    if runner not in RUNNERS:
        raise LedgerError(f"unknown runner {_show(runner)} (valid: {', '.join(RUNNERS)})")
    phase = to_text(record.get("phase_reached"), "phase_reached")
    if phase is not None and phase not in PHASES:
        raise LedgerError(f"unknown phase_reached {_show(phase)} (valid: {', '.join(PHASES)})")
    out: dict[str, Any] = {
        "setting": setting,
        "condition": condition,
        "seed": to_int(record["seed"], "seed", 0, S.SEED_MAX),
        "runner": runner,
        "operator": to_text(record.get("operator"), "operator", _TRIAL_TEXT["operator"]),
        "started_at": normalise_time(record.get("started_at"), "started_at"),
        "ended_at": normalise_time(record.get("ended_at"), "ended_at"),
        "success": success,
        "aborted": aborted,
        "abort_reason": to_text(
            record.get("abort_reason"), "abort_reason", _TRIAL_TEXT["abort_reason"]
        ),
        "note": to_text(record.get("note"), "note", _TRIAL_TEXT["note"]),
        "phase_reached": phase,
        "run_params": to_json_text(record.get("run_params")),
        "software_version": to_text(record.get("software_version"), "software_version", _VERSION)
        or software_version,
        "protocol_id": None
        if record.get("protocol_id") in (None, "")
        else to_int(record["protocol_id"], "protocol_id", 1, S.ID_MAX),
        "slot_id": None
        if record.get("slot_id") in (None, "")
        else to_int(record["slot_id"], "slot_id", 1, S.ID_MAX),
    }
    for m in METRICS:
        v = record.get(m)
        if not (v is None or type(v) is float and math.isfinite(v)):
            v = to_float(v, m)
        if v is not None and v <= 0.0:
            if v < 0.0 and m in _NONNEG:
                raise LedgerError(f"{m} must not be negative, got {v!r}")
            if v == 0.0:
                v = 0.0  # not -0.0: SQLite reads it back as 0.0, which would break the hash
        out[m] = v
    if out["started_at"] and out["ended_at"] and out["ended_at"] < out["started_at"]:
        raise LedgerError("ended_at is before started_at (a negative duration)")
    ref = record.get("checkpoint_id", record.get("checkpoint"))
    if ref is None or str(ref).strip() == "":
        raise LedgerError("trial is missing checkpoint")
    out["_checkpoint_ref"] = ref
    return out


def validate_correction(
    trial_id: Any, action: str, reason: Any, operator: Any, new_success: Any, actions: tuple
) -> dict[str, Any]:
    """Check a correction's fields (the trial's existence and history are the ledger's to
    check); returns ``trial_id``, ``action``, ``reason``, ``operator``, ``new_success``."""
    if action not in actions:
        raise LedgerError(f"correction action must be one of {', '.join(actions)}")
    if isinstance(trial_id, bool) or not isinstance(trial_id, int):
        if isinstance(trial_id, str) and _INT_TEXT.fullmatch(trial_id) and len(trial_id) > 19:
            raise LedgerError(f"no trial with id {_show(trial_id)} (trial ids are 1..{S.ID_MAX})")
        trial_id = to_int(trial_id, "trial id")
    if not 1 <= trial_id <= S.ID_MAX:
        raise LedgerError(f"no trial with id {_show(trial_id)} (trial ids are 1..{S.ID_MAX})")
    if reason is None or str(reason).strip() == "":
        raise LedgerError("a correction needs a reason (not only whitespace)")
    if operator is None or str(operator).strip() == "":
        raise LedgerError("a correction needs an operator (not only whitespace)")
    reason = to_text(reason, "reason", _max_len(S.corrections, "reason"))
    operator = to_text(operator, "operator", _max_len(S.corrections, "operator"))
    if action == "relabel":
        if new_success is None:
            raise LedgerError("relabel needs the corrected outcome (--success true|false)")
        new_success = to_bool(new_success, "success")
    elif new_success is not None:
        raise LedgerError("exclude takes no outcome")
    return {"trial_id": trial_id, "action": action, "reason": reason, "operator": operator,
            "new_success": new_success}  # fmt: skip


def validate_protocol(
    title: str, version: str, sha256: str, text: str, settings: Any, conditions: Any,
    amendment_reason: str | None,
) -> None:  # fmt: skip
    """Refuse a protocol to lock whose fields or names a backend could not store as given (a
    name longer than a trial's setting or condition column could never be logged)."""
    check_row(S.protocols, {"title": title, "version": version, "sha256": sha256,
                            "text": text, "amendment_reason": amendment_reason})  # fmt: skip
    for kind, names in (("setting", settings), ("condition", conditions)):
        for name in names:
            check_text(str(name), f"{kind} name {_show(name)}", _max_len(S.trials, kind))
