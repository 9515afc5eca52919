"""analysis.unit / primary_test / equivalence_margin / original_effect: optional, additive
keys. Absent, the protocol and its canonical text are as before (the golden hashes pin the
shipped ones); present, they round-trip through the canonical text and change its hash."""

from __future__ import annotations

import pytest
from replicate_synth import protocol_text

from mpreg.ledger.errors import MpregError
from mpreg.ledger.protocol import canonical_text, load_protocol, protocol_sha256


def test_absent_keys_mean_the_trial_level_reading():
    p = load_protocol(protocol_text())
    a = p.analysis
    assert (a.unit, a.primary_test, a.equivalence_margin, a.original_effect) == (
        "trial", "", None, None,
    )  # fmt: skip
    assert a.declared() == {}
    assert "\nunit =" not in canonical_text(p) and "equivalence_margin" not in canonical_text(p)


def test_declared_keys_round_trip_and_change_the_hash():
    base = load_protocol(protocol_text())
    text = protocol_text(**{
        "analysis.unit": "run", "analysis.primary_test": "permutation",
        "analysis.equivalence_margin": 0.05, "analysis.original_effect": 0.05,
    })  # fmt: skip
    p = load_protocol(text)
    want = {"unit": "run", "primary_test": "permutation", "equivalence_margin": 0.05,
            "original_effect": 0.05}  # fmt: skip
    assert p.analysis.declared() == want
    canon = canonical_text(p)
    assert load_protocol(canon) == p and canonical_text(load_protocol(canon)) == canon
    assert protocol_sha256(p) != protocol_sha256(base)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"analysis.unit": "checkpoint"}, "analysis.unit"),
        ({"analysis.unit": "run", "analysis.primary_test": "welch"}, "analysis.primary_test"),
        ({"analysis.primary_test": "glmm"}, 'needs unit = "run"'),
        ({"analysis.equivalence_margin": 0.0}, "analysis.equivalence_margin"),
        ({"analysis.equivalence_margin": 1.5}, "analysis.equivalence_margin"),
        ({"analysis.original_effect": "big"}, "analysis.original_effect"),
    ],
)
def test_bad_values_name_the_key(changes, message):
    with pytest.raises(MpregError, match=message.replace(".", r"\.")):
        load_protocol(protocol_text(**changes))
