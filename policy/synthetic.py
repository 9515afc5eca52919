"""Synthetic in-memory demonstration sets with the shape of `mpreg.sim.demos.load_demos`.

For tests and benchmarks of the policy room: a minimum-jerk reach on the sim's real state
layout, small enough to train in seconds. Not a stand-in for recorded demonstrations.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mpreg.sim.observation import PROPRIO_NAMES as PROPRIO  # the sim's real state layout
from mpreg.sim.spaces import (
    ACTION_DIM,
    ACTION_NAMES,
    COMPLIANCE,
    GRIPPER,
    IDENTITY_ROT6D,
    ROTATION,
    TRANSLATION,
)

# A reduced privileged part (the target socket only) keeps the synthetic task small.
PRIVILEGED = ("target_x", "target_y", "target_z", "target_cos_yaw", "target_sin_yaw")


@dataclass
class SyntheticDemos:
    episodes: list[dict[str, Any]]
    meta: dict[str, Any]
    sha256: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


def make_demos(
    n_episodes: int = 4, length: int = 40, seed: int = 0, image: bool = False, image_size: int = 32
) -> SyntheticDemos:
    """Reach a random target with a minimum-jerk profile, close the gripper at the end.

    State: ee position, identity 6-D rotation, small noisy wrench, gripper opening, then the
    privileged target pose. Actions: per-step translation increments (m), identity rotation
    increment, gripper command, compliance code.
    """
    rng = np.random.default_rng(seed)
    episodes = []
    for _ in range(n_episodes):
        start = rng.uniform([-0.1, -0.1, 0.2], [0.1, 0.1, 0.3])
        target = rng.uniform([0.3, -0.2, 0.05], [0.5, 0.2, 0.1])
        yaw = rng.uniform(-0.5, 0.5)
        s = np.linspace(0, 1, length + 1)
        prof = 10 * s**3 - 15 * s**4 + 6 * s**5  # minimum-jerk profile
        pos = start + prof[:, None] * (target - start)
        inc = np.diff(pos, axis=0)
        T = length
        state = np.zeros((T, len(PROPRIO) + len(PRIVILEGED)), np.float32)
        state[:, 0:3] = pos[:T]
        state[:, 3:9] = [1, 0, 0, 0, 1, 0]
        state[:, 9:15] = rng.normal(0, 0.1, (T, 6))
        close = np.arange(T) >= int(0.8 * T)
        state[:, 15] = np.where(close, 0.01, 0.04)
        state[:, 16:19] = target
        state[:, 19] = np.cos(yaw)
        state[:, 20] = np.sin(yaw)
        action = np.zeros((T, ACTION_DIM), np.float32)
        action[:, TRANSLATION] = inc
        action[:, ROTATION] = IDENTITY_ROT6D
        action[:, GRIPPER] = close.astype(np.float32)
        action[:, COMPLIANCE] = (np.arange(T) >= int(0.6 * T)).astype(np.float32)
        ep: dict[str, Any] = {"state": state, "action": action}
        if image:
            ep["image"] = rng.integers(0, 255, (T, image_size, image_size, 3), dtype=np.uint8)
        episodes.append(ep)
    h = hashlib.sha256()
    for ep in episodes:
        h.update(ep["state"].tobytes())
        h.update(ep["action"].tobytes())
    meta = {
        "state_names": list(PROPRIO + PRIVILEGED),
        "action_names": list(ACTION_NAMES),
        "obs_mode": "image" if image else "state",
        "policy_hz": 10,
    }
    return SyntheticDemos(episodes, meta, h.hexdigest())
