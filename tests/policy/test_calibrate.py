"""The weight-calibration rule (policy.calibrate): pilot terms of a trained checkpoint."""

from __future__ import annotations

import pytest

from mpreg.ledger.errors import MpregError
from mpreg.policy.calibrate import PilotTerms, main, pilot_terms, rule_weights
from mpreg.policy.config import preset
from mpreg.policy.synthetic import make_demos
from mpreg.policy.train import train


@pytest.fixture(scope="module")
def pilot(demos, tmp_path_factory):
    out = tmp_path_factory.mktemp("pilot")
    return train(preset("smoke", iterations=30), demos, out, "neither", 0, progress=False)


@pytest.mark.slow
def test_pilot_terms_are_measured_and_reproducible(pilot, demos):
    a = pilot_terms(pilot.checkpoint, demos, batches=4, batch_size=32, seed=1)
    b = pilot_terms(pilot.checkpoint, demos, batches=4, batch_size=32, seed=1)
    c = pilot_terms(pilot.checkpoint, demos, batches=4, batch_size=32, seed=2)
    assert a == b
    assert a != c  # other batches, timesteps and noise
    assert a.diff > 0 and a.jerk > 0 and a.curvature > 0
    assert a.checkpoint_sha256 == pilot.sha256
    assert a.demos_sha256 == demos.sha256
    # an untrained-for checkpoint of the same network predicts noise worse than a trained one
    more = train(
        preset("smoke", iterations=120),
        demos,
        pilot.checkpoint.parent.parent / "longer",
        "neither",
        0,
        progress=False,
    )
    assert pilot_terms(more.checkpoint, demos, 4, 32, 1).diff < a.diff


def test_rule_weights_scale_each_term_to_the_fraction_of_l_diff():
    p = [
        PilotTerms(0.02, 1.0, 0.03, 50, 256, "a", "d"),
        PilotTerms(0.018, 0.9, 0.031, 50, 256, "b", "d"),
    ]
    r = rule_weights(p, 0.15)
    assert r["diff"] == pytest.approx(0.019)
    assert r["jerk"] * r["jerk_term"] == pytest.approx(0.15 * r["diff"])
    assert r["curvature"] * r["curvature_term"] == pytest.approx(0.15 * r["diff"])
    assert r["generic"] == r["jerk"]
    # version 2.0.0's published arithmetic: 0.15 * 0.0228 / 0.987 and 0.15 * 0.0228 / 0.0305
    v2 = rule_weights([PilotTerms(0.0228, 0.987, 0.0305, 50, 256, "", "")])
    assert round(v2["jerk"], 4) == 0.0035 and round(v2["curvature"], 2) == 0.11
    with pytest.raises(MpregError):
        rule_weights([])
    with pytest.raises(MpregError):
        rule_weights(p, 1.5)
    with pytest.raises(MpregError):
        rule_weights([PilotTerms(0.02, 0.0, 0.03, 1, 1, "", "")])


def test_other_demonstrations_are_refused(pilot):
    other = make_demos(n_episodes=4, length=40, seed=5)
    with pytest.raises(MpregError, match="not the set"):
        pilot_terms(pilot.checkpoint, other, batches=1, batch_size=8)


def test_cli_fails_in_one_line(pilot, tmp_path, capsys):
    for args in ([str(tmp_path), str(tmp_path / "missing.pt")],
                 [str(tmp_path / "no-demos"), str(pilot.checkpoint)]):  # fmt: skip
        assert main(args) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and err.count("\n") == 1
