"""The object-centric task frame: invariance of what the network sees, equivariance of what it
does, and the motion priors unchanged."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mpreg.ledger.errors import MpregError
from mpreg.policy import regularizers as R
from mpreg.policy.config import PolicyConfig, preset
from mpreg.policy.data import MinMax, build_windows, state_indices, state_layout
from mpreg.policy.frames import actions_to_base, arrays_for_fit, frame_indices, to_task
from mpreg.policy.model import DiffusionPolicy


def _windows(demos):
    names = demos.meta["state_names"]
    layout = state_layout(names, len(names))
    sel = state_indices(layout, "state")
    win = build_windows(demos, sel, layout.ee_pos, 2, 16)
    return layout.select(sel), win


def _world_motion(obs, act, p0, layout, angle, shift):
    """Move the whole world (every point, rotation, yaw and increment) by Rz(angle) + shift."""
    n = obs.shape[0]
    Rm = R.axis_angle_to_matrix(torch.tensor([[0.0, 0.0, angle]], dtype=obs.dtype).expand(n, 3))
    zero = torch.zeros(n, 3, dtype=obs.dtype)
    t = torch.tensor(shift, dtype=obs.dtype).expand(n, 3)
    obs_g = R.transform_state(obs, layout.groups, Rm, zero, t)
    act_g = R.transform_actions(act, Rm, "base")
    p0_g = (p0.unsqueeze(1) @ Rm.transpose(1, 2)).squeeze(1) + t
    return obs_g, act_g, p0_g, Rm


def test_task_frame_is_invariant_to_the_strip_pose(demos):
    layout, win = _windows(demos)
    ix = frame_indices(layout, "target_")
    obs, act, p0 = (torch.from_numpy(x[:32]) for x in (win.obs, win.action, win.p0))
    o1, a1, q1, _ = to_task(obs, layout.groups, ix, act, p0)
    obs_g, act_g, p0_g, _ = _world_motion(obs, act, p0, layout, math.radians(13), [0.04, -0.05, 0])
    o2, a2, q2, _ = to_task(obs_g, layout.groups, ix, act_g, p0_g)
    assert torch.allclose(o1, o2, atol=1e-5)
    assert torch.allclose(a1, a2, atol=1e-5)
    assert torch.allclose(q1, q2, atol=1e-5)
    # the object defining the frame sits at the origin (x, y) with yaw 0
    last = o1[:, -1]
    assert torch.allclose(last[:, ix[0]], torch.zeros(32), atol=1e-6)
    assert torch.allclose(last[:, ix[2]], torch.ones(32), atol=1e-6)
    # and the base-frame data differ, so the test is not vacuous
    assert not torch.allclose(obs, obs_g, atol=1e-3)


def test_actions_round_trip_and_priors_are_the_papers(demos):
    layout, win = _windows(demos)
    ix = frame_indices(layout, "target_")
    obs, act, p0 = (torch.from_numpy(x[:32]).double() for x in (win.obs, win.action, win.p0))
    obs_g, act_g, p0_g, _ = _world_motion(obs, act, p0, layout, math.radians(-40), [0.1, 0.2, 0])
    _, a_t, q_t, Rf = to_task(obs_g, layout.groups, ix, act_g, p0_g)
    assert torch.allclose(actions_to_base(a_t, Rf), act_g, atol=1e-5)
    # L_J and L_C of a chunk's positions are the same in either frame (rigid motion)
    pos_base = R.positions_from_increments(p0_g * 1e3, act_g[..., :3] * 1e3)
    pos_task = R.positions_from_increments(q_t * 1e3, a_t[..., :3] * 1e3)
    assert torch.allclose(R.jerk_loss(pos_base), R.jerk_loss(pos_task), rtol=1e-9, atol=1e-12)
    lc_b = R.curvature_loss(pos_base, 1e-3, 1e-2, 0.05, 0.05)
    lc_t = R.curvature_loss(pos_task, 1e-3, 1e-2, 0.05, 0.05)
    assert torch.allclose(lc_b, lc_t, rtol=1e-6, atol=1e-9)
    assert R.jerk_loss(pos_base).abs().sum() > 0


def test_policy_with_task_frame_acts_equivariantly(demos):
    """A displaced, turned world gives the same chunk, turned: the policy cannot tell them apart."""
    layout, win = _windows(demos)
    cfg = preset("smoke")
    pcfg = PolicyConfig(**{**cfg.policy.__dict__, "task_frame": "target_"})
    fit_obs, fit_act = arrays_for_fit(win.obs, win.action, layout, "target_")
    torch.manual_seed(0)
    model = DiffusionPolicy(
        pcfg,
        cfg.reg,
        layout,
        MinMax.fit(fit_obs.reshape(-1, fit_obs.shape[-1])),
        MinMax.fit(fit_act.reshape(-1, 11), 1e-3),
    ).eval()
    obs = torch.from_numpy(win.obs[:4])
    act = torch.from_numpy(win.action[:4])
    p0 = torch.from_numpy(win.p0[:4])
    obs_g, _, _, Rm = _world_motion(obs, act, p0, layout, math.radians(25), [0.03, 0.02, 0])
    a = model.sample(obs, generator=torch.Generator().manual_seed(3))
    b = model.sample(obs_g, generator=torch.Generator().manual_seed(3))
    assert torch.allclose(R.transform_actions(a, Rm, "base"), b, atol=1e-4)
    # without the task frame the same network is not equivariant
    plain = DiffusionPolicy(
        cfg.policy,
        cfg.reg,
        layout,
        MinMax.fit(win.obs.reshape(-1, win.obs.shape[-1])),
        MinMax.fit(win.action.reshape(-1, 11), 1e-3),
    ).eval()
    a = plain.sample(obs, generator=torch.Generator().manual_seed(3))
    b = plain.sample(obs_g, generator=torch.Generator().manual_seed(3))
    assert not torch.allclose(R.transform_actions(a, Rm, "base"), b, atol=1e-3)


def _task_frame_by_hand(obs: np.ndarray, action: np.ndarray, names: list[str], prefix: str):
    """The task-frame windows written out in numpy from the frames module's docstring: origin
    at the object's x, y (z = 0), R = Rz(-psi) of its yaw at the window's latest step; points
    move as R (p - origin), the tool rotation is left-multiplied, yaws lose psi; action
    increments rotate (dx' = R dx, dR' = R dR R^T); wrench, gripper, compliance stay."""
    i = {n: k for k, n in enumerate(names)}
    last = obs[:, -1].astype(np.float64)
    c, s = last[:, i[f"{prefix}cos_yaw"]], last[:, i[f"{prefix}sin_yaw"]]
    norm = np.hypot(c, s)
    c, s = c / norm, s / norm
    zeros, ones = np.zeros_like(c), np.ones_like(c)
    Rm = np.stack([c, s, zeros, -s, c, zeros, zeros, zeros, ones], -1).reshape(-1, 3, 3)
    origin = np.stack([last[:, i[f"{prefix}x"]], last[:, i[f"{prefix}y"]], zeros], -1)
    o = obs.astype(np.float64).copy()
    for point in {n[: -len("x")] for n in names if n.endswith("_x")}:
        ix = [i[point + a] for a in "xyz"]
        o[..., ix] = np.einsum("bij,btj->bti", Rm, obs[..., ix] - origin[:, None])
    for rot in {n[: -len("r11")] for n in names if n.endswith("_r11")}:
        for col in ("1", "2"):
            ix = [i[f"{rot}r{row}{col}"] for row in "123"]
            o[..., ix] = np.einsum("bij,btj->bti", Rm, obs[..., ix])
    for yaw in {n[: -len("cos_yaw")] for n in names if n.endswith("cos_yaw")}:
        psi = np.arctan2(obs[..., i[f"{yaw}sin_yaw"]], obs[..., i[f"{yaw}cos_yaw"]])
        psi = psi - np.arctan2(s, c)[:, None]
        o[..., i[f"{yaw}cos_yaw"]], o[..., i[f"{yaw}sin_yaw"]] = np.cos(psi), np.sin(psi)
    a = action.astype(np.float64).copy()
    a[..., 0:3] = np.einsum("bij,btj->bti", Rm, action[..., 0:3])
    c1, c2 = action[..., 3:6], action[..., 6:9]  # rot6d: dR's first two columns
    dR = np.stack([c1, c2, np.cross(c1, c2)], -1)
    conj = Rm[:, None] @ dR @ np.swapaxes(Rm, 1, 2)[:, None]
    a[..., 3:9] = np.concatenate([conj[..., :, 0], conj[..., :, 1]], -1)
    return o, a


def test_task_frame_needs_its_entries(demos):
    layout, win = _windows(demos)
    with pytest.raises(MpregError, match="source_cos_yaw"):
        frame_indices(layout, "source_")
    o, a = arrays_for_fit(win.obs, win.action, layout, "")
    assert np.array_equal(o, win.obs) and np.array_equal(a, win.action)  # no frame: unchanged
    o, a = arrays_for_fit(win.obs, win.action, layout, "target_")
    names = [n.lower() for n in layout.names]
    want_o, want_a = _task_frame_by_hand(win.obs, win.action, names, "target_")
    assert o.shape == win.obs.shape and a.shape == win.action.shape
    assert np.allclose(o, want_o, atol=1e-5) and np.allclose(a, want_a, atol=1e-5)
    i = {n: k for k, n in enumerate(names)}
    last = o[:, -1]  # the strip itself sits at the frame's origin, turned by 0
    assert np.allclose(last[:, [i["target_x"], i["target_y"], i["target_sin_yaw"]]], 0, atol=1e-5)
    assert np.allclose(last[:, i["target_cos_yaw"]], 1, atol=1e-5)
    assert not np.allclose(o[..., i["ee_x"]], win.obs[..., i["ee_x"]], atol=1e-3)  # it moved


def test_windows_converted_once_train_bit_for_bit_as_per_batch(demos):
    """Training converts all windows to the task frame once; a batch's loss is identical."""
    from mpreg.policy.config import LossWeights
    from mpreg.policy.model import Batch

    layout, win = _windows(demos)
    cfg = preset("smoke")
    pcfg = PolicyConfig(**{**cfg.policy.__dict__, "task_frame": "target_"})
    fo, fa = arrays_for_fit(win.obs, win.action, layout, "target_")
    model = DiffusionPolicy(
        pcfg,
        cfg.reg,
        layout,
        MinMax.fit(fo.reshape(-1, fo.shape[-1])),
        MinMax.fit(fa.reshape(-1, 11), 1e-3),
    )
    ix = frame_indices(layout, "target_")
    ob, ac, p0 = (torch.from_numpy(x) for x in (win.obs, win.action, win.p0))
    Ot, At, Pt, _ = to_task(ob, layout.groups, ix, ac, p0)
    idx = torch.randint(0, len(ob), (16,), generator=torch.Generator().manual_seed(1))
    w = LossWeights(bc=0.1)
    raw, _ = model.compute_loss(
        Batch(ob[idx], ac[idx], p0[idx]), w, torch.Generator().manual_seed(2)
    )
    pre, _ = model.compute_loss(
        Batch(Ot[idx], At[idx], Pt[idx], in_task_frame=True), w, torch.Generator().manual_seed(2)
    )
    assert torch.equal(raw, pre)
