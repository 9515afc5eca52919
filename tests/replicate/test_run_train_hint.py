"""`mpreg run`'s hint for a missing checkpoint is a command that, followed, trains what the
locked protocol declares (issue 27, item 4): ``train --locked``, never ``--setting/--seed``
(which trains the default preset and weights), with ``--demos`` only when mpreg does not ship
the pinned demonstrations."""

from __future__ import annotations

import pytest
from replicate_synth import protocol_text
from typer.testing import CliRunner

from mpreg.cli.main import app
from mpreg.sim.demos import shipped_demos


def _run_error(study) -> str:
    r = CliRunner().invoke(app, ["run", "--ledger", study.url])
    assert r.exit_code != 0 and "Traceback" not in r.output, r.output
    return r.stderr


def test_hint_for_a_shipped_pin_is_train_locked(make_study):
    pin = shipped_demos()[0].sha256
    study = make_study(protocol_text(**{"design.demos_sha256": pin}))
    err = _run_error(study)
    assert "no checkpoint for setting" in err
    assert "(train it: mpreg train --locked --ledger URL)" in err
    assert "--setting" not in err and "--seed" not in err and "--demos" not in err


def test_hint_for_an_unshipped_pin_asks_for_the_pinned_demos(make_study):
    study = make_study()  # pins sha256(b"demos"): no shipped copy
    err = _run_error(study)
    pin = study.protocol.design.demos_sha256
    assert "mpreg train --locked --demos DIR --ledger URL, DIR holding the pinned " in err
    assert f"demonstrations {pin[:12]}..." in err
    assert "--setting" not in err


def test_hint_without_a_pin_asks_for_demos(make_study):
    study = make_study(protocol_text(**{"design.demos_sha256": "any"}))
    assert "(train it: mpreg train --locked --demos DIR --ledger URL)" in _run_error(study)


@pytest.mark.parametrize("pin", ["shipped", "unshipped", "any"])
def test_replicate_status_names_the_same_training_command(make_study, pin):
    """`replicate status`'s next step is the command `run` suggests: `--demos DIR` only when
    mpreg does not ship the pinned demonstrations (train --locked uses the shipped copy)."""
    from mpreg.runner.plan import train_hint
    from mpreg.runner.study import study_status

    changes = {"shipped": {"design.demos_sha256": shipped_demos()[0].sha256},
               "unshipped": {}, "any": {"design.demos_sha256": "any"}}[pin]  # fmt: skip
    study = make_study(protocol_text(**changes), schedule=False)  # no checkpoint registered
    st = study_status(study.ledger)
    assert st["trainings"]["registered"] == 0 < st["trainings"]["expected"]
    assert st["next"] == f"train what is missing: {train_hint(study.protocol)}"
    assert ("--demos" in st["next"]) is (pin != "shipped")
    assert (pin == "shipped") is (st["next"] == "train what is missing: mpreg train --locked "
                                  "--ledger URL")  # fmt: skip
