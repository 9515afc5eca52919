import numpy as np
import pytest

from mpreg.ledger.errors import MpregError
from mpreg.ledger.vocabulary import METRICS, PHASES
from mpreg.sim import spaces
from mpreg.sim.env import EnvConfig, InsertionEnv
from mpreg.sim.outcome import TrialOutcome
from mpreg.sim.scripted import ScriptedDemonstrator, run_episode


def _rollout(env, seed, n_steps):
    demo = ScriptedDemonstrator(seed)
    obs, info = env.reset(seed)
    demo.reset(obs, info)
    states = [obs["state"]]
    for _ in range(n_steps):
        obs, *_rest, info = env.step(demo.act(obs, info))
        states.append(obs["state"])
    return np.array(states)


def test_metadata_and_state_names(seen_env):
    obs, info = seen_env.reset(0)
    md = seen_env.metadata
    assert md["privileged_state"] is True and md["obs_mode"] == "state"
    assert obs["state"].dtype == np.float32
    assert obs["state"].shape == (len(seen_env.state_names),)
    assert md["action_names"] == list(spaces.ACTION_NAMES)
    assert info["phase"] == "start" and "contact" in info
    assert "image" not in obs


def test_deterministic_under_seed(seen_env):
    a = _rollout(seen_env, 3, 40)
    b = _rollout(seen_env, 3, 40)
    c = _rollout(seen_env, 4, 5)
    assert np.array_equal(a, b)
    assert not np.array_equal(a[:6], c)


def test_scripted_insertion_succeeds(seen_env):
    outcome, states, actions, _ = run_episode(seen_env, 0, record=True)
    assert isinstance(outcome, TrialOutcome)
    assert outcome.success and not outcome.aborted and outcome.abort_reason is None
    assert outcome.phase_reached == "done"
    assert set(outcome.metrics) == set(METRICS)
    assert outcome.metrics["peak_contact_force"] is not None
    assert outcome.metrics["path_length"] > 0.2
    assert outcome.condition_params["condition"] == "seen"
    assert len(states) == len(actions) > 50


def _drive(env, dpos, seed=0, n=200, compliance=0.0):
    env.reset(seed)
    a = spaces.make_action(dpos, compliance=compliance)
    for _ in range(n):
        _, _, term, trunc, info = env.step(a)
        if term or trunc:
            return term, trunc, info
    raise AssertionError("episode did not end")


def test_forced_table_collision_aborts(seen_env):
    term, trunc, info = _drive(seen_env, (0.0, 0.0, -0.02))
    out = info["outcome"]
    assert term and not trunc
    assert out.aborted and not out.success
    assert out.abort_reason == "collision_table"
    assert out.phase_reached in PHASES


def test_leaving_workspace_aborts(seen_env):
    _, _, info = _drive(seen_env, (0.0, 0.0, 0.02))
    assert info["outcome"].abort_reason == "workspace"


def test_invalid_action_and_budget():
    env = InsertionEnv(EnvConfig(task_budget_s=0.5))
    env.reset(1)
    bad = spaces.make_action()
    bad[0] = np.nan
    _, _, term, _, info = env.step(bad)
    assert term and info["outcome"].abort_reason == "invalid_action"
    term, trunc, info = _drive(env, (0.0, 0.0, 0.0), seed=1)
    assert trunc and not term
    assert not info["outcome"].success and not info["outcome"].aborted
    with pytest.raises(MpregError):
        env.step(spaces.make_action())
    with pytest.raises(MpregError):
        env.reset(0)
        env.step(np.zeros(5))


def test_config_validation():
    with pytest.raises(MpregError):
        InsertionEnv(obs_mode="pixels")
    with pytest.raises(MpregError):
        InsertionEnv(policy_hz=30)
    with pytest.raises(MpregError):
        InsertionEnv(condition="weather")


def test_image_mode_renders():
    env = InsertionEnv(obs_mode="image", image_size=48)
    obs, _ = env.reset(0)  # headless EGL (MUJOCO_GL=egl) must work where mpreg runs
    assert obs["image"].shape == (48, 48, 3) and obs["image"].dtype == np.uint8
    assert obs["image"].std() > 1.0
    assert env.metadata["privileged_state"] is False
    assert obs["state"].shape == (16,)
    env.close()
