"""The cell as a real Gymnasium env: registered id, spaces, `check_env`, `AsyncVectorEnv`."""

from __future__ import annotations

import functools
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from mpreg.ledger.errors import MpregError
from mpreg.sim import spaces
from mpreg.sim.env import InsertionEnv
from mpreg.sim.gym_env import ENV_ID
from mpreg.sim.scripted import ScriptedDemonstrator, run_episode

# `check_env` warns that the state Box is unbounded (poses and the wrench have no hard limit);
# anything else it says is a failure here.
EXPECTED_WARNINGS = ("minimum value is -infinity", "maximum value is infinity")


def _checked(env) -> list[str]:
    """Run Gymnasium's env checker; return what it warned that was not expected."""
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    return [str(w.message) for w in seen if not any(e in str(w.message) for e in EXPECTED_WARNINGS)]


def test_make_state_mode_passes_check_env():
    env = gymnasium.make(ENV_ID)
    try:
        inner = env.unwrapped
        assert type(inner) is InsertionEnv  # one env class: the runner's
        assert isinstance(env.observation_space, gymnasium.spaces.Dict)
        assert set(env.observation_space.spaces) == {"state"}
        assert env.observation_space["state"].shape == (len(inner.state_names),)
        assert env.action_space.shape == (spaces.ACTION_DIM,)
        assert env.action_space.dtype == np.float32
        assert _checked(env) == []
    finally:
        env.close()


def test_make_image_mode_with_rgb_array_render_passes_check_env():
    env = gymnasium.make(
        ENV_ID, obs_mode="image", image_size=32, render_mode="rgb_array", condition="lighting"
    )
    try:
        assert env.observation_space["image"].shape == (32, 32, 3)
        assert _checked(env) == []
        obs, _info = env.reset(seed=4)
        assert obs in env.observation_space
        frame = env.render()
        assert frame.shape == (32, 32, 3) and frame.dtype == np.uint8
        assert np.array_equal(frame, obs["image"])  # the eye-in-hand camera
        assert frame.std() > 0  # a drawn scene, not a blank buffer
    finally:
        env.close()


def test_kwargs_reach_the_condition_and_criteria():
    env = gymnasium.make(
        ENV_ID, condition="pose", magnitudes={"offset_min_m": 0.03}, task_budget_s=2.0
    )
    try:
        inner = env.unwrapped
        assert inner.metadata["condition"] == "pose"
        assert inner.metadata["condition_magnitudes"]["offset_min_m"] == 0.03
        assert inner.config.task_budget_s == 2.0
    finally:
        env.close()
    with pytest.raises(MpregError, match="render_mode"):
        InsertionEnv(render_mode="human")


def test_reset_without_seed_is_seeded_by_np_random():
    env = InsertionEnv()
    env.reset(seed=11)
    a = env.reset()[1]["privileged"]["source_pos"]
    b = env.reset()[1]["privileged"]["source_pos"]
    env.reset(seed=11)
    again = env.reset()[1]["privileged"]["source_pos"]
    assert not np.array_equal(a, b)  # each seedless reset draws a new episode
    assert np.array_equal(a, again)  # ... from the stream the last seed started
    env.close()


def _unbatch(info: dict, i: int) -> dict:
    """Env ``i``'s info out of a vector env's batched info (dropping the ``_key`` masks)."""
    out = {}
    for k, v in info.items():
        if k.startswith("_"):
            continue
        out[k] = _unbatch(v, i) if isinstance(v, dict) else v[i]
    return out


CASES = [("seen", 0), ("geometry", 1), ("pose", 2), ("lighting", 3)]


def _vector_outcomes(vec, cases) -> list:
    """Drive every sub-env with its own scripted demonstrator until each first episode ends."""
    n = len(cases)
    obs, info = vec.reset(seed=[s for _c, s in cases])
    demos = [ScriptedDemonstrator(s) for _c, s in cases]
    for i, d in enumerate(demos):
        d.reset({"state": obs["state"][i]}, _unbatch(info, i))
    outcomes: list = [None] * n
    for _ in range(2000):
        actions = np.stack([
            d.act({"state": obs["state"][i]}, _unbatch(info, i))
            if outcomes[i] is None else spaces.make_action()
            for i, d in enumerate(demos)
        ])  # fmt: skip
        obs, _rew, term, trunc, info = vec.step(actions)
        for i in range(n):
            if outcomes[i] is None and (term[i] or trunc[i]):
                outcomes[i] = info["outcome"][i]
        if all(o is not None for o in outcomes):
            return outcomes
    raise AssertionError("a vector episode never ended")


@pytest.mark.slow
def test_async_vector_env_runs_demonstrations_like_the_runner():
    from gymnasium.vector import AsyncVectorEnv

    # one spec per sub-env: the condition is a kwarg, so each process builds its own cell
    fns = [
        functools.partial(gymnasium.make, f"mpreg.sim.gym_env:{ENV_ID}", condition=c)
        for c, _s in CASES
    ]
    vec = AsyncVectorEnv(fns, context="spawn")
    try:
        got = _vector_outcomes(vec, CASES)
    finally:
        vec.close()
    for (cond, seed), outcome in zip(CASES, got, strict=True):
        env = InsertionEnv(condition=cond)
        ref, *_ = run_episode(env, seed)
        env.close()
        assert outcome.success == ref.success and outcome.phase_reached == ref.phase_reached
        assert outcome.abort_reason == ref.abort_reason
        assert outcome.metrics == pytest.approx(ref.metrics, rel=0, abs=0, nan_ok=True)
        assert outcome.condition_params == ref.condition_params
    assert any(o.success for o in got)
