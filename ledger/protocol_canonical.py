"""The canonical form of a protocol: the exact text that is stored, hashed and locked.

``canonical_text`` is normalised TOML (every default filled in, comments dropped, keys in a
fixed order); ``protocol_sha256`` is the sha256 of that text. Editing a comment does not
change the hash; changing any value does. Golden tests pin the text and hash of every shipped
protocol (``tests/replicate/test_golden_protocol.py``): this module must not change them.
"""

from __future__ import annotations

import hashlib
from typing import Any

from mpreg.ledger.protocol_model import WEIGHT_KEYS, Conventions, Hypothesis, Protocol


def _hyp_dict(h: Hypothesis) -> dict[str, Any]:
    return {
        "name": h.name, "statement": h.statement, "treatment": h.treatment, "control": h.control,
        "alternative": h.alternative, "alpha": h.alpha, "test": h.test, "interval": h.interval,
        "confidence": h.confidence,
    }  # fmt: skip


def protocol_dict(p: Protocol) -> dict[str, Any]:
    """The full protocol as plain TOML-able data, in canonical key order."""
    c = p.conventions
    out: dict[str, Any] = {
        "identity": {
            "title": p.identity.title,
            "version": p.identity.version,
            "authors": list(p.identity.authors),
            "replicates": p.identity.replicates,
            "description": p.identity.description,
            # optional, only when set: the text and hash of a protocol without it unchanged
            **({"registration": p.identity.registration} if p.identity.registration else {}),
        },
        "hypotheses": {
            "primary": _hyp_dict(p.primary),
            "secondary": [_hyp_dict(h) for h in p.secondary],
        },
        "conventions": {k: getattr(c, k) for k in Conventions.__dataclass_fields__},
        "settings": {
            s.name: {
                "label": s.label,
                "description": s.description,
                "regularizers": list(s.regularizers),
                "weights": {k: s.weights[k] for k in WEIGHT_KEYS},
            }
            for s in p.settings
        },
        "conditions": {
            x.name: {
                "description": x.description,
                "acts_on": list(x.acts_on),
                "magnitudes": dict(x.magnitudes),
            }
            for x in p.conditions
        },
        "design": {
            "trials_per_cell": p.design.trials_per_cell,
            "training_runs_per_setting": p.design.training_runs_per_setting,
            "training_seeds": list(p.design.training_seeds),
            "demonstrations": p.design.demonstrations,
            "demos_sha256": p.design.demos_sha256,
            "observation": p.design.observation,
            "policy_preset": p.design.policy_preset,
            **p.design.declared_mode(),  # optional, only when set: shipped hashes unchanged
        },
        "criteria": {
            "success": {
                "task_budget_s": p.criteria.task_budget_s,
                "seat_tolerance_m": p.criteria.seat_tolerance_m,
                "dwell_s": p.criteria.dwell_s,
            },
            "abort": {
                "force_limit_n": p.criteria.force_limit_n,
                "workspace_low": list(p.criteria.workspace_low),
                "workspace_high": list(p.criteria.workspace_high),
            },
        },
        "randomisation": {"scheme": p.randomisation.scheme, "seed": p.randomisation.seed},
        "blinding": {
            "enabled": p.blinding.enabled,
            "code_length": p.blinding.code_length,
            "description": p.blinding.description,
        },
        "stopping": {"rule": p.stopping.rule, "description": p.stopping.description},
        "exclusions": {
            "reasons": list(p.exclusions.reasons),
            "description": p.exclusions.description,
        },
        "interruption": {"rule": p.interruption.rule, "description": p.interruption.description},
        "analysis": {
            "secondary_adjustment": p.analysis.secondary_adjustment,
            "consistency_alpha": p.analysis.consistency_alpha,
            "original_counts": p.analysis.original_counts,
            **p.analysis.declared(),  # optional keys, only when set: shipped hashes unchanged
        },
        "provenance": {"our_choices": list(p.our_choices)},
    }
    if p.sample_size is not None:
        out["sample_size"] = {
            "p0": p.sample_size.p0,
            "p1": p.sample_size.p1,
            "target_power": p.sample_size.target_power,
            "rationale": p.sample_size.rationale,
        }
    return out


def canonical_text(protocol: Protocol) -> str:
    """The normalised TOML text that is stored and hashed (defaults filled in, no comments)."""
    import tomli_w

    header = "# mpreg protocol, canonical form: the sha256 of this exact text locks it.\n"
    return header + tomli_w.dumps(protocol.to_dict(), multiline_strings=False)


def protocol_sha256(protocol_or_text: Protocol | str) -> str:
    """sha256 (hex) of a protocol's canonical text (or of a canonical text given as a str)."""
    text = (
        protocol_or_text if isinstance(protocol_or_text, str) else canonical_text(protocol_or_text)
    )
    return hashlib.sha256(text.encode("utf-8")).hexdigest()
