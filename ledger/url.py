"""A ledger URL, made once: the text given (or $MPREG_LEDGER, or the default), parsed and
checked, with its backend, its SQLite file and the form that may be printed (password masked).

`LedgerURL.of` is the one place a URL is resolved and parsed; the engine factory and
`Ledger.open` take the value and never parse it again.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from sqlalchemy.engine import URL, make_url
from sqlalchemy.exc import ArgumentError

from mpreg.ledger.defaults import DEFAULT_URL, LEDGER_ENV
from mpreg.ledger.errors import LedgerURLError, display_url

BUSY_TIMEOUT_ENV = "MPREG_BUSY_TIMEOUT"  # seconds a writer waits for the write lock
_URL_HINT = "use sqlite:///FILE or postgresql+psycopg://USER@HOST/DB"


@dataclass(frozen=True)
class LedgerURL:
    """One ledger URL: ``raw`` (as resolved), ``parsed`` (checked by `parse_url`)."""

    raw: str
    parsed: URL

    @classmethod
    def of(cls, url: str | LedgerURL | None) -> LedgerURL:
        """The value for ``url`` (None: $MPREG_LEDGER, else the default); a value as it is."""
        if isinstance(url, LedgerURL):
            return url
        raw = resolve_url(url)
        return cls(raw, parse_url(raw))

    @property
    def backend(self) -> str:
        """``sqlite`` or ``postgresql``."""
        return self.parsed.get_backend_name()

    @property
    def path(self) -> Path | None:
        """The SQLite file (None for PostgreSQL)."""
        return Path(self.parsed.database) if self.backend == "sqlite" else None

    @property
    def display(self) -> str:
        """The URL as messages and reports print it: any password masked."""
        return display_url(self.raw)

    def __str__(self) -> str:
        return self.raw


def resolve_url(url: str | None) -> str:
    """The ledger URL to use: the argument, else $MPREG_LEDGER, else the embedded default.

    An explicitly empty URL stays empty (and is refused by ``parse_url``) rather than
    silently meaning the default file.
    """
    if url is None:
        env = os.environ.get(LEDGER_ENV)
        if env is not None and not env.strip():
            raise LedgerURLError(
                f"${LEDGER_ENV} is set but empty: {_URL_HINT} (or unset it for the default "
                f"{DEFAULT_URL})"
            )
        return env or DEFAULT_URL
    return url


def parse_url(url: str) -> URL:
    """Parse and check a ledger URL; ``LedgerURLError`` for an empty, malformed, in-memory
    or unsupported one (an in-memory ledger vanishes when the command exits)."""
    if not url or not url.strip():
        raise LedgerURLError(f"the ledger URL is empty: {_URL_HINT} (--ledger or $MPREG_LEDGER)")
    try:
        parsed = make_url(url.strip())
    except (ArgumentError, ValueError) as exc:
        raise LedgerURLError(f"not a valid ledger URL: {url!r} ({_URL_HINT})") from exc
    backend = parsed.get_backend_name()
    if backend == "sqlite":
        db = parsed.database or ""
        if db in ("", ":memory:") or parsed.query.get("mode") == "memory":
            raise LedgerURLError(
                f"{url!r} is an in-memory SQLite database, lost when the command exits: "
                "give a file, sqlite:///PATH"
            )
        if parsed.query:
            # mpreg sets every connection option itself (busy timeout, journal, read-only
            # opening for read commands); one passed through would be ignored, half applied
            # or a traceback (?mode=ro on a write, ?timeout=abc)
            raise LedgerURLError(
                f"a SQLite ledger URL takes no ?options (got {', '.join(sorted(parsed.query))}):"
                f" give sqlite:///PATH; the wait for a busy ledger is ${BUSY_TIMEOUT_ENV}, and "
                "read commands open the file read-only by themselves"
            )
        if Path(db).is_dir():
            raise LedgerURLError(f"{db} is a directory, not a ledger file: give sqlite:///FILE")
    elif backend != "postgresql":
        raise LedgerURLError(f"unsupported ledger backend {backend!r} (use sqlite or postgresql)")
    return parsed
