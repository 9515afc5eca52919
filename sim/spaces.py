"""Action layout of the 11-D action (shared by the env, the demonstrator and the policies).

``[dx, dy, dz | r11, r21, r31, r12, r22, r32 | gripper | compliance]``

- translation increment (m per policy step, base frame), applied to the commanded target;
- 6-D rotation increment: the first two columns of the incremental rotation matrix ``dR``
  (column-major: first column then second column), applied in the base frame as
  ``R_target <- dR @ R_target``; identity is ``[1, 0, 0, 0, 1, 0]``; it is orthonormalised
  (Gram-Schmidt) before use;
- gripper command in [0, 1]: 0 fully open, 1 closed; values >= 0.5 mean "close";
- compliance code: < 0.5 stiff (free-space motion), >= 0.5 soft (contact).
"""

from __future__ import annotations

import numpy as np

ACTION_DIM = 11
TRANSLATION = slice(0, 3)
ROTATION = slice(3, 9)
GRIPPER = 9
COMPLIANCE = 10
ACTION_NAMES: tuple[str, ...] = (
    "dx",
    "dy",
    "dz",
    "r11",
    "r21",
    "r31",
    "r12",
    "r22",
    "r32",
    "gripper",
    "compliance",
)
IDENTITY_ROT6D = np.array([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])
GRIPPER_CLOSE_THRESHOLD = 0.5
COMPLIANCE_SOFT_THRESHOLD = 0.5
MAX_TRANSLATION_STEP = 0.02  # m per policy step (larger increments are scaled down)
MAX_ROTATION_STEP = 0.2  # rad per policy step


def rot6d_from_matrix(r: np.ndarray) -> np.ndarray:
    """First two columns of a rotation matrix, column-major (6,)."""
    r = np.asarray(r, dtype=float).reshape(3, 3)
    return np.concatenate([r[:, 0], r[:, 1]])


def matrix_from_rot6d(v: np.ndarray) -> np.ndarray:
    """Rotation matrix from a 6-D representation (Gram-Schmidt); degenerate input -> identity."""
    v = np.asarray(v, dtype=float)
    a, b = v[:3], v[3:6]
    na = np.linalg.norm(a)
    if not np.isfinite(na) or na < 1e-9:
        return np.eye(3)
    x = a / na
    b = b - x.dot(b) * x
    nb = np.linalg.norm(b)
    if nb < 1e-9:
        return np.eye(3)
    y = b / nb
    return np.stack([x, y, np.cross(x, y)], axis=1)


def make_action(
    dpos=(0.0, 0.0, 0.0),
    drot: np.ndarray | None = None,
    gripper: float = 0.0,
    compliance: float = 0.0,
) -> np.ndarray:
    """Assemble an action vector (float32)."""
    a = np.zeros(ACTION_DIM, dtype=np.float32)
    a[TRANSLATION] = dpos
    a[ROTATION] = IDENTITY_ROT6D if drot is None else rot6d_from_matrix(drot)
    a[GRIPPER] = gripper
    a[COMPLIANCE] = compliance
    return a
