"""Fixtures for `mpreg replicate`: locked ledgers with a schedule (see replicate_synth)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

from replicate_synth import Study  # noqa: E402


@pytest.fixture
def study(tmp_path):
    s = Study(tmp_path)
    yield s
    s.ledger.close()


@pytest.fixture
def make_study(tmp_path):
    made = []

    def make(text: str | None = None, schedule: bool = True, sub: str = "s") -> Study:
        d = tmp_path / f"{sub}{len(made)}"
        d.mkdir()
        s = Study(d, text, schedule)
        made.append(s)
        return s

    yield make
    for s in made:
        s.ledger.close()
