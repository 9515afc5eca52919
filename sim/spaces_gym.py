"""The 11-D action and the observation as Gymnasium spaces (``InsertionEnv``'s).

The layout itself is ``sim.spaces`` (indices, names, caps); this module only states it as
``gymnasium.spaces`` boxes, so ``sim.spaces`` stays free of Gymnasium.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces as gspaces

from mpreg.sim import spaces


def action_space() -> gspaces.Box:
    """The 11-D action as a Box: translation increment within the per-step cap (m), the 6-D
    rotation increment's entries in [-1, 1], gripper and compliance codes in [0, 1]."""
    t, low, high = (
        spaces.MAX_TRANSLATION_STEP,
        np.empty(spaces.ACTION_DIM),
        np.empty(spaces.ACTION_DIM),
    )
    low[spaces.TRANSLATION], high[spaces.TRANSLATION] = -t, t
    low[spaces.ROTATION], high[spaces.ROTATION] = -1.0, 1.0
    low[[spaces.GRIPPER, spaces.COMPLIANCE]] = 0.0
    high[[spaces.GRIPPER, spaces.COMPLIANCE]] = 1.0
    return gspaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)


def observation_space(n_state: int, image_size: int | None) -> gspaces.Dict:
    """``state`` (unbounded float32: poses and wrench have no hard limit) and, with an image
    size, the eye-in-hand ``image`` (uint8 H x W x 3)."""
    parts: dict[str, gspaces.Space] = {
        "state": gspaces.Box(-np.inf, np.inf, shape=(n_state,), dtype=np.float32)
    }
    if image_size is not None:
        parts["image"] = gspaces.Box(0, 255, shape=(image_size, image_size, 3), dtype=np.uint8)
    return gspaces.Dict(parts)
