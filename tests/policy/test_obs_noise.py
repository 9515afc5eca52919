"""TrainConfig.obs_noise_m (issue 23 item 3): Gaussian offsets on the observed points of each
training window, from the run's generator, labels unchanged; off by default and then absent
from the config, so every earlier run key and checkpoint keeps its meaning."""

from __future__ import annotations

import pytest
import torch

from mpreg.ledger.errors import MpregError
from mpreg.policy.checkpoint import read_checkpoint
from mpreg.policy.config import TrainConfig, preset
from mpreg.policy.train import draw_batch, noisy_points, prepare, train


def test_offsets_move_points_only_once_per_window():
    groups = [("point", [0, 1, 2]), ("rot6d", [3, 4, 5, 6, 7, 8]), ("point", [9, 10, 11])]
    obs = torch.randn(4000, 2, 13)
    out = noisy_points(obs, groups, 0.002, torch.Generator().manual_seed(0))
    d = out - obs
    moved = [0, 1, 2, 9, 10, 11]
    still = [i for i in range(13) if i not in moved]
    assert torch.equal(out[..., still], obs[..., still])  # rotations, wrench, gripper untouched
    assert torch.allclose(d[:, 0, moved], d[:, 1, moved], atol=1e-6)  # same offset at each step
    sd = d[:, 0, moved].std(dim=0)
    assert torch.all((sd > 0.0019) & (sd < 0.0021))  # N(0, 2 mm) per coordinate
    corr = torch.corrcoef(d[:, 0, moved].T)
    assert (corr - torch.eye(6)).abs().max() < 0.06  # independent per point and coordinate
    again = noisy_points(obs, groups, 0.002, torch.Generator().manual_seed(0))
    assert torch.equal(again, out)  # the generator decides: a resumed run draws the same


def test_batches_carry_the_noise_and_off_means_the_old_batch(demos):
    off = preset("smoke")
    on = preset("smoke", obs_noise_m=0.001)
    prep = prepare(off, demos)
    b0 = draw_batch(prep, off, torch.Generator().manual_seed(5))
    b1 = draw_batch(prep, on, torch.Generator().manual_seed(5))
    assert torch.equal(b0.action, b1.action) and torch.equal(b0.p0, b1.p0)  # labels unchanged
    pts = [i for k, ix in prep.layout.groups if k == "point" for i in ix]
    assert pts and not torch.equal(b0.obs[..., pts], b1.obs[..., pts])
    rest = [i for i in range(b0.obs.shape[-1]) if i not in pts]
    assert torch.equal(b0.obs[..., rest], b1.obs[..., rest])


def test_off_is_absent_from_the_config_and_on_round_trips():
    assert "obs_noise_m" not in preset("cpu-object").to_dict()  # earlier run keys unchanged
    d = preset("smoke", obs_noise_m=0.0005).to_dict()
    assert d["obs_noise_m"] == 0.0005
    assert TrainConfig.from_dict(d).obs_noise_m == 0.0005


@pytest.mark.parametrize("bad", [-0.001, float("nan"), float("inf"), "1mm", True])
def test_bad_noise_is_one_clear_error(bad):
    with pytest.raises(MpregError, match="obs_noise_m"):
        preset("smoke", obs_noise_m=bad)


def test_image_observations_refuse_it():
    with pytest.raises(MpregError, match="state observations"):
        preset("cpu-image", obs_noise_m=0.001)


def test_a_noisy_training_resumes_bit_identically(tmp_path, demos):
    cfg = preset("smoke", iterations=20, checkpoint_every=10, obs_noise_m=0.001)
    whole = train(cfg, demos, tmp_path / "a", "neither", seed=1, progress=False)
    train(cfg, demos, tmp_path / "b", "neither", seed=1, progress=False, stop_after=10)
    resumed = train(cfg, demos, tmp_path / "b", "neither", seed=1, progress=False)
    assert resumed.sha256 == whole.sha256
    plain = train(preset("smoke", iterations=20, checkpoint_every=10), demos, tmp_path / "c",
                  "neither", seed=1, progress=False)  # fmt: skip
    w_noisy = read_checkpoint(whole.checkpoint)["state_dict"]
    w_plain = read_checkpoint(plain.checkpoint)["state_dict"]
    assert any(not torch.equal(w_noisy[k], w_plain[k]) for k in w_plain)  # it reached the weights
