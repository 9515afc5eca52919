from __future__ import annotations

import pytest

from mpreg.sim.env import InsertionEnv


@pytest.fixture(scope="module")
def seen_env():
    env = InsertionEnv(condition="seen")
    yield env
    env.close()
