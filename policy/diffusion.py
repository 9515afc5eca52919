"""DDPM noise schedule (training) and DDIM sampling (inference), written for this project.

Matches Diffusion Policy's diffusers configuration (Chi et al.'s DDIM workspaces:
``DDIMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=True,
set_alpha_to_one=True, steps_offset=0, prediction_type="epsilon")``, stepped with η = 0 and
diffusers' default ``use_clipped_model_output=False``): the x₀ estimate is clipped to
[−1, 1] and the *unclipped* ε̂ is used for the direction to x_{t−1}. ``clipped_eps=True`` is
the other diffusers variant (``use_clipped_model_output=True``: ε recomputed from the
clipped x₀), which checkpoints written before `PolicyConfig.ddim_clipped_eps` existed used.
Both are tested step for step against diffusers' DDIMScheduler.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor


def squaredcos_cap_v2_betas(num_steps: int, max_beta: float = 0.999) -> Tensor:
    """β_i = min(1 − ᾱ((i+1)/T)/ᾱ(i/T), max_beta), ᾱ(t) = cos²((t + 0.008)/1.008 · π/2)."""

    def alpha_bar(t: float) -> float:
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = [
        min(1 - alpha_bar((i + 1) / num_steps) / alpha_bar(i / num_steps), max_beta)
        for i in range(num_steps)
    ]
    return torch.tensor(betas, dtype=torch.float64)


class NoiseSchedule:
    """ᾱ table of a DDPM with ``num_steps`` training steps, plus the DDIM sampler."""

    def __init__(self, num_steps: int = 100) -> None:
        self.num_steps = num_steps
        betas = squaredcos_cap_v2_betas(num_steps)
        self.alphas_cumprod = torch.cumprod(1.0 - betas, dim=0).to(torch.float32)

    def alpha_bar(self, t: Tensor) -> Tensor:
        return self.alphas_cumprod.to(t.device)[t]

    def add_noise(self, x0: Tensor, noise: Tensor, t: Tensor) -> Tensor:
        """Forward process q(x_t | x_0) = N(√ᾱ_t x_0, (1−ᾱ_t) I)."""
        a = self.alpha_bar(t).view(-1, *([1] * (x0.dim() - 1)))
        return a.sqrt() * x0 + (1 - a).sqrt() * noise

    def ddim_timesteps(self, num_inference_steps: int) -> list[int]:
        """Descending timesteps, diffusers' "leading" spacing: [90, 80, …, 0] for 10 of 100."""
        n = max(1, min(num_inference_steps, self.num_steps))
        ratio = self.num_steps // n
        return [i * ratio for i in range(n)][::-1]

    @torch.inference_mode()
    def ddim_sample(
        self,
        eps_fn: Callable[[Tensor, Tensor], Tensor],
        shape: tuple[int, ...],
        num_inference_steps: int = 10,
        generator: torch.Generator | None = None,
        device: torch.device | str = "cpu",
        clip: bool = True,
        noise: Tensor | None = None,
        clipped_eps: bool = False,
    ) -> Tensor:
        """Deterministic DDIM (η = 0) from x_T ~ N(0, I); ``eps_fn(x_t, t_batch) -> ε̂``."""
        if noise is None:
            noise = torch.randn(shape, generator=generator, dtype=torch.float32)
        x = noise.to(device)
        ac = self.alphas_cumprod.to(device)
        steps = self.ddim_timesteps(num_inference_steps)
        ratio = self.num_steps // len(steps)
        for t in steps:
            tb = torch.full((shape[0],), t, dtype=torch.long, device=device)
            eps = eps_fn(x, tb)
            a_t = ac[t]
            prev = t - ratio
            a_prev = ac[prev] if prev >= 0 else torch.ones((), device=device)
            x0 = (x - (1 - a_t).sqrt() * eps) / a_t.sqrt()
            if clip:
                x0 = x0.clamp(-1.0, 1.0)
                if clipped_eps:
                    eps = (x - a_t.sqrt() * x0) / (1 - a_t).sqrt()
            x = a_prev.sqrt() * x0 + (1 - a_prev).sqrt() * eps
        return x
