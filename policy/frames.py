"""The object-centric task frame: observations and actions expressed relative to the strip.

With ``PolicyConfig.task_frame = "source_"`` the network never sees base-frame positions:
every state point, rotation and yaw, and every action increment, is expressed in the frame
of the named object (origin at its x, y and the base frame's z = 0, yaw from its
``cos_yaw``/``sin_yaw`` entries), taken from the window's latest observation. A strip
displaced or turned beyond the demonstrations (`pose`) then looks to the network like a
`seen` strip; only the arm's start pose relative to it differs. Heights stay absolute
(the table is the same in every condition).

The transform is a rigid motion, so the motion priors are unchanged: third differences,
speed and curvature of a chunk's positions have the same norms in either frame, and L_J and
L_C are exactly the paper's quantities (tested in tests/policy/test_frames.py). The
executed action is mapped back to the base frame before it leaves the policy.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from mpreg.ledger.errors import MpregError

if TYPE_CHECKING:  # pragma: no cover
    from torch import Tensor

    from mpreg.policy.data import StateLayout


def frame_indices(layout: StateLayout, prefix: str) -> list[int]:
    """State indices of ``{prefix}x, {prefix}y, {prefix}cos_yaw, {prefix}sin_yaw``."""
    index = {n.lower(): i for i, n in enumerate(layout.names)}
    names = [f"{prefix}x", f"{prefix}y", f"{prefix}cos_yaw", f"{prefix}sin_yaw"]
    missing = [n for n in names if n not in index]
    if missing:
        raise MpregError(
            f"task_frame {prefix!r} needs the state entries {', '.join(names)}; "
            f"missing: {', '.join(missing)} (state observations of the sim cell have them)"
        )
    return [index[n] for n in names]


def frame_of(obs: Tensor, ix: list[int]) -> tuple[Tensor, Tensor]:
    """(R, origin) of the task frame from raw states (B, To, S): R = Rz(−ψ) maps base → task.

    The frame is taken from the latest observation step, so one window has one frame.
    """
    import torch

    last = obs[:, -1]
    x, y, c, s = (last[:, i] for i in ix)
    n = torch.sqrt(c * c + s * s).clamp_min(1e-8)
    c, s = c / n, s / n
    zero, one = torch.zeros_like(c), torch.ones_like(c)
    # Rz(-psi) = [[c, s, 0], [-s, c, 0], [0, 0, 1]]
    R = torch.stack([c, s, zero, -s, c, zero, zero, zero, one], dim=-1).view(-1, 3, 3)
    origin = torch.stack([x, y, zero], dim=-1)
    return R, origin


def to_task(
    obs: Tensor,
    groups: list[tuple[str, list[int]]],
    ix: list[int],
    action: Tensor | None = None,
    p0: Tensor | None = None,
) -> tuple[Tensor, Tensor | None, Tensor | None, Tensor]:
    """States (and optionally action chunks and p0) in the task frame; returns R too."""
    from mpreg.policy import regularizers as Rg

    R, origin = frame_of(obs, ix)
    obs_t = Rg.transform_state(obs, groups, R, origin, -origin)
    act_t = None if action is None else Rg.transform_actions(action, R, "base")
    p0_t = None
    if p0 is not None:
        p0_t = ((p0 - origin).unsqueeze(1) @ R.transpose(1, 2)).squeeze(1)
    return obs_t, act_t, p0_t, R


def actions_to_base(action: Tensor, R: Tensor) -> Tensor:
    """Task-frame action chunks (B, H, 11) back to the base frame (inverse rotation Rᵀ)."""
    from mpreg.policy import regularizers as Rg

    return Rg.transform_actions(action, R.transpose(1, 2), "base")


def task_windows(
    obs: Tensor, action: Tensor, p0: Tensor | None, layout: StateLayout, prefix: str
) -> tuple[Tensor, Tensor, Tensor | None]:
    """Training windows (tensors) as the network sees them; identity without a task frame.

    Training converts its fixed windows once with this; converting each batch instead gives
    the same values bit for bit (tested), so either path trains the same weights.
    """
    if not prefix:
        return obs, action, p0
    o, a, q, _ = to_task(obs, layout.groups, frame_indices(layout, prefix), action, p0)
    return o, a, q


def arrays_for_fit(
    obs: object, action: object, layout: StateLayout, prefix: str
) -> tuple[object, object]:
    """The training windows' states and actions as the network sees them (for min–max fits).

    Identity without a task frame; numpy in, numpy out.
    """
    if not prefix:
        return obs, action
    import torch

    o, a, _ = task_windows(torch.from_numpy(obs), torch.from_numpy(action), None, layout, prefix)
    return o.numpy(), a.numpy()
