"""The trial ledger: append-only, hash-chained record of a replication study."""

from mpreg.ledger.errors import MpregError

__all__ = ["MpregError"]
