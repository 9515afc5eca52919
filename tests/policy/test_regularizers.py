"""The regularizers as pure functions: L_J, L_C, L_generic and the SE(3) consistency term."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mpreg.policy import regularizers as R
from mpreg.policy.data import MinMax, state_layout

H = 16


def _path(fn) -> torch.Tensor:
    k = torch.arange(H + 1, dtype=torch.float64)
    return fn(k).unsqueeze(0)  # (1, H+1, 3)


def test_jerk_zero_for_constant_velocity_and_acceleration():
    v = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    a = torch.tensor([0.3, 0.1, -0.2], dtype=torch.float64)
    p0 = torch.tensor([5.0, 1.0, 2.0], dtype=torch.float64)
    cv = _path(lambda k: p0 + k[:, None] * v)
    ca = _path(lambda k: p0 + k[:, None] * v + 0.5 * k[:, None] ** 2 * a)
    assert R.jerk_loss(cv).item() == pytest.approx(0.0, abs=1e-9)
    assert R.jerk_loss(ca).item() == pytest.approx(0.0, abs=1e-8)


def test_jerk_cubic_matches_hand_computation():
    # p_k = c k^3 d: D3 p_k = 6 c d for every k, so L_J = (1/(H-2)) (H-2) 36 c^2 |d|^2.
    c, d = 0.2, torch.tensor([1.0, 2.0, 2.0], dtype=torch.float64)  # |d|^2 = 9
    cubic = _path(lambda k: c * k[:, None] ** 3 * d)
    assert R.third_difference(cubic).shape == (1, H - 2, 3)
    assert R.jerk_loss(cubic).item() == pytest.approx(36 * c**2 * 9, rel=1e-9)
    # a single non-zero third difference: p_k = 1 for k >= 3 along x -> D3 p_0 = 1 only ...
    step = torch.zeros(1, H + 1, 3, dtype=torch.float64)
    step[0, 3:, 0] = 1.0  # D3 p_0 = 1, D3 p_1 = -3+... computed by hand below
    d3 = [1.0, -2.0, 1.0] + [0.0] * (H - 5)  # p3-3p2+3p1-p0=1; p4-3p3+3p2-p1=-2; p5-3p4+3p3-p2=1
    assert R.jerk_loss(step).item() == pytest.approx(sum(x * x for x in d3) / (H - 2))


def test_positions_from_increments():
    p0 = torch.tensor([[1.0, 2.0, 3.0]])
    inc = torch.ones(1, H, 3)
    pos = R.positions_from_increments(p0, inc)
    assert pos.shape == (1, H + 1, 3)
    assert torch.allclose(pos[0, 0], p0[0])
    assert torch.allclose(pos[0, -1], p0[0] + H)


def _ellipse(a=100.0, b=50.0, h=0.15, t0=0.3, speed_of_t=None):
    k = torch.arange(H + 1, dtype=torch.float64)
    t = t0 + h * k if speed_of_t is None else speed_of_t(k)
    return torch.stack([a * torch.cos(t), b * torch.sin(t), 0 * t], dim=-1).unsqueeze(0)


def test_curvature_near_zero_for_power_law_chunk():
    # Harmonic motion on an ellipse obeys v = (ab)^(1/3) kappa^(-1/3) exactly, and central
    # differences of uniformly sampled harmonic motion scale v and a by constants.
    loss, v_n, k_n, mask, alpha = R.curvature_loss(_ellipse(), return_fit=True)
    assert mask.all()
    assert loss.item() < 1e-10
    # a circle traversed with accelerating speed violates the law (constant curvature)
    bad = _ellipse(a=80.0, b=80.0, speed_of_t=lambda k: 0.2 + 0.004 * k**2)
    assert R.curvature_loss(bad).item() > 1e-3


def test_curvature_finite_with_finite_gradients_on_straight_line():
    line = _path(lambda k: k[:, None] * torch.tensor([1.0, 2.0, 0.5], dtype=torch.float64))
    line.requires_grad_(True)
    loss = R.curvature_loss(line)
    loss.sum().backward()
    assert torch.isfinite(loss).all() and loss.item() == 0.0
    assert torch.isfinite(line.grad).all()
    # nearly straight with tiny noise, stops, and exactly stationary: still finite
    for p in (
        line.detach() + 1e-7 * torch.randn(1, H + 1, 3, dtype=torch.float64),
        torch.zeros(1, H + 1, 3, dtype=torch.float64),
        torch.cat([line.detach()[:, :8], line.detach()[:, 7:8].repeat(1, H - 7, 1)], dim=1),
    ):
        q = p.clone().float().requires_grad_(True)
        lq = R.curvature_loss(q)
        lq.sum().backward()
        assert torch.isfinite(lq).all() and torch.isfinite(q.grad).all()


def test_curvature_gradient_through_alpha_matches_detached():
    # Envelope theorem: alpha is the least-squares optimum, so detaching it changes nothing.
    p = _ellipse(speed_of_t=lambda k: 0.2 + 0.004 * k**2).clone().requires_grad_(True)
    R.curvature_loss(p).sum().backward()
    g_detached = p.grad.clone()
    q = p.detach().clone().requires_grad_(True)
    speed, curv = R.speed_curvature(q)
    mean_speed = speed.mean(dim=1, keepdim=True)
    v_n = speed / (mean_speed + 1e-6)
    u = torch.clamp(curv * mean_speed, min=1e-3).pow(-1 / 3)
    alpha = (v_n * u).sum(1) / ((u * u).sum(1) + 1e-6)
    ((v_n - alpha[:, None] * u).pow(2).sum(1) / (H - 1)).sum().backward()
    assert torch.allclose(g_detached, q.grad, atol=1e-6, rtol=1e-4)


def test_generic_matching_scale_equalises_expected_penalty():
    s = torch.tensor([6.0, 7.0, 5.0], dtype=torch.float64)
    half = torch.cat([s, torch.ones(8, dtype=torch.float64)])
    c = R.generic_matching_scale(s, 11)
    g = torch.Generator().manual_seed(0)
    delta = 0.1 * torch.randn(20000, H, 11, generator=g, dtype=torch.float64)
    pos = R.positions_from_increments(
        torch.zeros(20000, 3, dtype=torch.float64), (delta * half)[..., :3]
    )
    ej = R.jerk_loss(pos).mean().item()
    eg = (c * R.generic_smoothness(delta)).mean().item()
    assert eg == pytest.approx(ej, rel=0.03)


def test_rot6d_round_trip_and_conjugation():
    g = torch.Generator().manual_seed(1)
    Rm = R.random_rotation(5, 1.0, g, torch.float64)
    assert torch.allclose(
        Rm @ Rm.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(5, 3, 3), atol=1e-12
    )
    assert torch.allclose(R.rot6d_to_matrix(R.matrix_to_rot6d(Rm)), Rm, atol=1e-12)
    ident = torch.tensor([1.0, 0, 0, 0, 1.0, 0], dtype=torch.float64).expand(5, 6)
    assert torch.allclose(R.conjugate_rot6d(ident, Rm), ident, atol=1e-12)
    angles = torch.acos(((Rm.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1, 1))
    assert (angles <= 1.0 + 1e-9).all()


def test_transformed_actions_move_the_path_rigidly():
    g = torch.Generator().manual_seed(2)
    Rm, t = R.random_se3(3, math.radians(20), 0.05, g, torch.float64)
    assert (t.norm(dim=-1) <= 0.05 + 1e-12).all()
    act = torch.randn(3, H, 11, generator=g, dtype=torch.float64)
    p0 = torch.randn(3, 3, generator=g, dtype=torch.float64)
    pos = R.positions_from_increments(p0, act[..., :3])
    act_g = R.transform_actions(act, Rm)
    pos_g = R.positions_from_increments(R.transform_points(p0, Rm, p0, t), act_g[..., :3])
    assert torch.allclose(pos_g, R.transform_points(pos, Rm, p0, t), atol=1e-10)
    assert torch.allclose(act_g[..., 9:], act[..., 9:])
    # jerk is invariant under rigid motions
    assert torch.allclose(R.jerk_loss(pos_g), R.jerk_loss(pos), rtol=1e-9)


def _toy_setup(demos):
    names = demos.meta["state_names"]
    layout = state_layout(names, len(names))
    st = torch.from_numpy(np.stack([ep["state"][:2] for ep in demos.episodes])).double()
    kinds = {k for k, _ in layout.groups}
    assert {"point", "rot6d", "yaw"} <= kinds
    return layout, st


def _toy_policy(state: torch.Tensor, equivariant: bool) -> torch.Tensor:
    """Raw action chunk from raw states (B, To, S): move toward the target."""
    cur = state[:, -1]
    b = state.shape[0]
    act = torch.zeros(b, H, 11, dtype=state.dtype)
    d = cur[:, 16:19] - cur[:, 0:3] if equivariant else torch.tensor([[0.01, 0.0, 0.0]]).double()
    act[..., 0:3] = (0.1 * d).unsqueeze(1)
    act[..., 3:9] = torch.tensor([1.0, 0, 0, 0, 1.0, 0], dtype=state.dtype)
    act[..., 9] = 1.0
    return act


def test_equivariance_term_zero_for_equivariant_toy_model(demos):
    layout, st = _toy_setup(demos)
    norm = MinMax.fit(np.concatenate([ep["action"] for ep in demos.episodes]))
    c = torch.from_numpy(norm.centre)
    s = torch.from_numpy(norm.half_range)
    g = torch.Generator().manual_seed(3)
    Rm, t = R.random_se3(st.shape[0], math.radians(10), 0.02, g, torch.float64)
    centre = st[:, -1, 0:3]
    st_g = R.transform_state(st, layout.groups, Rm, centre, t)
    for equivariant, expect_zero in ((True, True), (False, False)):
        pred_of_g = (_toy_policy(st_g, equivariant) - c) / s
        g_of_pred = (R.transform_actions(_toy_policy(st, equivariant), Rm) - c) / s
        loss = R.consistency_loss(pred_of_g, g_of_pred)
        if expect_zero:
            assert loss.max().item() < 1e-20
        else:
            assert loss.min().item() > 1e-9
    # the transform is rigid on the state: distances between points are preserved
    d0 = (st[..., 16:19] - st[..., 0:3]).norm(dim=-1)
    d1 = (st_g[..., 16:19] - st_g[..., 0:3]).norm(dim=-1)
    assert torch.allclose(d0, d1, atol=1e-12)
    # the yaw entries stay on the unit circle
    assert torch.allclose(st_g[..., 19:21].norm(dim=-1), torch.ones_like(d0), atol=1e-12)


def test_conjugation_is_exact_for_rotations():
    g = torch.Generator().manual_seed(4)
    Rm = R.random_rotation(6, 1.0, g, torch.float64)
    M = R.random_rotation(6, 0.5, g, torch.float64)
    got = R.conjugate_rot6d(R.matrix_to_rot6d(M), Rm)
    want = R.matrix_to_rot6d(Rm @ M @ Rm.transpose(1, 2))
    assert torch.allclose(got, want, atol=1e-12)
    z = R.random_rotation(6, 0.1, g, torch.float64, axis="z")
    assert torch.allclose(z[:, 2, 2], torch.ones(6, dtype=torch.float64))
