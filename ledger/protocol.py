"""The preregistered protocol: a TOML file, validated into typed dataclasses, locked by hash.

``load_protocol(path_or_text)`` parses and validates; every error is an ``MpregError`` that
names the offending key (``settings.full.weights.jerk: must be a number >= 0``).
``canonical_text(protocol)`` is the normalised TOML (every default filled in, comments
dropped, keys in a fixed order) that ``mpreg replicate init`` stores in the ledger;
``protocol_sha256`` is the sha256 of that text. Editing a comment does not change the hash;
changing any value does. The schema is documented in ``docs/protocol.md``.

This module is the public face; each job lives in its own module and is re-exported here:
``protocol_model`` (the dataclasses and vocabularies), ``protocol_parse`` (TOML -> validated
``Protocol``), ``protocol_canonical`` (the canonical text and its hash) and ``protocol_lock``
(locking in the ledger, reading locked protocols back).

What the trial runner needs from a locked protocol (``locked_protocol(ledger)``):

* ``protocol.setting(name).weights`` — the exact loss weights (``LossWeights`` field names);
* ``protocol.training_seed(slot["training_run"])`` — which checkpoint a slot uses;
* ``protocol.run_params(condition)`` — the JSON the runner stores in a trial's ``run_params``
  (criteria as ``EnvConfig`` field names, the condition's magnitudes, the observation mode);
* ``protocol.env_criteria()`` and ``protocol.condition(name).magnitudes``.
"""

from __future__ import annotations

from mpreg.ledger.protocol_canonical import (
    canonical_text,
    protocol_dict,
    protocol_sha256,
)
from mpreg.ledger.protocol_lock import (
    LockedProtocol,
    lock,
    locked_protocol,
)
from mpreg.ledger.protocol_model import (
    ACTS_ON,
    ADJUSTMENTS,
    ALTERNATIVES,
    ANY_DEMOS,
    DEFAULT_ACTS_ON,
    INTERRUPTION_RULES,
    INTERVALS,
    OBSERVATIONS,
    REGULARIZERS,
    STOPPING_RULES,
    TESTS,
    WEIGHT_KEYS,
    Analysis,
    Blinding,
    Condition,
    Conventions,
    Criteria,
    Design,
    Exclusions,
    Hypothesis,
    Identity,
    Interruption,
    Protocol,
    Randomisation,
    SampleSize,
    Setting,
    Stopping,
)
from mpreg.ledger.protocol_parse import (
    load_protocol,
)

__all__ = [
    "WEIGHT_KEYS",
    "REGULARIZERS",
    "ALTERNATIVES",
    "TESTS",
    "INTERVALS",
    "OBSERVATIONS",
    "ACTS_ON",
    "DEFAULT_ACTS_ON",
    "INTERRUPTION_RULES",
    "STOPPING_RULES",
    "ADJUSTMENTS",
    "ANY_DEMOS",
    "Identity",
    "Hypothesis",
    "Conventions",
    "Setting",
    "Condition",
    "Design",
    "Criteria",
    "Randomisation",
    "Blinding",
    "Stopping",
    "Exclusions",
    "Interruption",
    "SampleSize",
    "Analysis",
    "Protocol",
    "load_protocol",
    "canonical_text",
    "protocol_sha256",
    "protocol_dict",
    "LockedProtocol",
    "lock",
    "locked_protocol",
]
