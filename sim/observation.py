"""The flat state vector, built from raw measurements (no MuJoCo: a real backend reuses it)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from mpreg.sim.spaces import rot6d_from_matrix

PROPRIO_NAMES: tuple[str, ...] = (
    "ee_x",
    "ee_y",
    "ee_z",
    "ee_r11",
    "ee_r21",
    "ee_r31",
    "ee_r12",
    "ee_r22",
    "ee_r32",
    "wrench_fx",
    "wrench_fy",
    "wrench_fz",
    "wrench_tx",
    "wrench_ty",
    "wrench_tz",
    "gripper_opening",
)
PRIVILEGED_NAMES: tuple[str, ...] = (
    "source_x",
    "source_y",
    "source_z",
    "source_cos_yaw",
    "source_sin_yaw",
    "target_x",
    "target_y",
    "target_z",
    "target_cos_yaw",
    "target_sin_yaw",
    "plug_x",
    "plug_y",
    "plug_z",
    "plug_r11",
    "plug_r21",
    "plug_r31",
    "plug_r12",
    "plug_r22",
    "plug_r32",
)


def state_names(privileged: bool) -> tuple[str, ...]:
    """Names of the state entries, in order."""
    return PROPRIO_NAMES + (PRIVILEGED_NAMES if privileged else ())


def build_state(
    ee_pos: Sequence[float],
    ee_rot: np.ndarray,
    wrench: Sequence[float],
    gripper_opening: float,
    source_pose: tuple[Sequence[float], float] | None = None,
    target_pose: tuple[Sequence[float], float] | None = None,
    plug_pose: tuple[Sequence[float], np.ndarray] | None = None,
) -> np.ndarray:
    """State vector (float32).

    ``ee_pos`` (m, base frame), ``ee_rot`` (3x3 base->tool rotation), ``wrench`` (N, N m, in
    the sensor frame, payload-compensated), ``gripper_opening`` (m between the pads). The
    privileged entries (socket positions + yaw, plug position + rotation) are appended only
    when all three poses are given.
    """
    parts = [
        np.asarray(ee_pos, dtype=float).reshape(3),
        rot6d_from_matrix(ee_rot),
        np.asarray(wrench, dtype=float).reshape(6),
        np.array([gripper_opening], dtype=float),
    ]
    given = [p is not None for p in (source_pose, target_pose, plug_pose)]
    if any(given) and not all(given):
        raise ValueError("privileged state needs the source, target and plug poses together")
    if all(given):
        for pos, yaw in (source_pose, target_pose):
            parts.append(np.asarray(pos, dtype=float).reshape(3))
            parts.append(np.array([math.cos(yaw), math.sin(yaw)]))
        parts.append(np.asarray(plug_pose[0], dtype=float).reshape(3))
        parts.append(rot6d_from_matrix(plug_pose[1]))
    return np.concatenate(parts).astype(np.float32)
