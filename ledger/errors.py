"""The one error type every room raises for bad input; the CLI prints it as one line."""


class MpregError(Exception):
    """A user-facing error: its message is printed on one line, with a non-zero exit."""


class LedgerError(MpregError):
    """The ledger refused an operation or cannot be opened."""
