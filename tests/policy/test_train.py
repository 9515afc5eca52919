"""Smoke training, checkpoints, determinism, resuming, the ledger and the CLI."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mpreg.ledger.errors import MpregError
from mpreg.policy.checkpoint import checkpoint_sha256, load_policy, read_checkpoint
from mpreg.policy.config import LossWeights, preset, setting_weights
from mpreg.policy.train import LAST, train


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory, demos):
    out = tmp_path_factory.mktemp("smoke")
    cfg = preset("smoke", iterations=60)
    return cfg, out, train(cfg, demos, out, "full", seed=3, progress=False)


def test_smoke_training_lowers_the_loss(smoke_run):
    _, _, res = smoke_run
    hist = res.loss_history
    assert res.iterations == 60 and len(hist) == 12
    first = np.mean([h["diff"] for h in hist[:2]])
    last = np.mean([h["diff"] for h in hist[-2:]])
    assert last < first
    assert {"diff", "bc", "jerk", "curvature", "eqv", "loss"} <= set(hist[-1])


def test_checkpoint_records_the_run_and_acts(smoke_run, demos):
    cfg, out, res = smoke_run
    assert res.sha256 == checkpoint_sha256(res.checkpoint)
    meta = read_checkpoint(res.checkpoint)["meta"]
    assert meta["setting"] == "full"
    assert meta["weights"] == setting_weights("full").to_dict()
    assert meta["training_seed"] == 3
    assert meta["demos_sha256"] == demos.sha256
    assert meta["iterations"] == 60
    assert meta["config"] == cfg.to_dict()
    assert meta["software_version"]
    from mpreg.ledger.version import library_versions

    assert meta["libraries"] == library_versions()
    assert {"python", "numpy", "mujoco", "torch"} <= set(meta["libraries"])
    assert set(meta["normalization"]) == {"state", "action"}
    runner = load_policy(res.checkpoint)
    assert runner.meta["sha256"] == res.sha256
    ep = demos.episodes[0]

    def rollout(seed):
        runner.reset(seed=seed)
        return np.stack([runner.act({"state": ep["state"][i]}) for i in range(10)])

    a = rollout(7)
    assert a.shape == (10, 11) and a.dtype == np.float32 and np.isfinite(a).all()
    np.testing.assert_array_equal(a, rollout(7))  # deterministic given the seed
    assert not np.array_equal(a, rollout(8))
    chunk = runner.predict_chunk()
    assert chunk.shape == (16, 11)


def test_same_seed_same_weights_and_sha(smoke_run, demos, tmp_path):
    cfg, _, res = smoke_run
    again = train(cfg, demos, tmp_path / "again", "full", seed=3, progress=False)
    assert again.sha256 == res.sha256
    other = train(
        cfg.replace(iterations=10), demos, tmp_path / "other", "full", seed=4, progress=False
    )
    a = read_checkpoint(res.checkpoint)["state_dict"]
    b = read_checkpoint(other.checkpoint)["state_dict"]
    assert any(not torch.equal(a[k], b[k]) for k in a)


def test_resume_after_interruption_matches_uninterrupted(demos, tmp_path):
    cfg = preset("smoke", iterations=30, checkpoint_every=10)
    w = LossWeights(bc=0.1, jerk=3e-4, eqv=0.1)
    full = train(cfg, demos, tmp_path / "a", "jerk_only", 1, weights=w, progress=False)
    part = train(
        cfg, demos, tmp_path / "b", "jerk_only", 1, weights=w, progress=False, stop_after=20
    )
    assert part.sha256 == "" and (tmp_path / "b" / LAST).exists()
    resumed = train(cfg, demos, tmp_path / "b", "jerk_only", 1, weights=w, progress=False)
    assert resumed.resumed_from == 20
    assert resumed.sha256 == full.sha256
    assert read_checkpoint(resumed.checkpoint)["meta"]["weights"] == w.to_dict()
    with pytest.raises(MpregError, match="different training run"):
        train(cfg, demos, tmp_path / "b", "jerk_only", 2, weights=w, progress=False)


@pytest.mark.parametrize(
    "image_policy",
    [
        {"resnet_base_width": 8},
        {"image_trunk": "small", "image_channels": [8, 8, 16, 16]},  # the cpu-image trunk
    ],
)
def test_image_observations_train_and_act(tmp_path, image_policy):
    from mpreg.policy.synthetic import make_demos

    ds = make_demos(n_episodes=2, length=20, seed=1, image=True, image_size=40)
    cfg = preset("smoke", iterations=3).replace(
        policy={"obs_mode": "image", "image_crop": [32, 32], **image_policy}
    )
    res = train(cfg, ds, tmp_path, "neither", 0, progress=False)
    trunk = load_policy(res.checkpoint).model.image_enc.trunk
    assert type(trunk).__name__ == (
        "SmallConvTrunk" if image_policy.get("image_trunk") else "ResNet18"
    )
    runner = load_policy(res.checkpoint)
    ep = ds.episodes[0]
    runner.reset(seed=0)
    a = runner.act({"state": ep["state"][0], "image": ep["image"][0]})
    assert a.shape == (11,) and np.isfinite(a).all()
    assert runner.meta["state_indices"] == list(range(16))  # proprioception only
    with pytest.raises(MpregError):
        runner.act({"state": ep["state"][1]})


def test_bad_input(demos, tmp_path):
    cfg = preset("smoke", iterations=2)
    with pytest.raises(MpregError, match="unknown setting"):
        train(cfg, demos, tmp_path, "bogus", 0, progress=False)
    with pytest.raises(MpregError, match="not found"):
        train(cfg, tmp_path / "missing", tmp_path, "full", 0, progress=False)
    with pytest.raises(MpregError, match="image"):
        train(
            cfg.replace(policy={"obs_mode": "image"}),
            demos,
            tmp_path / "x",
            "full",
            0,
            progress=False,
        )


def test_ledger_registration(demos, tmp_path):
    from mpreg.ledger import store

    url = f"sqlite:///{tmp_path / 'ledger.db'}"
    store.Ledger.init(url).close()
    res = train(
        preset("smoke", iterations=4),
        demos,
        tmp_path / "run",
        "generic",
        2,
        progress=False,
        ledger_url=url,
    )
    with store.Ledger.open(url) as lg:
        row = lg.checkpoint(res.sha256)
    assert row is not None and row["setting"] == "generic"
    assert row["training_seed"] == 2 and row["iterations"] == 4
    assert row["demos_sha256"] == demos.sha256


def test_cli_train(tmp_path):
    from typer.testing import CliRunner

    from mpreg.cli.main import app
    from mpreg.sim import demos as demos_mod

    d = tmp_path / "demos"
    demos_mod.record_demos(d, 2, seed=0)
    runner = CliRunner()

    def train(setting="full", preset="smoke", demos=d, *extra):
        args = ["train", "--setting", setting, "--seed", "0", "--preset", preset,
                "--demos", str(demos), *extra]  # fmt: skip
        return runner.invoke(app, args)

    r = train(setting="bogus")
    assert r.exit_code == 2 and "unknown setting" in r.output
    r = train(preset="nope")
    assert r.exit_code == 2 and "unknown preset" in r.output
    r = train("full", "smoke", tmp_path / "missing")
    assert r.exit_code == 2 and "not found" in r.output
    r = train("full", "smoke", d, "--out", str(tmp_path / "run"), "--iterations", "5", "-q")
    assert r.exit_code == 0, r.output
    path, sha = r.stdout.strip().splitlines()[-1].split("\t")
    assert checkpoint_sha256(path) == sha
    # integration: a policy trained on recorded sim demos acts on a sim observation
    from mpreg.sim.env import EnvConfig, InsertionEnv

    env = InsertionEnv(EnvConfig())
    obs, _ = env.reset(0)
    pol = load_policy(path)
    pol.reset(seed=0)
    a = pol.act(obs)
    env.step(a)
    env.close()
    assert a.shape == (11,) and np.isfinite(a).all()
