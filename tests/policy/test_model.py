"""Schedule, DDIM, networks, and which terms each setting switches on."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mpreg.ledger.errors import MpregError
from mpreg.policy.config import (
    PRESETS,
    SETTING_TERMS,
    LossWeights,
    TrainConfig,
    preset,
    setting_weights,
)
from mpreg.policy.data import MinMax, build_windows, state_indices, state_layout
from mpreg.policy.diffusion import NoiseSchedule, squaredcos_cap_v2_betas
from mpreg.policy.model import Batch, DiffusionPolicy
from mpreg.policy.nets import ConditionalUnet1D, ImageEncoder, ResNet18


def test_schedule_squaredcos_cap_v2():
    b = squaredcos_cap_v2_betas(100)
    assert b.shape == (100,) and (b > 0).all() and (b <= 0.999).all()
    s = NoiseSchedule(100)
    ac = s.alphas_cumprod
    assert (ac[1:] < ac[:-1]).all() and ac[0] > 0.999 and ac[-1] < 1e-3
    assert s.ddim_timesteps(10) == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]


def test_ddim_shape_determinism_and_oracle():
    s = NoiseSchedule(100)
    x0 = torch.rand(3, 16, 11) * 1.6 - 0.8

    def oracle(x, t):  # the exact ε for a point mass at x0
        a = s.alpha_bar(t).view(-1, 1, 1)
        return (x - a.sqrt() * x0) / (1 - a).sqrt()

    outs = [
        s.ddim_sample(oracle, (3, 16, 11), 10, torch.Generator().manual_seed(5)) for _ in range(2)
    ]
    assert outs[0].shape == (3, 16, 11)
    assert torch.equal(outs[0], outs[1])
    assert torch.allclose(outs[0], x0, atol=1e-4)
    other = s.ddim_sample(
        lambda x, t: torch.zeros_like(x), (3, 16, 11), 10, torch.Generator().manual_seed(6)
    )
    assert not torch.equal(other, outs[0])


def test_resnet18_forward_and_parameter_count():
    trunk = ResNet18()
    n = sum(p.numel() for p in trunk.parameters())
    assert 11.0e6 < n < 11.4e6  # ResNet-18 without the fc head: 11.18M
    enc = ImageEncoder(feature_dim=64, num_keypoints=32, base_width=8)
    out = enc(torch.rand(2, 3, 48, 48))
    assert out.shape == (2, 64) and torch.isfinite(out).all()


def test_unet_shapes():
    net = ConditionalUnet1D(11, 20, (16, 32, 64), kernel_size=3, n_groups=4, step_embed_dim=16)
    y = net(torch.randn(2, 16, 11), torch.tensor([3, 70]), torch.randn(2, 20))
    assert y.shape == (2, 16, 11)


def test_settings_enable_exactly_their_terms():
    for name, terms in SETTING_TERMS.items():
        w = setting_weights(name)
        motion = {"jerk", "curvature", "generic"} & set(w.active())
        assert motion == set(terms), name
        assert w.bc > 0 and w.eqv > 0  # held fixed across settings
    assert setting_weights("generic").generic == setting_weights("full").jerk
    assert setting_weights("full").jerk == setting_weights("jerk_only").jerk
    assert setting_weights("full").curvature == setting_weights("curvature_only").curvature
    with pytest.raises(MpregError):
        setting_weights("bogus")
    with pytest.raises(MpregError):
        LossWeights(jerk=-1.0)


def test_presets_are_data_and_round_trip():
    assert set(PRESETS) == {
        "smoke",
        "cpu",
        "cpu-object",
        "cpu-object-contact",
        "cpu-recovery",
        "cpu-image",
        "paper",
    }
    for name in PRESETS:
        cfg = preset(name)
        assert TrainConfig.from_dict(cfg.to_dict()) == cfg
    assert preset("paper").policy.obs_mode == "image"
    assert 100_000 <= preset("paper").iterations <= 200_000
    assert preset("cpu").policy.obs_mode == "state"
    assert preset("cpu-object").policy.task_frame == "source_"
    contact = preset("cpu-object-contact")  # cpu-object + contact features, nothing else
    assert contact.policy.contact_scales and contact.replace(
        policy={"contact_scales": []}
    ).to_dict() == preset("cpu-object").to_dict() | {"preset": "cpu-object-contact"}
    # issue 23's rc-noise-48k, as measured (cpu-object-contact with two overrides), by name
    measured = preset("cpu-object-contact", obs_noise_m=0.0005, iterations=48000)
    assert preset("cpu-recovery").to_dict() == measured.to_dict() | {"preset": "cpu-recovery"}
    assert preset("cpu-image").policy.obs_mode == "image"
    assert preset("cpu-image").policy.image_trunk == "small"
    assert preset("smoke", iterations=7).iterations == 7
    with pytest.raises(MpregError):
        preset("nope")


def _model(demos, cfg):
    names = demos.meta["state_names"]
    layout = state_layout(names, len(names))
    sel = state_indices(layout, "state")
    win = build_windows(demos, sel, layout.ee_pos, 2, 16)
    model = DiffusionPolicy(
        cfg.policy,
        cfg.reg,
        layout.select(sel),
        MinMax.fit(win.obs.reshape(-1, win.obs.shape[-1])),
        MinMax.fit(win.action.reshape(-1, 11)),
    )
    idx = torch.arange(8)
    batch = Batch(
        torch.from_numpy(win.obs)[idx],
        torch.from_numpy(win.action)[idx],
        torch.from_numpy(win.p0)[idx],
    )
    return model, batch, win


def test_loss_terms_follow_the_setting(demos, monkeypatch):
    cfg = preset("smoke")
    torch.manual_seed(0)
    model, batch, _ = _model(demos, cfg)
    from mpreg.policy import regularizers as R

    calls: dict[str, int] = {}
    for fn in ("jerk_loss", "curvature_loss", "generic_smoothness", "consistency_loss"):
        orig = getattr(R, fn)

        def wrapped(*a, _orig=orig, _fn=fn, **k):
            calls[_fn] = calls.get(_fn, 0) + 1
            return _orig(*a, **k)

        monkeypatch.setattr(R, fn, wrapped)
    expected = {"jerk": "jerk_loss", "curvature": "curvature_loss", "generic": "generic_smoothness"}
    for name, terms in SETTING_TERMS.items():
        calls.clear()
        loss, parts = model.compute_loss(
            batch, setting_weights(name), torch.Generator().manual_seed(0)
        )
        assert set(parts) == {"diff", "bc", "eqv", *terms}, name
        assert {expected[t] for t in terms} | {"consistency_loss"} == set(calls), name
        assert torch.isfinite(loss)
        loss.backward()
        assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
        model.zero_grad()
    _, parts = model.compute_loss(batch, LossWeights(), torch.Generator().manual_seed(0))
    assert set(parts) == {"diff"}


def test_windows_start_at_current_step(demos):
    names = demos.meta["state_names"]
    layout = state_layout(names, len(names))
    assert layout.ee_pos == [0, 1, 2]
    win = build_windows(demos, list(range(len(names))), layout.ee_pos, 2, 16)
    ep = demos.episodes[0]
    T = len(ep["action"])
    assert len(win.obs) == sum(len(e["action"]) for e in demos.episodes)
    np.testing.assert_array_equal(win.obs[0, 0], win.obs[0, 1])  # padded history
    np.testing.assert_array_equal(win.action[5], ep["action"][5:21])
    np.testing.assert_array_equal(win.p0[5], ep["state"][5, :3])
    tail = win.action[T - 1]
    np.testing.assert_array_equal(tail[1:, :3], 0.0)  # hold: no translation past the end
    np.testing.assert_array_equal(tail[1:, 3:], np.repeat(ep["action"][-1:, 3:], 15, 0))


def test_relative_point_features(demos):
    """The squashed pairwise point differences equal tanh((b − a)/scale) for every named pair."""
    cfg = preset("smoke")
    cfg = cfg.replace(
        policy=type(cfg.policy)(**{**cfg.policy.__dict__, "relative_scales_m": (0.01, 0.05)})
    )
    model, batch, _ = _model(demos, cfg)
    points = [ix for kind, ix in model.layout.groups if kind == "point"]
    assert len(points) >= 2
    feats = model.state_features(batch.obs)
    n_pairs = len(points) * (len(points) - 1) // 2
    s_dim = batch.obs.shape[-1]
    assert feats.shape[-1] == s_dim + n_pairs * 3 * 2
    assert torch.allclose(feats[..., :s_dim], model.norm_state(batch.obs))
    a, b = points[0], points[1]
    d = batch.obs[..., b] - batch.obs[..., a]
    rel = feats[..., s_dim:].reshape(*batch.obs.shape[:2], n_pairs, 3, 2)
    assert torch.allclose(rel[..., 0, :, 0], torch.tanh(d / 0.01), atol=1e-6)
    assert torch.allclose(rel[..., 0, :, 1], torch.tanh(d / 0.05), atol=1e-6)
    # A common translation of every point leaves the differences unchanged.
    shifted = batch.obs.clone()
    for ix in points:
        shifted[..., ix] += torch.tensor([0.03, -0.02, 0.01])
    assert torch.allclose(model.state_features(shifted)[..., s_dim:], feats[..., s_dim:], atol=1e-5)
    loss, _ = model.compute_loss(batch, setting_weights("full"), torch.Generator().manual_seed(0))
    assert torch.isfinite(loss)
    with pytest.raises(MpregError):
        type(cfg.policy)(relative_scales_m=(0.0,))
