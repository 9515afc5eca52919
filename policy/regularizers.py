"""The motion-prior regularizers and the transformation-consistency term, as pure functions.

Every loss here maps a batch of chunks to one value per chunk (shape ``(B,)``); the caller
weights and averages. Conventions fixed by this project (the paper leaves them open) are
stated in each docstring and collected in docs/policy.md.

Which denoising step the regularizers act on
--------------------------------------------
All action-space regularizers (L_BC, L_J, L_C, L_generic, L_eqv) act on the *clean-action
estimate* recovered from the predicted noise at the training timestep t,

    x̂₀ = (x_t − √(1−ᾱ_t) ε̂) / √ᾱ_t ,

and each chunk's value is weighted by ``ᾱ_t`` (see `noise_level_weight`). Reasons:

* x̂₀ is the network's current belief about the action chunk it will output, so a penalty on
  x̂₀ shapes the same quantity the DDIM sampler returns; penalising x_t itself would penalise
  the injected Gaussian noise, which the network cannot change.
* The error of x̂₀ is the ε error amplified by √((1−ᾱ)/ᾱ); at high noise levels the estimate
  is mostly noise and a smoothness penalty on it would dominate the gradient and fight the
  denoising loss. Weighting by ᾱ_t (= SNR/(1+SNR)) keeps the gradient of every quadratic
  penalty with respect to ε̂ bounded at all t and concentrates the prior on the low-noise
  steps that decide the final sample.
* One rule for every term and every setting: the five settings differ only in their weights.
"""

from __future__ import annotations

import torch
from torch import Tensor

from mpreg.sim.spaces import ROTATION, TRANSLATION

# ----------------------------------------------------------------------------- weighting


def noise_level_weight(alpha_bar_t: Tensor) -> Tensor:
    """Per-sample weight of x̂₀-based terms: ᾱ_t (signal fraction, SNR/(1+SNR))."""
    return alpha_bar_t


def x0_from_eps(x_t: Tensor, eps_hat: Tensor, alpha_bar_t: Tensor) -> Tensor:
    """Clean-sample estimate from an ε prediction; ``alpha_bar_t`` has shape (B,)."""
    a = alpha_bar_t.view(-1, *([1] * (x_t.dim() - 1)))
    return (x_t - (1.0 - a).sqrt() * eps_hat) / a.sqrt()


# ----------------------------------------------------------------------------- positions


def positions_from_increments(p0: Tensor, increments: Tensor) -> Tensor:
    """p_0 … p_H from the current position ``p0`` (B,3) and increments (B,H,3).

    p_k = p_0 + Σ_{j<k} Δx_j, so the result has shape (B, H+1, 3). Increments must already
    be de-normalised (physical units, e.g. millimetres per policy step).
    """
    return torch.cat([p0.unsqueeze(1), p0.unsqueeze(1) + torch.cumsum(increments, dim=1)], dim=1)


def third_difference(positions: Tensor) -> Tensor:
    """D³p_k = p_{k+3} − 3p_{k+2} + 3p_{k+1} − p_k for k = 0 … H−3; input (B, H+1, 3)."""
    p = positions
    return p[:, 3:] - 3.0 * p[:, 2:-1] + 3.0 * p[:, 1:-2] - p[:, :-3]


def jerk_loss(positions: Tensor) -> Tensor:
    """L_J exactly as the paper: (1/(H−2)) Σ_{k=0}^{H−3} ‖D³p_k‖², per chunk.

    ``positions`` is (B, H+1, 3) = p_0 … p_H. There are H−2 third differences, so the
    normalisation 1/(H−2) is a plain mean over them.
    """
    d3 = third_difference(positions)
    h = positions.shape[1] - 1
    return d3.pow(2).sum(dim=-1).sum(dim=-1) / (h - 2)


# ----------------------------------------------------------------------------- speed-curvature


def _smooth_norm(x: Tensor, eps: float) -> Tensor:
    """‖x‖ smoothed as √(‖x‖² + eps²): finite gradient at x = 0."""
    return (x.pow(2).sum(dim=-1) + eps * eps).sqrt()


def speed_curvature(positions: Tensor, eps: float = 1e-6) -> tuple[Tensor, Tensor]:
    """Finite-difference speed and curvature at the interior samples k = 1 … H−1.

    v_k = (p_{k+1} − p_{k−1}) / 2 (central difference, length per step),
    a_k = p_{k+1} − 2p_k + p_{k−1},
    κ_k = ‖v_k × a_k‖ / ‖v_k‖³ (1 / length).
    Norms are smoothed (`_smooth_norm`) so that gradients stay finite where v × a = 0
    (straight paths) or v = 0 (stops). Returns (speed, curvature), each (B, H−1).
    """
    p = positions
    v = 0.5 * (p[:, 2:] - p[:, :-2])
    a = p[:, 2:] - 2.0 * p[:, 1:-1] + p[:, :-2]
    speed = _smooth_norm(v, eps)
    cross = torch.linalg.cross(v, a, dim=-1)
    curv = _smooth_norm(cross, eps * eps) / speed.pow(3)
    return speed, curv


def curvature_loss(
    positions: Tensor,
    curvature_floor: float = 1e-3,
    curvature_mask: float = 1e-2,
    speed_mask_frac: float = 0.05,
    speed_mask_abs: float = 0.05,
    eps: float = 1e-6,
    return_fit: bool = False,
) -> Tensor | tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """L_C in the two-thirds power-law form, (1/(H−1)) Σ_{k=1}^{H−1} (ṽ_k − α̃ κ̃_k^{−1/3})².

    Conventions (fixed by this project):

    * Speed and curvature: `speed_curvature` (central differences on p_0 … p_H).
    * Normalisation: with s̄ = mean_k v_k the chunk's mean speed (length per step),
      ṽ_k = v_k / s̄ (dimensionless, mean 1) and κ̃_k = κ_k · s̄ (turning angle per step).
      Both are invariant to the length unit and to uniform time scaling of the chunk.
    * Near-zero curvature, mask and floor (both): the power law predicts unbounded speed on
      a straight segment, so it says nothing useful there. Samples with
      κ̃ < ``curvature_mask`` (0.01 rad of turning per step) are masked out, so straight
      stretches (e.g. a straight insertion) are not pushed toward constant speed. In
      addition κ̃ is floored, κ̃ ← max(κ̃, ``curvature_floor``), before the power −1/3, so
      κ̃^{−1/3} ≤ floor^{−1/3} (10 for 1e-3) and no inf/NaN can reach the gradient even for
      masked samples.
    * Speed mask: samples slower than ``speed_mask_frac``·s̄ or ``speed_mask_abs`` (length
      units per step) have an undefined direction, hence meaningless curvature; they are
      masked out too. Masked samples still count in the 1/(H−1) normalisation, as in the
      paper's sum. A chunk with fewer than two valid samples contributes 0 (so a straight
      line gives exactly 0 with a zero, finite gradient).
    * Fitted scale: α̃ is the closed-form least-squares fit over the valid samples,
      α̃ = Σ m ṽ u / Σ m u² with u = κ̃^{−1/3}, detached from the graph. Because α̃ minimises
      the loss, ∂L_C/∂α̃ = 0 at α̃ (envelope theorem), so the gradient with or without
      differentiating through α̃ is the same; detaching is cheaper and avoids 0/0.

    Returns the per-chunk loss (B,), or with ``return_fit`` also (ṽ, κ̃, mask, α̃).
    """
    speed, curv = speed_curvature(positions, eps)
    h1 = speed.shape[1]  # H − 1
    mean_speed = speed.mean(dim=1, keepdim=True)
    v_n = speed / (mean_speed + eps)
    k_n = torch.clamp(curv * mean_speed, min=curvature_floor)
    u = k_n.pow(-1.0 / 3.0)
    mask = (speed > speed_mask_frac * mean_speed) & (speed > speed_mask_abs)
    mask = mask & (curv * mean_speed >= curvature_mask)
    m = mask.to(speed.dtype)
    n_valid = m.sum(dim=1)
    with torch.no_grad():
        alpha = (m * v_n * u).sum(dim=1) / ((m * u * u).sum(dim=1) + eps)
    resid = (v_n - alpha.unsqueeze(1) * u).pow(2) * m
    loss = resid.sum(dim=1) / h1
    loss = torch.where(n_valid >= 2, loss, torch.zeros_like(loss))
    if return_fit:
        return loss, v_n, k_n, mask, alpha
    return loss


# ----------------------------------------------------------------------------- generic smoothing


def generic_smoothness(actions: Tensor) -> Tensor:
    """L_generic: mean squared first difference of all action dimensions, per chunk.

    ``actions`` is the normalised chunk (B, H, D) (every dimension in [−1, 1], so no dimension
    dominates by its unit). L_G = (1/(H−1)) Σ_{k=0}^{H−2} ‖a_{k+1} − a_k‖², multiplied by the
    strength-matching factor of `generic_matching_scale` by the caller.
    """
    d1 = actions[:, 1:] - actions[:, :-1]
    return d1.pow(2).sum(dim=-1).mean(dim=-1)


def generic_matching_scale(translation_scale: Tensor | list[float], action_dim: int) -> float:
    """Factor c so that c·L_generic and L_J have equal strength (trace matching).

    Rule: both penalties are quadratic forms in the normalised action chunk. We match their
    expected value under an isotropic perturbation δ ~ N(0, σ²I) of the normalised chunk (the
    trace of the quadratic form), which is what a smoothness prior "sees" of the network's
    estimation error. For L_J, a normalised translation increment δ maps to s_d·δ length
    units (s_d = half-range of axis d in L_J's length unit) and D³p_k = Δx_{k+2} − 2Δx_{k+1}
    + Δx_k, so E[L_J] = (1+4+1)·σ²·Σ_d s_d² = 6σ² Σ s_d². For L_G, E = 2σ²·D. Hence
    c = 3 Σ_d s_d² / D, and λ_G = λ_J gives equal expected penalty.
    """
    s = torch.as_tensor(translation_scale, dtype=torch.float64)
    return float(3.0 * s.pow(2).sum() / action_dim)


# ----------------------------------------------------------------------------- SE(3) transforms


def random_rotation(
    n: int,
    max_angle_rad: float,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float32,
    axis: str = "any",
) -> Tensor:
    """n rotations with angles uniform in [−max, max] about uniformly random axes
    (``axis="any"``) or about the vertical z axis (``axis="z"``); (n,3,3)."""
    ax = torch.randn(n, 3, generator=generator, dtype=dtype)
    if axis == "z":
        ax = torch.zeros_like(ax)
        ax[:, 2] = 1.0
    ax = ax / ax.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    angle = (torch.rand(n, generator=generator, dtype=dtype) * 2 - 1) * max_angle_rad
    return axis_angle_to_matrix(ax * angle.unsqueeze(-1))


def axis_angle_to_matrix(rotvec: Tensor) -> Tensor:
    """Rodrigues' formula for a batch of rotation vectors (n,3) -> (n,3,3)."""
    theta = rotvec.norm(dim=-1, keepdim=True)
    k = rotvec / theta.clamp_min(1e-12)
    kx, ky, kz = k.unbind(-1)
    z = torch.zeros_like(kx)
    K = torch.stack([z, -kz, ky, kz, z, -kx, -ky, kx, z], dim=-1).view(-1, 3, 3)
    eye = torch.eye(3, dtype=rotvec.dtype).expand_as(K)
    s = theta.sin().unsqueeze(-1)
    c = theta.cos().unsqueeze(-1)
    return eye + s * K + (1 - c) * (K @ K)


def random_se3(
    n: int,
    max_angle_rad: float,
    max_translation: float,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float32,
    axis: str = "any",
) -> tuple[Tensor, Tensor]:
    """Bounded random rigid transforms g = (R, t): angle ≤ max, ‖t‖ ≤ max (uniform in a ball)."""
    R = random_rotation(n, max_angle_rad, generator, dtype, axis)
    d = torch.randn(n, 3, generator=generator, dtype=dtype)
    d = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    r = torch.rand(n, 1, generator=generator, dtype=dtype).pow(1.0 / 3.0) * max_translation
    return R, d * r


def rot6d_to_matrix(x: Tensor) -> Tensor:
    """6-D rotation -> matrix by Gram–Schmidt (Zhou et al. 2019); (..., 6) -> (..., 3, 3).

    Layout of `mpreg.sim.spaces`: x = [R[:,0], R[:,1]] (first column, then second column).
    """
    a1, a2 = x[..., 0:3], x[..., 3:6]
    b1 = a1 / a1.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    a2p = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = a2p / a2p.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def matrix_to_rot6d(R: Tensor) -> Tensor:
    """Inverse of `rot6d_to_matrix` for proper rotations; (..., 3, 3) -> (..., 6)."""
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def rotate_rot6d_left(x6: Tensor, R: Tensor) -> Tensor:
    """6-D of R·M for the rotation M encoded by ``x6`` (…,6); R broadcasts as (B,1…,3,3).

    Left-multiplication rotates each column of M, so this is linear in x6 and needs no
    Gram–Schmidt: exact for unnormalised inputs too.
    """
    rc1 = (R @ x6[..., 0:3].unsqueeze(-1)).squeeze(-1)
    rc2 = (R @ x6[..., 3:6].unsqueeze(-1)).squeeze(-1)
    return torch.cat([rc1, rc2], dim=-1)


def conjugate_rot6d(x6: Tensor, R: Tensor) -> Tensor:
    """6-D of R·M·Rᵀ for M encoded by ``x6`` — a base-frame rotation increment seen from g.

    Column j of R·M·Rᵀ is R·Σ_i R_{ji} c_i with c_3 = c_1 × c_2. Written this way it is a
    smooth polynomial in x6 (no Gram–Schmidt): exact for valid rotations, and it never
    blows a noisy estimate up into an arbitrary rotation; for rotations about z (R_{13} =
    R_{23} = 0) it is linear in x6.
    """
    c1, c2 = x6[..., 0:3], x6[..., 3:6]
    c3 = torch.linalg.cross(c1, c2, dim=-1)
    C = torch.stack([c1, c2, c3], dim=-1)  # (..., 3, 3) columns of M
    out = R @ C @ R.transpose(-1, -2)[..., :, :2]  # columns 1 and 2 of R M R^T
    return torch.cat([out[..., :, 0], out[..., :, 1]], dim=-1)


def rotate_yaw(cs: Tensor, R: Tensor) -> Tensor:
    """(cos ψ, sin ψ) of a yaw-only orientation after R: the rotated x-axis projected on xy."""
    shape = cs.shape
    c = cs.reshape(shape[0], -1, 2)
    v = torch.cat([c, torch.zeros_like(c[..., :1])], dim=-1) @ R.transpose(1, 2)
    xy = v[..., :2]
    xy = xy / xy.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    return xy.reshape(shape)


def transform_points(x: Tensor, R: Tensor, centre: Tensor, t: Tensor) -> Tensor:
    """x' = R (x − c) + c + t for points x (B, …, 3); R (B,3,3), centre and t (B,3)."""
    shape = x.shape
    xb = x.reshape(shape[0], -1, 3)
    c = centre.unsqueeze(1)
    y = (xb - c) @ R.transpose(1, 2) + c + t.unsqueeze(1)
    return y.reshape(shape)


def rotate_vectors(x: Tensor, R: Tensor) -> Tensor:
    """x' = R x for vectors x (B, …, 3)."""
    shape = x.shape
    return (x.reshape(shape[0], -1, 3) @ R.transpose(1, 2)).reshape(shape)


def transform_state(
    state: Tensor, groups: list[tuple[str, list[int]]], R: Tensor, centre: Tensor, t: Tensor
) -> Tensor:
    """Apply g = (R about ``centre``, then t) to raw states (B, To, S) group by group.

    ``point`` groups move as points, ``vector`` groups rotate, ``rot6d`` groups are
    left-multiplied (R_ee' = R·R_ee), ``yaw`` groups (cos, sin) take the yaw of R·Rz(ψ);
    entries in no group (wrench in the tool frame, gripper) are invariant.
    """
    out = state.clone()
    for kind, ix in groups:
        v = state[..., ix]
        if kind == "point":
            out[..., ix] = transform_points(v, R, centre, t)
        elif kind == "vector":
            out[..., ix] = rotate_vectors(v, R)
        elif kind == "rot6d":
            out[..., ix] = rotate_rot6d_left(v, R.unsqueeze(1))
        elif kind == "yaw":
            out[..., ix] = rotate_yaw(v, R)
    return out


def transform_actions(action: Tensor, R: Tensor, frame: str = "base") -> Tensor:
    """Apply g to raw action chunks (B, H, 11): Δx' = R Δx and ΔR' = R ΔR Rᵀ (base frame).

    Increments expressed in the tool frame are invariant under a change of base frame;
    gripper and compliance are always invariant.
    """
    if frame == "tool":
        return action
    out = action.clone()
    out[..., TRANSLATION] = rotate_vectors(action[..., TRANSLATION], R)
    out[..., ROTATION] = conjugate_rot6d(action[..., ROTATION], R.unsqueeze(1))
    return out


def consistency_loss(pred_of_transformed: Tensor, transformed_pred: Tensor) -> Tensor:
    """L_eqv per chunk: mean squared difference between f(g·x) and g·f(x); (B,H,D) -> (B,)."""
    return (pred_of_transformed - transformed_pred).pow(2).mean(dim=(1, 2))


__all__ = [
    "noise_level_weight",
    "x0_from_eps",
    "positions_from_increments",
    "third_difference",
    "jerk_loss",
    "speed_curvature",
    "curvature_loss",
    "generic_smoothness",
    "generic_matching_scale",
    "random_rotation",
    "axis_angle_to_matrix",
    "random_se3",
    "rot6d_to_matrix",
    "matrix_to_rot6d",
    "rotate_rot6d_left",
    "conjugate_rot6d",
    "rotate_yaw",
    "transform_points",
    "rotate_vectors",
    "transform_state",
    "transform_actions",
    "consistency_loss",
]
