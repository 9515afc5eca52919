"""The property tests' two Hypothesis profiles (tests/conftest.py): ``gate`` (the default, what
CI runs) draws the same examples every run; ``explore`` (``make fuzz``) draws fresh ones."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st


def _draws(profile: str) -> list[int]:
    """The integers one run of a property test under ``profile`` is given."""
    seen: list[int] = []

    @settings(settings.get_profile(profile), max_examples=25)
    @given(st.integers())
    def prop(x: int) -> None:
        seen.append(x)

    prop()
    return seen


def test_the_suite_runs_on_the_gate_profile_unless_told_otherwise(request):
    chosen = request.config.getoption("hypothesis_profile") or "gate"
    assert settings.default.derandomize is (chosen == "gate")
    assert settings.default.database is None or chosen != "gate"


def test_gate_draws_the_same_examples_every_run():
    first = _draws("gate")
    assert len(set(first)) > 5  # real draws, not one value
    assert _draws("gate") == first


def test_explore_draws_fresh_examples():
    assert _draws("explore") != _draws("explore")
