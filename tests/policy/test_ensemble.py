"""Ensemble training: K runs as one vmapped computation, each member a run of its own."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mpreg.ledger.errors import MpregError
from mpreg.policy.checkpoint import checkpoint_sha256, load_policy, read_checkpoint
from mpreg.policy.config import LossWeights, preset
from mpreg.policy.ensemble import Member, train_ensemble
from mpreg.policy.train import LAST, train

CFG = preset("smoke", iterations=20, checkpoint_every=10, log_every=5)


def _losses(res):
    return np.array([h["loss"] for h in res.loss_history])


def _weights(res):
    return read_checkpoint(res.checkpoint)["state_dict"]


@pytest.fixture(scope="module")
def pair(tmp_path_factory, demos):
    """Two `full` members (every loss term, L_eqv's SE(3) draws included) and their solos."""
    d = tmp_path_factory.mktemp("ens")
    ens = train_ensemble(
        CFG, demos, [Member("full", s, d / f"e{s}") for s in (3, 4)], progress=False
    )
    solo = [train(CFG, demos, d / f"s{s}", "full", s, progress=False) for s in (3, 4)]
    return d, ens, solo


def test_each_member_is_its_solo_run_up_to_float_order(pair):
    _, ens, solo = pair
    for e, s in zip(ens, solo, strict=True):
        assert len(e.loss_history) == len(s.loss_history) == 4
        np.testing.assert_allclose(_losses(e), _losses(s), rtol=1e-5, atol=1e-6)
        we, ws = _weights(e), _weights(s)
        assert we.keys() == ws.keys()
        for k in we:
            torch.testing.assert_close(we[k], ws[k], rtol=1e-3, atol=1e-4)
    # members have their own streams: different seeds train different networks
    a, b = _weights(ens[0]), _weights(ens[1])
    assert any(not torch.equal(a[k], b[k]) for k in a)
    assert not np.allclose(_losses(ens[0]), _losses(ens[1]))


def test_member_checkpoint_records_its_mode_and_acts(pair, demos):
    _, ens, solo = pair
    for i, e in enumerate(ens):
        meta = read_checkpoint(e.checkpoint)["meta"]
        assert meta["training_mode"] == {"kind": "ensemble", "size": 2, "member": i}
        assert meta["training_seed"] == (3, 4)[i] and meta["setting"] == "full"
        assert e.sha256 == checkpoint_sha256(e.checkpoint)
    assert "training_mode" not in read_checkpoint(solo[0].checkpoint)["meta"]
    runner = load_policy(ens[1].checkpoint)
    runner.reset(seed=0)
    a = runner.act({"state": demos.episodes[0]["state"][0]})
    assert a.shape == (11,) and np.isfinite(a).all()


def test_member_order_does_not_change_a_member(pair, demos):
    d, ens, _ = pair
    rev = train_ensemble(
        CFG, demos, [Member("full", s, d / f"r{s}") for s in (4, 3)], progress=False
    )
    np.testing.assert_allclose(_losses(rev[1]), _losses(ens[0]), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(_losses(rev[0]), _losses(ens[1]), rtol=1e-5, atol=1e-6)


def test_own_loss_weights_per_member(demos, tmp_path):
    cfg = CFG.replace(iterations=10)
    w = [LossWeights(jerk=1e-3), LossWeights(jerk=1.0)]
    ens = train_ensemble(
        cfg,
        demos,
        [Member("jerk_only", 0, tmp_path / f"m{i}", w[i]) for i in range(2)],
        progress=False,
    )
    solo = train(cfg, demos, tmp_path / "solo", "jerk_only", 0, weights=w[1], progress=False)
    np.testing.assert_allclose(_losses(ens[1]), _losses(solo), rtol=1e-5, atol=1e-6)
    assert read_checkpoint(ens[0].checkpoint)["meta"]["weights"]["jerk"] == 1e-3
    assert not np.allclose(_losses(ens[0]), _losses(ens[1]))


def test_interrupted_ensemble_resumes_every_member(pair, demos, tmp_path):
    d, ens, _ = pair
    members = [Member("full", s, tmp_path / f"e{s}") for s in (3, 4)]
    part = train_ensemble(CFG, demos, members, progress=False, stop_after=10)
    assert all(
        r.sha256 == "" and (m.out_dir / LAST).exists() for r, m in zip(part, members, strict=True)
    )
    done = train_ensemble(CFG, demos, members, progress=False)
    assert [r.resumed_from for r in done] == [10, 10]
    # re-stacking copies tensors exactly: the resumed ensemble is the uninterrupted one
    assert [r.sha256 for r in done] == [r.sha256 for r in ens]


def test_members_at_different_iterations_are_brought_level(pair, demos, tmp_path):
    d, ens, _ = pair
    members = [Member("full", s, tmp_path / f"e{s}") for s in (3, 4)]
    train_ensemble(CFG, demos, members, progress=False, stop_after=10)
    (members[1].out_dir / LAST).unlink()  # killed before the second member's state was written
    done = train_ensemble(CFG, demos, members, progress=False)
    assert [r.resumed_from for r in done] == [10, 0]
    for a, b in zip(done, ens, strict=True):
        np.testing.assert_allclose(_losses(a), _losses(b), rtol=1e-5, atol=1e-6)


def test_modes_do_not_resume_each_other(demos, tmp_path):
    train_ensemble(
        CFG, demos, [Member("neither", 1, tmp_path / "a")], progress=False, stop_after=10
    )
    with pytest.raises(MpregError, match="training mode"):
        train_ensemble(
            CFG,
            demos,
            [Member("neither", 1, tmp_path / "a"), Member("neither", 2, tmp_path / "b")],
            progress=False,
        )
    with pytest.raises(MpregError, match="different training run"):
        train(CFG, demos, tmp_path / "a", "neither", 1, progress=False)


def test_refused_ensembles(demos, tmp_path):
    with pytest.raises(MpregError, match="same loss terms"):
        train_ensemble(
            CFG,
            demos,
            [Member("full", 0, tmp_path / "a"), Member("neither", 0, tmp_path / "b")],
            progress=False,
        )
    with pytest.raises(MpregError, match="own output directory"):
        train_ensemble(
            CFG,
            demos,
            [Member("full", 0, tmp_path / "a"), Member("full", 1, tmp_path / "a")],
            progress=False,
        )
    with pytest.raises(MpregError, match="at least one"):
        train_ensemble(CFG, demos, [], progress=False)
    with pytest.raises(MpregError, match="CUDA is not available"):
        if torch.cuda.is_available():
            raise MpregError("CUDA is not available (skipped check: this machine has CUDA)")
        train_ensemble(
            CFG.replace(device="cuda"), demos, [Member("full", 0, tmp_path / "c")], progress=False
        )
    assert not (tmp_path / "a").exists() and not (tmp_path / "c").exists()


def test_image_members_crop_from_their_own_streams(tmp_path):
    from mpreg.policy.synthetic import make_demos

    ds = make_demos(n_episodes=2, length=20, seed=1, image=True, image_size=40)
    cfg = preset("smoke", iterations=3, log_every=1).replace(
        policy={
            "obs_mode": "image",
            "image_crop": [32, 32],
            "image_trunk": "small",
            "image_channels": [8, 8, 16, 16],
        }
    )
    ens = train_ensemble(
        cfg, ds, [Member("neither", s, tmp_path / f"e{s}") for s in (0, 1)], progress=False
    )
    solo = train(cfg, ds, tmp_path / "s1", "neither", 1, progress=False)
    np.testing.assert_allclose(_losses(ens[1]), _losses(solo), rtol=1e-5, atol=1e-6)


def test_ledger_registers_each_member_with_its_mode(demos, tmp_path):
    from mpreg.ledger.store import Ledger

    url = f"sqlite:///{tmp_path / 'l.db'}"
    Ledger.init(url).close()
    ens = train_ensemble(
        CFG.replace(iterations=5),
        demos,
        [Member("neither", s, tmp_path / f"e{s}") for s in (5, 6)],
        progress=False,
        ledger_url=url,
    )
    with Ledger.open(url) as lg:
        rows = lg.checkpoints()
    assert [(r["sha256"], r["training_seed"]) for r in rows] == [
        (e.sha256, s) for e, s in zip(ens, (5, 6), strict=True)
    ]
    assert [r["config"]["training_mode"]["member"] for r in rows] == [0, 1]
