"""One ledger URL value per open (`mpreg.ledger.url.LedgerURL`): resolved and parsed once,
carrying its backend, SQLite path and masked display form."""

from __future__ import annotations

from pathlib import Path

import pytest

from mpreg.ledger import url as U
from mpreg.ledger.errors import LedgerURLError
from mpreg.ledger.store import Ledger


def test_an_open_parses_its_url_once(sqlite_url, monkeypatch):
    Ledger.init(sqlite_url).close()
    calls = []
    real = U.parse_url

    def counting(text: str):
        calls.append(text)
        return real(text)

    monkeypatch.setattr(U, "parse_url", counting)
    with Ledger.open(sqlite_url, read_only=True) as lg:
        assert lg.location.raw == sqlite_url and lg.location.backend == "sqlite"
        assert lg.count() == 0
    assert calls == [sqlite_url]


def test_the_value_carries_backend_path_and_masked_display(tmp_path):
    f = tmp_path / "l.db"
    loc = U.LedgerURL.of(f"sqlite:///{f}")
    assert (loc.backend, loc.path, str(loc)) == ("sqlite", Path(f), f"sqlite:///{f}")
    pg = U.LedgerURL.of("postgresql+psycopg://alice:s3cret@db.example/mpreg")
    assert pg.backend == "postgresql" and pg.path is None
    assert "s3cret" not in pg.display and "alice" in pg.display
    assert U.LedgerURL.of(pg) is pg  # a value is passed on, not parsed again


def test_the_default_and_env_resolve_once(monkeypatch, tmp_path):
    monkeypatch.setenv("MPREG_LEDGER", f"sqlite:///{tmp_path / 'env.db'}")
    assert U.LedgerURL.of(None).path == tmp_path / "env.db"
    monkeypatch.setenv("MPREG_LEDGER", " ")
    with pytest.raises(LedgerURLError, match="set but empty"):
        U.LedgerURL.of(None)
    with pytest.raises(LedgerURLError, match="in-memory"):
        U.LedgerURL.of("sqlite://")
