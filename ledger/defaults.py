"""The default ledger: one constant for the library and every command (no heavy imports)."""

from __future__ import annotations

LEDGER_ENV = "MPREG_LEDGER"  # environment variable naming the ledger URL
DEFAULT_URL = "sqlite:///mpreg.db"  # used when neither --ledger nor $MPREG_LEDGER is given
