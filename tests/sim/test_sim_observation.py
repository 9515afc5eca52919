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
    r = np.eye(3)
    s = build_state(
        [1, 2, 3],
        r,
        np.arange(6),
        0.02,
        ([0.5, 0, 0.04], 0.0),
        ([0.5, 0.1, 0.04], math.pi / 2),
        ([0.5, 0, 0.04], r),
    )
    names = state_names(True)
    assert s.dtype == np.float32 and s.shape == (len(names),)
    assert s[names.index("target_sin_yaw")] == pytest.approx(1.0)
    with pytest.raises(ValueError):
        build_state([0, 0, 0], r, np.zeros(6), 0.0, source_pose=([0, 0, 0], 0.0))


def test_rot6d_roundtrip_and_action():
    rng = np.random.default_rng(1)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    assert np.allclose(spaces.matrix_from_rot6d(spaces.rot6d_from_matrix(q)), q)
    a = spaces.make_action()
    assert a.shape == (spaces.ACTION_DIM,) and len(spaces.ACTION_NAMES) == spaces.ACTION_DIM
    assert np.allclose(a[spaces.ROTATION], spaces.IDENTITY_ROT6D)
