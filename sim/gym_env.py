"""Gymnasium registration of the cell: ``mpreg/UnplugInsert-v0``.

Importing this module registers the id (idempotent), so either of these works::

    import gymnasium, mpreg.sim.gym_env
    env = gymnasium.make("mpreg/UnplugInsert-v0", condition="pose", render_mode="rgb_array")
    env = gymnasium.make("mpreg.sim.gym_env:mpreg/UnplugInsert-v0")  # imports it for you

Keyword arguments are `EnvConfig` fields (``condition``, ``obs_mode``, ``image_size``, the
success and abort criteria, ...) plus ``magnitudes`` (the condition's named magnitudes,
``mpreg.sim.conditions``) and ``render_mode`` (``"rgb_array"``: the eye-in-hand camera). The
class is `mpreg.sim.env.InsertionEnv` itself: the env a Gymnasium harness steps is the one
mpreg's runner logs trials from. The episode ends by itself (success, an abort, or the task
budget as truncation), so no ``TimeLimit`` is added. Not imported by the CLI at start
(gymnasium is a heavy import).
"""

from __future__ import annotations

from typing import Any

ENV_ID = "mpreg/UnplugInsert-v0"
ENTRY_POINT = "mpreg.sim.env:InsertionEnv"


def register() -> str:
    """Register ``ENV_ID`` with Gymnasium unless it is already; returns the id."""
    import gymnasium

    if ENV_ID not in gymnasium.registry:
        gymnasium.register(
            id=ENV_ID,
            entry_point=ENTRY_POINT,
            nondeterministic=False,
            disable_env_checker=False,
        )
    return ENV_ID


def make(**kwargs: Any) -> Any:
    """``gymnasium.make(ENV_ID, **kwargs)`` after registering it."""
    import gymnasium

    return gymnasium.make(register(), **kwargs)


register()
