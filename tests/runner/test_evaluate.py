"""Competence measurement outside a ledger (runner.evaluate): same episodes as a sim trial."""

from __future__ import annotations

import pytest

from mpreg.analysis.intervals import wilson
from mpreg.ledger.errors import MpregError


def test_evaluate_checkpoint_counts_real_rollouts(trained_study, tmp_path):
    from mpreg.runner.evaluate import evaluate_checkpoint

    from .conftest import fast_protocol_text

    proto = tmp_path / "fast.toml"
    proto.write_text(fast_protocol_text())
    ckpt = next(p for p in trained_study["root"].rglob("policy.pt") if "neither" in str(p))
    res = evaluate_checkpoint(ckpt, proto, ["seen", "pose"], n=2, seed0=7)
    assert [r.condition for r in res] == ["seen", "pose"]
    for r in res:
        assert r.n == 2 and 0 <= r.successes <= 2
        assert r.wilson == wilson(r.successes, r.n)
        # every failure is accounted for by the phase it reached
        assert sum(r.phases.values()) == r.n - r.successes
    again = evaluate_checkpoint(ckpt, proto, ["seen", "pose"], n=2, seed0=7)
    assert [(r.successes, r.phases) for r in again] == [(r.successes, r.phases) for r in res]
    # inference-time ablations on the same weights run; unknown settings are refused
    inf = {"ddim_clipped_eps": True, "action_horizon": 4, "num_inference_steps": 5}
    other = evaluate_checkpoint(ckpt, proto, ["seen"], n=1, seed0=7, inference=inf)
    assert other[0].n == 1
    # ... and never leak into a later evaluation of the same checkpoint in this process
    after = evaluate_checkpoint(ckpt, proto, ["seen", "pose"], n=2, seed0=7)
    assert [(r.successes, r.phases) for r in after] == [(r.successes, r.phases) for r in res]
    with pytest.raises(MpregError, match="not an inference setting"):
        evaluate_checkpoint(ckpt, proto, ["seen"], n=1, inference={"lr": 1.0})
    with pytest.raises(MpregError, match="action_horizon"):
        evaluate_checkpoint(ckpt, proto, ["seen"], n=1, inference={"action_horizon": 99})
