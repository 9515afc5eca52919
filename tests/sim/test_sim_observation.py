import math
import subprocess
import sys

import numpy as np
import pytest

from mpreg.sim import spaces
from mpreg.sim.observation import build_state, state_names


def test_build_state_layout_without_mujoco():
    code = (
        "import sys, numpy as np\n"
        "from mpreg.sim.observation import build_state\n"
        "s = build_state([0,0,0], np.eye(3), [0]*6, 0.05)\n"
        "assert 'mujoco' not in sys.modules, 'observation imported mujoco'\n"
        "print(s.shape[0])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "16"


def test_build_state_privileged():
    """Every entry of the privileged state, by name, against values written out here: the
    rotation entries are the matrices' first two columns, the yaws cos/sin of the angles."""
    a, b = 0.3, -1.1
    ee_rot = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    plug_rot = np.array([[1, 0, 0], [0, math.cos(b), -math.sin(b)], [0, math.sin(b), math.cos(b)]])
    s = build_state(
        [1, 2, 3],
        ee_rot,
        np.arange(6),
        0.02,
        ([0.5, 0, 0.04], 0.0),
        ([0.5, 0.1, 0.04], math.pi / 2),
        ([0.45, -0.2, 0.07], plug_rot),
    )
    expected = {
        "ee_x": 1, "ee_y": 2, "ee_z": 3,
        "ee_r11": math.cos(a), "ee_r21": math.sin(a), "ee_r31": 0,
        "ee_r12": -math.sin(a), "ee_r22": math.cos(a), "ee_r32": 0,
        "wrench_fx": 0, "wrench_fy": 1, "wrench_fz": 2,
        "wrench_tx": 3, "wrench_ty": 4, "wrench_tz": 5,
        "gripper_opening": 0.02,
        "source_x": 0.5, "source_y": 0, "source_z": 0.04,
        "source_cos_yaw": 1, "source_sin_yaw": 0,
        "target_x": 0.5, "target_y": 0.1, "target_z": 0.04,
        "target_cos_yaw": 0, "target_sin_yaw": 1,
        "plug_x": 0.45, "plug_y": -0.2, "plug_z": 0.07,
        "plug_r11": 1, "plug_r21": 0, "plug_r31": 0,
        "plug_r12": 0, "plug_r22": math.cos(b), "plug_r32": math.sin(b),
    }  # fmt: skip
    names = state_names(True)
    assert s.dtype == np.float32 and s.shape == (len(names),) and set(names) == set(expected)
    assert dict(zip(names, s.tolist(), strict=True)) == pytest.approx(expected, abs=1e-6)
    proprio = build_state([1, 2, 3], ee_rot, np.arange(6), 0.02)
    assert np.array_equal(proprio, s[: len(state_names(False))])  # the same head, no tail
    for partial in ({"source_pose": ([0, 0, 0], 0.0)},
                    {"source_pose": ([0, 0, 0], 0.0), "target_pose": ([0, 0, 0], 0.0)},
                    {"plug_pose": ([0, 0, 0], np.eye(3))}):  # fmt: skip
        with pytest.raises(ValueError, match="source, target and plug poses together"):
            build_state([0, 0, 0], ee_rot, np.zeros(6), 0.0, **partial)


def test_rot6d_roundtrip_and_action():
    rng = np.random.default_rng(1)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    assert np.allclose(spaces.matrix_from_rot6d(spaces.rot6d_from_matrix(q)), q)
    a = spaces.make_action()
    assert a.shape == (spaces.ACTION_DIM,) and len(spaces.ACTION_NAMES) == spaces.ACTION_DIM
    assert np.allclose(a[spaces.ROTATION], spaces.IDENTITY_ROT6D)
