"""mpreg's DDIM and ResNet-18 initialisation against the reference implementations that
Chi et al.'s configuration uses (diffusers' DDIMScheduler; torchvision's ResNet init rule)."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from mpreg.policy.config import PRESETS, PolicyConfig
from mpreg.policy.diffusion import NoiseSchedule
from mpreg.policy.nets import ResNet18


def _eps_fn(x, t):
    """A deterministic, non-trivial stand-in for ε̂ that drives x̂₀ outside [−1, 1]."""
    return torch.sin(3.0 * x + 0.01 * t.view(-1, 1, 1).float()) * 1.5


@pytest.mark.parametrize("clipped_eps", [False, True])
def test_ddim_matches_diffusers_step_for_step(clipped_eps):
    from diffusers import DDIMScheduler

    ref = DDIMScheduler(
        num_train_timesteps=100,
        beta_schedule="squaredcos_cap_v2",
        clip_sample=True,
        set_alpha_to_one=True,
        steps_offset=0,
        prediction_type="epsilon",
    )
    ref.set_timesteps(10)
    ours = NoiseSchedule(100)
    assert [int(t) for t in ref.timesteps] == ours.ddim_timesteps(10)
    noise = torch.randn(4, 16, 11, generator=torch.Generator().manual_seed(0)) * 2
    x = noise.clone()
    for t in ref.timesteps:
        tb = torch.full((4,), int(t), dtype=torch.long)
        x = ref.step(_eps_fn(x, tb), t, x, eta=0.0, use_clipped_model_output=clipped_eps)
        x = x.prev_sample
    mine = ours.ddim_sample(_eps_fn, (4, 16, 11), 10, noise=noise, clipped_eps=clipped_eps)
    assert torch.allclose(mine, x, atol=1e-3)  # float32 rounding only (ᾱ tables differ by 1e-7)
    other = ours.ddim_sample(_eps_fn, (4, 16, 11), 10, noise=noise, clipped_eps=not clipped_eps)
    assert not torch.allclose(other, x, atol=5e-2)  # the two variants really differ here


def test_presets_use_chi_et_als_ddim_variant():
    for name, d in PRESETS.items():
        # `cpu` is frozen under the locked v2.0.0 protocol: it keeps the variant it ran with
        assert d["policy"].get("ddim_clipped_eps") is (name == "cpu"), name
    # checkpoints written before the field existed keep the variant they sampled with
    assert PolicyConfig().ddim_clipped_eps is True


def test_resnet_is_initialised_as_torchvision_does():
    torch.manual_seed(0)
    net = ResNet18(64)
    convs = [m for m in net.modules() if isinstance(m, nn.Conv2d)]
    norms = [m for m in net.modules() if isinstance(m, nn.GroupNorm)]
    assert len(convs) == 20 and norms
    for m in convs:
        fan_out = m.out_channels * m.kernel_size[0] * m.kernel_size[1]
        expected = math.sqrt(2.0 / fan_out)  # kaiming_normal_(mode="fan_out", relu)
        std = float(m.weight.detach().std())
        assert abs(std - expected) / expected < 0.1, (m, std, expected)
    for m in norms:
        assert torch.equal(m.weight, torch.ones_like(m.weight))
        assert torch.equal(m.bias, torch.zeros_like(m.bias))
