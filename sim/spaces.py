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

import math
from dataclasses import dataclass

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
    return np.stack([x, y, cross3(x, y)], axis=1)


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


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of two 3-vectors (np.cross is several times slower on this hot path)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]])  # fmt: skip


# Within this angle (rad) of a half turn the rotation vector comes from scipy (see below). The
# closed form's angle (acos of the trace) loses accuracy as the angle nears pi: a round trip is
# off by 7e-10 at 1e-3 from it (a case hypothesis found), 8e-11 at 2e-3 and 1e-11 at 1e-2.
# The sim's calls take per-step rotations, far from a half turn, so their bytes are unchanged.
NEAR_HALF_TURN = 1e-2


def rotvec_from_matrix(r: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle, angle in [0, pi]) of a rotation matrix, exact at every angle.

    Near a half turn the antisymmetric part that carries the axis vanishes, and the axis (with
    its signs) comes from scipy's ``Rotation`` (Shepperd's quaternion method). Elsewhere the
    closed form below is exact to rounding and is kept, so that simulated trajectories, and the
    demonstration datasets a locked protocol pins by sha256, stay bit for bit what they were.
    """
    c = max(-1.0, min(1.0, (np.trace(r) - 1.0) / 2.0))
    ang = math.acos(c)
    if ang > math.pi - NEAR_HALF_TURN:
        from scipy.spatial.transform import Rotation

        m = np.asarray(r, dtype=float).reshape(3, 3)
        return Rotation.from_matrix(m, assume_valid=True).as_rotvec()
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    if ang < 1e-6:
        return 0.5 * w
    return w * (ang / (2.0 * math.sin(ang)))


def matrix_from_rotvec(v: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (Rodrigues; exact at every angle)."""
    ang = float(np.linalg.norm(v))
    if ang < 1e-12:
        return np.eye(3)
    k = np.asarray(v, dtype=float) / ang
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(ang) * kx + (1 - math.cos(ang)) * kx @ kx


@dataclass(frozen=True)
class DecodedAction:
    """An 11-D action as the controllers use it: clamped increments and the two switches."""

    translation: np.ndarray  # m, norm <= MAX_TRANSLATION_STEP
    rotation: np.ndarray  # rotation vector, norm <= MAX_ROTATION_STEP
    gripper: float  # in [0, 1]
    soft: bool

    @property
    def closing(self) -> bool:
        return self.gripper >= GRIPPER_CLOSE_THRESHOLD


def decode_action(a: np.ndarray) -> DecodedAction:
    """Clamp an (already finite, 11-D) action the same way in the sim and on the robot."""
    dp = a[TRANSLATION]
    n = float(np.linalg.norm(dp))
    if n > MAX_TRANSLATION_STEP:
        dp = dp * (MAX_TRANSLATION_STEP / n)
    drv = rotvec_from_matrix(matrix_from_rot6d(a[ROTATION]))
    ang = float(np.linalg.norm(drv))
    if ang > MAX_ROTATION_STEP:
        drv = drv * (MAX_ROTATION_STEP / ang)
    return DecodedAction(dp, drv, float(np.clip(a[GRIPPER], 0.0, 1.0)),
                         bool(a[COMPLIANCE] >= COMPLIANCE_SOFT_THRESHOLD))  # fmt: skip


def next_target(p0: np.ndarray, r0: np.ndarray, p_now: np.ndarray, r_now: np.ndarray,
                act: DecodedAction, max_lead_m: float, max_lead_rad: float,
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """The commanded pose after one action: the increment applied to the previous target, never
    leading the measured TCP by more than the given distance and angle. Returns the new target
    position, its orientation, and the rotation vector from the previous target's."""
    p1 = p0 + act.translation
    lead = p1 - p_now
    ln = float(np.linalg.norm(lead))
    if ln > max_lead_m:
        p1 = p_now + lead * (max_lead_m / ln)
    r1 = matrix_from_rotvec(act.rotation) @ r0
    rl = rotvec_from_matrix(r1 @ r_now.T)
    rln = float(np.linalg.norm(rl))
    if rln > max_lead_rad:
        r1 = matrix_from_rotvec(rl * (max_lead_rad / rln)) @ r_now
    return p1, r1, rotvec_from_matrix(r1 @ r0.T)
