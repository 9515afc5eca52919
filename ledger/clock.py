"""UTC time in the ledger's canonical text form: one place for every timestamp mpreg writes."""

from __future__ import annotations

from datetime import UTC, datetime

TIME_FORMAT = "%Y-%m-%dT%H:%M:%S.%fZ"  # e.g. 2026-12-15T08:30:00.123456Z


def format_utc(dt: datetime) -> str:
    """A datetime (naive means UTC) in the canonical text form (the year always 4 digits:
    strftime's ``%Y`` is not zero-padded before 1000, and the text must read back as ISO)."""
    if dt.tzinfo is None:
        dt = dt.replace(tzinfo=UTC)
    dt = dt.astimezone(UTC)
    return f"{dt.year:04d}" + dt.strftime(TIME_FORMAT[2:])


def utcnow() -> str:
    """Current UTC time in the ledger's canonical text form."""
    return format_utc(datetime.now(UTC))
