import numpy as np
import pytest

from mpreg.ledger.errors import MpregError
from mpreg.sim.conditions import (
    NOMINAL_STRIP_X,
    NOMINAL_STRIP_Y,
    PoseCondition,
    SeenCondition,
    make_condition,
)
from mpreg.sim.env import InsertionEnv
from mpreg.sim.scripted import ScriptedDemonstrator


def _record(env, seed, n_steps=80):
    demo = ScriptedDemonstrator(seed)
    obs, info = env.reset(seed)
    demo.reset(obs, info)
    states, qpos = [obs["state"]], [env.data.qpos.copy()]
    for _ in range(n_steps):
        obs, *_r, info = env.step(demo.act(obs, info))
        states.append(obs["state"])
        qpos.append(env.data.qpos.copy())
    return np.array(states), np.array(qpos)


@pytest.fixture(scope="module")
def envs():
    out = {c: InsertionEnv(condition=c) for c in ("seen", "geometry", "pose", "lighting")}
    yield out
    for e in out.values():
        e.close()


def test_lighting_changes_only_the_light(envs):
    seen, light = envs["seen"], envs["lighting"]
    s1, q1 = _record(seen, 5)
    key = seen._key_light
    seen_light = seen.model.light_diffuse[key].copy(), seen.model.light_dir[key].copy()
    s2, q2 = _record(light, 5)
    assert np.array_equal(s1, s2) and np.array_equal(q1, q2)  # physics identical
    assert not np.allclose(light.model.light_diffuse[key], seen_light[0])
    assert not np.allclose(light.model.light_dir[key], seen_light[1])


def test_pose_displaces_strip_beyond_seen_range(envs):
    seen_c, pose_c = SeenCondition(), PoseCondition()
    for seed in range(20):
        envs["pose"].reset(seed)
        p = envs["pose"].condition_params
        dx, dy = p["strip_x"] - NOMINAL_STRIP_X, p["strip_y"] - NOMINAL_STRIP_Y
        assert min(abs(dx), abs(dy)) > seen_c.pos_jitter_m
        assert abs(p["strip_yaw"]) > seen_c.yaw_jitter_rad
        assert abs(dx) <= pose_c.offset_max_m + 1e-12
    # Geometry and light unchanged.
    assert envs["pose"].geometry == envs["seen"].geometry
    assert np.allclose(envs["pose"].model.light_diffuse, envs["seen"].model.light_diffuse)


def test_geometry_changes_only_plug_and_socket(envs):
    g_env, s_env = envs["geometry"], envs["seen"]
    g_env.reset(7)
    s_env.reset(7)
    g, s = g_env.geometry, s_env.geometry
    assert g.clearance < s.clearance and g.pin_length != s.pin_length
    assert g.plug_height != s.plug_height
    for k in ("strip_x", "strip_y", "strip_yaw"):
        assert g_env.condition_params[k] == s_env.condition_params[k]
    assert np.allclose(g_env.model.light_diffuse, s_env.model.light_diffuse)
    assert g_env.model.nbody == s_env.model.nbody


def test_seen_within_jitter_and_params_recorded(envs):
    c = SeenCondition()
    for seed in range(10):
        envs["seen"].reset(seed)
        p = envs["seen"].condition_params
        assert abs(p["strip_x"] - NOMINAL_STRIP_X) <= c.pos_jitter_m
        assert abs(p["strip_yaw"]) <= c.yaw_jitter_rad
        assert p["pos_jitter_m"] == c.pos_jitter_m


def test_overrides():
    c = make_condition("pose", {"offset_max_m": 0.06})
    assert c.offset_max_m == 0.06
    with pytest.raises(MpregError):
        make_condition("pose", {"nonsense": 1})
    env = InsertionEnv(condition="geometry", condition_overrides={"clearance_m": 0.0008})
    assert env.geometry.clearance == 0.0008
    assert env.metadata["condition_magnitudes"]["clearance_m"] == 0.0008
