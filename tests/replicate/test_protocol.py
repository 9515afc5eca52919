"""Protocol schema: shipped files validate, canonical text round-trips, errors name the key."""

from __future__ import annotations

import pytest
from replicate_synth import protocol_text

from mpreg.data import data_path
from mpreg.ledger.errors import MpregError
from mpreg.ledger.protocol import (
    WEIGHT_KEYS,
    canonical_text,
    load_protocol,
    lock,
    protocol_sha256,
)


@pytest.mark.parametrize("name", ["paper-replication.toml", "smoke.toml"])
def test_shipped_protocols_validate_and_round_trip(name):
    p = load_protocol(data_path("protocols", name))
    text = canonical_text(p)
    assert load_protocol(text) == p
    assert canonical_text(load_protocol(text)) == text
    assert protocol_sha256(p) == protocol_sha256(text)


def test_paper_protocol_is_the_papers_design():
    p = load_protocol(data_path("protocols", "paper-replication.toml"))
    assert p.setting_names == ("full", "jerk_only", "curvature_only", "neither", "generic")
    assert p.condition_names == ("seen", "geometry", "pose", "lighting")
    assert p.design.trials_per_cell == 20 and p.trials_per_setting() == 80
    assert p.design.training_runs_per_setting >= 2 and p.design.demonstrations == 15
    assert (p.primary.treatment, p.primary.control, p.primary.alternative) == (
        "jerk_only",
        "neither",
        "larger",
    )
    assert p.primary.alpha == 0.05
    assert p.inert_conditions() == ()
    assert "criteria.success" in p.our_choices


def test_smoke_protocol_defaults():
    p = load_protocol(data_path("protocols", "smoke.toml"))
    assert p.design.observation == "state" and p.design.policy_preset == "smoke"
    assert (p.primary.treatment, p.primary.control, p.primary.alternative) == (
        "jerk_only",
        "neither",
        "larger",
    )
    assert p.inert_conditions() == ("lighting",)
    assert p.design.training_seeds == (0,) and not p.design.demos_pinned


def test_weights_match_policy_loss_weights():
    from dataclasses import fields

    from mpreg.policy.config import LossWeights, setting_weights

    assert set(WEIGHT_KEYS) == {f.name for f in fields(LossWeights)}
    p = load_protocol(data_path("protocols", "paper-replication.toml"))
    for s in p.settings:
        w = LossWeights.from_dict(s.weights)
        assert set(w.active()) == set(s.regularizers) | {"bc", "eqv"}
        # the shipped weights are the policy's per-setting defaults (one active-term pattern)
        assert set(setting_weights(s.name).active()) == set(w.active())


def test_run_params_carry_criteria_and_magnitudes():
    p = load_protocol(data_path("protocols", "paper-replication.toml"))
    rp = p.run_params("geometry", "f" * 64)
    assert rp["criteria"] == p.env_criteria()
    assert rp["criteria"]["task_budget_s"] == 25.0
    assert rp["condition"]["magnitudes"]["clearance_m"] == 0.0005
    assert rp["observation"] == "image" and rp["protocol_sha256"] == "f" * 64


def test_comment_edits_do_not_change_the_hash_value_edits_do():
    text = data_path("protocols", "smoke.toml").read_text()
    a = protocol_sha256(load_protocol(text))
    b = protocol_sha256(load_protocol("# another comment\n" + text))
    c = protocol_sha256(load_protocol(text.replace("dwell_s = 0.5", "dwell_s = 0.6")))
    assert a == b != c


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"settings.full.weights.jerk": -1.0}, "settings.full.weights.jerk: must be a number >= 0"),
        ({"settings.full.weights.jerk": "a"}, "settings.full.weights.jerk: must be a number"),
        ({"settings.full.weights.eqv": None}, "settings.full.weights.eqv: missing"),
        ({"settings.full.weights.lbc": 1.0}, "settings.full.weights.lbc: unknown key"),
        ({"settings.neither.weights.bc": 0.2}, "settings.neither.weights.bc: must equal"),
        ({"settings.jerk_only.regularizers": []}, "settings.jerk_only.regularizers: omits jerk"),
        ({"settings.neither.regularizers": ["jerk"]}, "settings.neither.weights.jerk: must be > 0"),
        ({"design.trials_per_cell": 0}, "design.trials_per_cell: must be an integer >= 1"),
        ({"design.trails_per_cell": 3}, "design.trails_per_cell: unknown key"),
        ({"design.observation": "rgb"}, "design.observation: must be one of image, state"),
        ({"design.demos_sha256": "abc"}, "design.demos_sha256: must be 64 hex digits"),
        ({"design.training_seeds": [1, 1]}, "design.training_seeds: must be 2 distinct"),
        (
            {"design.training_seeds": [-1, 2]},
            "design.training_seeds: must be 2 distinct integers in 0..",
        ),
        (
            {"design.training_seeds": [1, 2**63]},
            "design.training_seeds: must be 2 distinct integers in 0..",
        ),
        (
            {"criteria.success.task_budget_s": 0},
            "criteria.success.task_budget_s: must be a number > 0",
        ),
        (
            {"criteria.abort.workspace_low": [0, 0]},
            "criteria.abort.workspace_low: must be a list of 3",
        ),
        ({"criteria.abort.force_limit_n": None}, "criteria.abort.force_limit_n: missing"),
        ({"randomisation.seed": None}, "randomisation.seed: missing"),
        ({"interruption.rule": "skip"}, "interruption.rule: must be one of rerun, record"),
        (
            {"hypotheses.primary": {"treatment": "jerk", "control": "neither"}},
            "hypotheses.primary.treatment: unknown setting 'jerk'",
        ),
        (
            {"hypotheses.primary": {"treatment": "full", "control": "neither", "alpha": 0.7}},
            "hypotheses.primary.alpha: must be a number < 0.5",
        ),
        (
            {
                "hypotheses.primary": {
                    "treatment": "full",
                    "control": "neither",
                    "alternative": "greater",
                }
            },
            "hypotheses.primary.alternative: must be one of larger",
        ),
        ({"conditions.glare": {}}, "conditions.glare.acts_on: missing"),
        ({"identity.title": ""}, "identity.title: must not be empty"),
        ({"provenance.our_choices": ["design.nothing"]}, "provenance.our_choices[0]"),
    ],
)
def test_validation_errors_name_the_key(changes, message):
    with pytest.raises(MpregError) as exc:
        load_protocol(protocol_text(**changes))
    assert str(exc.value).startswith(message), str(exc.value)


def test_not_toml_and_missing_file(tmp_path):
    with pytest.raises(MpregError, match="not valid TOML"):
        load_protocol("[identity\n")
    with pytest.raises(MpregError, match="not found"):
        load_protocol(tmp_path / "nope.toml")


def test_lock_rules(sqlite_url):
    from mpreg.ledger.store import Ledger

    with Ledger.init(sqlite_url) as lg:
        p = load_protocol(protocol_text())
        lp = lock(lg, p)
        assert lp.sha256 == protocol_sha256(p) and lp.text == canonical_text(p)
        with pytest.raises(MpregError, match="already locked"):
            lock(lg, p)
        edited = load_protocol(protocol_text(**{"criteria.success.dwell_s": 1.0}))
        with pytest.raises(MpregError, match="--amends 1"):
            lock(lg, edited)
        with pytest.raises(MpregError, match="needs a reason"):
            lock(lg, edited, amends_id=1, reason="  ")
        with pytest.raises(MpregError, match="no locked protocol"):
            lock(lg, edited, amends_id=7, reason="x")
        lp2 = lock(lg, edited, amends_id=1, reason="longer dwell")
        assert (lp2.id, lp2.amends_id, lp2.amendment_reason) == (2, 1, "longer dwell")
        with pytest.raises(MpregError, match="protocol 2 is the one in force"):
            lock(
                lg,
                load_protocol(protocol_text(**{"criteria.success.dwell_s": 2.0})),
                amends_id=1,
                reason="again",
            )
        # the ledger's vocabulary follows the protocol in force
        assert lg.vocabulary().settings == p.setting_names
