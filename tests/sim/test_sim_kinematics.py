import mujoco
import numpy as np

from mpreg.sim.model import JOINT_RANGE, build_model, dh_fk


def test_model_fk_matches_dh_chain():
    m = build_model()
    d = mujoco.MjData(m)
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "flange")
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.uniform(-JOINT_RANGE, JOINT_RANGE, 6)
        d.qpos[:6] = q
        mujoco.mj_kinematics(m, d)
        t = dh_fk(q)
        assert np.linalg.norm(d.site_xpos[site] - t[:3, 3]) < 1e-3
        assert np.abs(d.site_xmat[site].reshape(3, 3) - t[:3, :3]).max() < 1e-6


def test_dh_reach_and_masses():
    # Stretched arm: reach from the shoulder axis equals a2 + a3 + wrist offsets.
    t = dh_fk(np.zeros(6))
    assert np.isclose(t[0, 3], 0.408 + 0.376)
    m = build_model()
    arm_mass = sum(
        m.body_mass[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b)]
        for b in ("shoulder", "upper_arm", "forearm", "wrist1", "wrist2", "wrist3")
    )
    assert np.isclose(arm_mass, 4.85 + 10.84 + 2.85 + 1.63 + 1.63 + 0.20)
    assert np.allclose(m.jnt_range[:6], [[-JOINT_RANGE, JOINT_RANGE]] * 6)
