"""Golden pins: the canonical text and sha256 of every shipped protocol never change.

A locked protocol is identified by the sha256 of its canonical text, and published results
quote those hashes (docs/results), so a refactor of the parser or the serialiser must leave
every byte as it was. The expected texts in ``golden/`` and the hashes below were computed
with the code as it stood before ``ledger/protocol.py`` was split (issue 13); they are
regression pins of our own output. Regenerate only for a deliberate format change (it breaks
every locked ledger): ``python tests/replicate/test_golden_protocol.py``.
"""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

from replicate_synth import protocol_text  # noqa: E402

from mpreg.data import data_path  # noqa: E402
from mpreg.ledger.protocol import canonical_text, load_protocol, protocol_sha256  # noqa: E402

GOLDEN = Path(__file__).parent / "golden"

SHIPPED_SHA256 = {
    "paper-replication.toml": "09b29ca26073be7b5dace24b1641199d69acccef31f64dbf0c8ac1987b5fd727",
    "recovery-cpu.toml": "c3fb26566a6e821d3461c7e79d9ae2ec8efce4d284ff48f8d932e454b59a0c45",
    "sim-replication-cpu.toml": "bb5089162e5513c162d5d23cb9ad0deccd7ed200f0a1f28f22dbecf12187e4cb",
    "sim-replication-v3.toml": "6649d7a2b70249d343fae6af29f8d782f587463edad23e1d7042b3e3b60e3bc5",
    "smoke.toml": "3b3c8401411dff809619f837315b13d6058e610509634fab713122f25bf360cf",
    "walkthrough-cpu.toml": "956136c2a2463bbfd8989450b59516eaa1aefdaeba476234187ed23bdb251913",
    "walkthrough-smoke.toml": "61901c5fc4c773df76e48b3eea6538975772cee0b25095a6f94c7f9042519ab2",
}

# Protocols built in tests: the replicate fixtures' default, and one with every odd string
# the serialiser must escape the same way (newline, tab, quotes, backslash, non-ASCII), a
# declared non-canonical condition and an explicit sample size.
EDGE_CHANGES = {
    "identity.description": 'line one\nline "two"\twith a tab, a \\ and non-ASCII: é ü 試験',
    "identity.authors": ["Ada", "Émile O'Brien"],
    "conditions.fog": {"acts_on": ["image", "physics"], "description": "fog ☁",
                       "magnitudes": {"density": 0.25, "mode": "dense", "on": True,
                                      "levels": [1, 2.5, 3]}},
    "sample_size": {"p0": 0.3, "p1": 0.6, "target_power": 0.9, "rationale": "a\nb"},
    "analysis.secondary_adjustment": "none",
    "interruption.rule": "record",
    "provenance.our_choices": ["criteria.success.dwell_s", "conditions.fog.magnitudes"],
}  # fmt: skip
BUILT = {
    "replicate-fixture": (
        lambda: protocol_text(),
        "50f6b8651b149d16e38522a5b4190428cb7b34a134e1e954bf3909de934c5170",
    ),
    "edge-strings": (
        lambda: protocol_text(**EDGE_CHANGES),
        "63d85a3a36a456417f1887cbde3d1427b0cb53c1633ec691d11da37e2e79a745",
    ),
}


def _golden(name: str) -> str:
    return (GOLDEN / f"{name.removesuffix('.toml')}.canonical.toml").read_text(encoding="utf-8")


def test_every_shipped_protocol_is_pinned():
    shipped = sorted(p.name for p in data_path("protocols").iterdir() if p.suffix == ".toml")
    assert shipped == sorted(SHIPPED_SHA256)


@pytest.mark.parametrize("name", sorted(SHIPPED_SHA256))
def test_shipped_protocol_canonical_text_and_hash_unchanged(name):
    p = load_protocol(data_path("protocols", name))
    text = canonical_text(p)
    assert text == _golden(name)
    assert protocol_sha256(p) == SHIPPED_SHA256[name]
    assert protocol_sha256(text) == SHIPPED_SHA256[name]
    assert hashlib.sha256(_golden(name).encode("utf-8")).hexdigest() == SHIPPED_SHA256[name]


@pytest.mark.parametrize("name", sorted(SHIPPED_SHA256))
def test_golden_text_is_a_fixed_point(name):
    """The stored (canonical) text parses to the same protocol and serialises to itself."""
    text = _golden(name)
    assert canonical_text(load_protocol(text)) == text
    assert load_protocol(text) == load_protocol(data_path("protocols", name))


@pytest.mark.parametrize("name", sorted(BUILT))
def test_built_protocol_canonical_text_and_hash_unchanged(name):
    build, sha = BUILT[name]
    text = canonical_text(load_protocol(build()))
    assert text == _golden(name)
    assert protocol_sha256(text) == sha
    assert canonical_text(load_protocol(text)) == text


def _write() -> None:
    """Rewrite golden/ from today's code and print the hashes to paste above."""
    GOLDEN.mkdir(exist_ok=True)
    for name in sorted(SHIPPED_SHA256):
        text = canonical_text(load_protocol(data_path("protocols", name)))
        (GOLDEN / f"{name.removesuffix('.toml')}.canonical.toml").write_text(text, "utf-8")
        print(name, protocol_sha256(text))
    for name, (build, _) in sorted(BUILT.items()):
        text = canonical_text(load_protocol(build()))
        (GOLDEN / f"{name}.canonical.toml").write_text(text, "utf-8")
        print(name, protocol_sha256(text))


if __name__ == "__main__":
    _write()
